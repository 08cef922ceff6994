"""matplotlib figures as inline SVG for self-contained HTML pages (``benchctl results chart``; report.html can use
the same helper). matplotlib is imported here only, with the Agg backend (no display needed)."""

from __future__ import annotations

import io


def pyplot():
    """matplotlib.pyplot on the Agg backend (raises ImportError naming the extra when matplotlib is missing)."""
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError("matplotlib is needed for the charts: pip install 'benchctl[charts]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_svg(fig) -> str:
    """``fig`` as an ``<svg>`` element to paste into HTML (no XML prolog, no DOCTYPE); the figure is closed."""
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    pyplot().close(fig)
    text = buf.getvalue()
    return text[text.index("<svg"):]

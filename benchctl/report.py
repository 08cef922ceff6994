"""``RUN/report.html``: one self-contained page a technician or an auditor reads after a run.

It shows the verdict and the acceptance checks, the parameters with their 1-sigma in engineering units (with
the procedure's comparison methods and, on a simulated run, the truth beside them), the traceability record (DUT, station, operator, procedure and its sha256, software, timestamps), and a plot of
the raw record (|f'| and the along-shaft rate) with the steady segments shaded, drawn as inline SVG so the
page needs nothing else to open.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from benchctl.calib.model import G0, Calibration

_DEG_H = np.degrees(1.0) * 3600.0


def _polyline(x, y, x0, x1, y0, y1, width, height, color):
    if len(x) == 0 or y1 == y0:
        return ""
    px = (np.asarray(x) - x0) / (x1 - x0) * width
    py = height - (np.asarray(y) - y0) / (y1 - y0) * height
    pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px, py))
    return f'<polyline fill="none" stroke="{color}" stroke-width="1" points="{pts}"/>'


def record_svg(recording, width: int = 900, height: int = 160, max_points: int = 3000) -> str:
    """|f'| (m/s^2, blue) and |w'| (rad/s, red, right scale) over the run; steady segments shaded."""
    t = recording.t
    step = max(1, len(t) // max_points)
    ts = t[::step]
    fn = np.linalg.norm(recording.accel[::step], axis=1)
    wn = np.linalg.norm(recording.gyro[::step], axis=1)
    x0, x1 = float(t[0]), float(t[-1]) if t[-1] > t[0] else float(t[0]) + 1.0
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height + 20}">']
    for seg in recording.segments:
        a = (seg.start - x0) / (x1 - x0) * width
        b = (seg.end - x0) / (x1 - x0) * width
        color = "#e8f0ff" if seg.kind == "spin" else "#eeeeee"
        parts.append(f'<rect x="{a:.1f}" y="0" width="{max(b - a, 0.5):.1f}" height="{height}" fill="{color}">'
                     f'<title>mounting {seg.mounting} {seg.kind} {seg.start:.1f}-{seg.end:.1f} s</title></rect>')
    lo, hi = float(np.min(fn)), float(np.max(fn))
    parts.append(_polyline(ts, fn, x0, x1, lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9),
                           width, height, "#1f5fbf"))
    parts.append(_polyline(ts, wn, x0, x1, 0.0, float(np.max(wn)) * 1.05 + 1e-12, width, height, "#c0392b"))
    parts.append(f'<text x="0" y="{height + 15}" font-size="11">t = {x0:.0f} s</text>'
                 f'<text x="{width - 80}" y="{height + 15}" font-size="11">t = {x1:.0f} s</text>'
                 f'<text x="200" y="{height + 15}" font-size="11" fill="#1f5fbf">|f\'| {lo:.3f}-{hi:.3f} m/s^2</text>'
                 f'<text x="450" y="{height + 15}" font-size="11" fill="#c0392b">|w\'| 0-{np.max(wn):.2f} rad/s</text>')
    parts.append("</svg>")
    return "".join(parts)


def _parameter_rows(cal: Calibration) -> list[tuple[str, str, str]]:
    rows = []
    for name, S, b, Sd, bd, unit, k in (
            ("accelerometer", cal.S_f, cal.b_f, cal.S_f_std, cal.b_f_std, "mg", 1e3 / G0),
            ("gyroscope", cal.S_w, cal.b_w, cal.S_w_std, cal.b_w_std, "deg/h", _DEG_H)):
        for i, ax in enumerate("xyz"):
            rows.append((f"{name} scale {ax}", f"{(S[i, i] - 1) * 1e6:+.1f} ppm",
                         "" if Sd is None else f"{Sd[i, i] * 1e6:.2g} ppm"))
        for i in range(3):
            for j in range(3):
                if i != j:
                    rows.append((f"{name} misalignment {'xyz'[i]}{'xyz'[j]}", f"{S[i, j] * 1e3:+.4f} mrad",
                                 "" if Sd is None else f"{Sd[i, j] * 1e3:.2g} mrad"))
        for i, ax in enumerate("xyz"):
            rows.append((f"{name} bias {ax}", f"{b[i] * k:+.4g} {unit}",
                         "" if bd is None else f"{bd[i] * k:.2g} {unit}"))
    if cal.lever_arm_m is not None:
        for i, ax in enumerate("xyz"):
            rows.append((f"lever arm {ax}", f"{cal.lever_arm_m[i] * 1e3:+.2f} mm",
                         "" if cal.lever_arm_std is None else f"{cal.lever_arm_std[i] * 1e3:.2g} mm"))
    return rows


def _methods_table(cal: Calibration, comparisons, truth: Calibration | None) -> list[str]:
    """The paper's comparison: every method's value and 1-sigma per parameter, the simulator's truth beside
    them on a simulated run, and each method's error in its own sigma."""
    from benchctl.calib.model import normalised_errors, normalised_summary

    esc = html.escape
    cals = [cal, *comparisons]
    columns = [{name: f"{value} +- {sigma}" if sigma else value for name, value, sigma in _parameter_rows(c)}
               for c in cals]
    truth_col = {} if truth is None else {name: value for name, value, _ in _parameter_rows(truth)}
    heads = [f"{c.method} (result)" if i == 0 else c.method for i, c in enumerate(cals)]
    out = ["<h2>Methods</h2><p>The result's method and the procedure's comparison methods on the same record"
           + (", and the simulator's truth" if truth is not None else "") + ".</p>",
           "<table><tr><th>parameter</th>" + "".join(f"<th>{esc(h)}</th>" for h in heads)
           + ("<th>truth</th>" if truth is not None else "") + "</tr>"]
    for name, _, _ in _parameter_rows(cal):
        out.append(f"<tr><td>{esc(name)}</td>" + "".join(f"<td>{esc(col.get(name, ''))}</td>" for col in columns)
                   + (f"<td>{esc(truth_col.get(name, ''))}</td>" if truth is not None else "") + "</tr>")
    out.append("</table>")
    if truth is not None:
        lines = []
        for c in cals:
            z = normalised_errors(c, truth)
            if z is not None and len(z):
                lines.append(f"<li>{esc(c.method)}: error / reported sigma {esc(normalised_summary(z))}</li>")
        if lines:
            out.append("<ul>" + "".join(lines) + "</ul>")
    return out


def render_report(cal: Calibration, verdicts=(), overall: str | None = None, recording=None,
                  trace: dict | None = None, comparisons=(), truth: Calibration | None = None) -> str:
    esc = html.escape
    color = {"PASS": "#1e8449", "MARGINAL": "#b9770e", "FAIL": "#c0392b"}.get(overall or "", "#555")
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>benchctl report</title>",
           "<style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 10px;text-align:left}"
           "tr:nth-child(even){background:#f6f6f6}.v{font-size:2em;font-weight:bold}</style></head><body>",
           f"<h1>IMU calibration {esc(str(cal.imu.get('serial', '')))}</h1>"]
    if overall:
        out.append(f"<p class='v' style='color:{color}'>{esc(overall)}</p>")
    trace = dict(trace or {})
    trace.setdefault("method", f"{cal.method} (gauge {cal.gauge})")
    out.append("<h2>Record</h2><table>" + "".join(
        f"<tr><th>{esc(str(k))}</th><td>{esc(str(v))}</td></tr>" for k, v in trace.items()) + "</table>")
    if verdicts:
        out.append("<h2>Acceptance</h2><table><tr><th>check</th><th>value</th><th>limit</th><th>verdict</th></tr>")
        for v in verdicts:
            out.append(f"<tr><td>{esc(v.name)}</td><td>{v.value:.4g}</td><td>{v.limit:.4g}</td>"
                       f"<td>{esc(v.verdict)}</td></tr>")
        out.append("</table>")
    out.append("<h2>Parameters</h2><p>f = S_f f' + b_f, w = S_w w' + b_w; 1-sigma beside each value.</p>"
               "<table><tr><th>parameter</th><th>value</th><th>1-sigma</th></tr>")
    out += [f"<tr><td>{esc(a)}</td><td>{esc(b)}</td><td>{esc(c)}</td></tr>" for a, b, c in _parameter_rows(cal)]
    out.append("</table>")
    if comparisons or truth is not None:
        out += _methods_table(cal, comparisons, truth)
    if cal.residuals:
        out.append("<h2>Residuals</h2><table>" + "".join(
            f"<tr><th>{esc(k)}</th><td>{v:.4g}</td></tr>" for k, v in cal.residuals.items()) + "</table>")
    if recording is not None and len(recording.t):
        out.append("<h2>Record</h2>" + record_svg(recording))
    out.append("</body></html>")
    return "\n".join(out)


def write_report(path, cal: Calibration, verdicts=(), overall=None, recording=None, trace=None, comparisons=(),
                 truth: Calibration | None = None) -> Path:
    path = Path(path)
    path.write_text(render_report(cal, verdicts, overall, recording, trace, comparisons, truth))
    return path

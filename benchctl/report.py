"""``RUN/report.html``: one self-contained page an engineer, a technician or an auditor reads after a run.

It shows the verdict and the acceptance checks, the parameters with their 1-sigma in engineering units (with
the procedure's comparison methods and, on a simulated run, the truth beside them), the traceability record
(DUT, station, operator, procedure and its sha256, software, timestamps) and the figures of
:mod:`benchctl.report_figures` (matplotlib, the ``report`` extra), inline as SVG so that the file opens with no
network: the record per mounting, the residuals per segment and against the noise, each spin's spectrum, the
EKF's estimates over time, the Allan deviation of the stops, each parameter against its limits and the DUT's
earlier calibrations. Without matplotlib the page is written all the same, with a note where the figures go.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from benchctl.calib.model import G0, Calibration

_DEG_H = np.degrees(1.0) * 3600.0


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


def _figures(cal, recording, limits, ekf_history, earlier) -> list[str]:
    """The figures' HTML, each drawn on its own (one that fails is named, the others stay)."""
    from benchctl import report_figures as rf

    esc = html.escape
    if not rf.available():
        return ["<h2>Figures</h2><p class='note'>The figures need matplotlib, which is not installed here: "
                "<code>pip install 'benchctl[report]'</code>, then <code>benchctl solve RUN</code> writes this "
                "page again with them.</p>"]
    noise = None
    if recording is not None:
        try:
            from benchctl.calib.ekf import estimate_noise

            noise = estimate_noise(recording)
        except (ValueError, ImportError):
            pass
    serial = str(cal.imu.get("serial", ""))
    jobs = [("Parameters against their limits", lambda: [rf.limits_figure(cal, limits)])]
    if recording is not None and len(recording.t):
        jobs += [("Residuals", lambda: rf.residual_figures(cal, recording, noise)),
                 ("Record", lambda: rf.record_figures(recording)),
                 ("Spin spectra", lambda: rf.spectrum_figures(recording))]
    jobs.append(("EKF estimates", lambda: [rf.ekf_history_figure(ekf_history)]))
    if recording is not None and len(recording.t):
        jobs.append(("Allan deviation", lambda: [rf.allan_figure(recording, noise)]))
    jobs.append(("Earlier calibrations", lambda: [rf.history_figure(cal, earlier or [], serial)]))
    out = ["<h2 id='figures'>Figures</h2>"]
    for name, job in jobs:
        try:
            figures = [f for f in job() if f is not None]
        except Exception as exc:  # noqa: BLE001 - one figure's failure must not cost the page
            out.append(f"<p class='note'>{esc(name)}: not drawn ({esc(type(exc).__name__)}: {esc(str(exc))})</p>")
            continue
        for f in figures:
            out.append(f"<figure><h3>{esc(f.title)}</h3>{f.svg}<figcaption>{esc(f.caption)}</figcaption></figure>")
    if earlier:
        out.append("<table><tr><th>stored (UTC)</th><th>verdict</th><th>method</th><th>run</th></tr>" + "".join(
            f"<tr><td>{esc(str(r.stored_at))}</td><td>{esc(str(r.verdict))}</td><td>{esc(r.calibration.method)}"
            f"</td><td>{esc(str(r.run_dir))}</td></tr>" for r in earlier) + "</table>")
    return out


def render_report(cal: Calibration, verdicts=(), overall: str | None = None, recording=None,
                  trace: dict | None = None, comparisons=(), truth: Calibration | None = None, *, limits=None,
                  ekf_history=None, earlier=()) -> str:
    """The page. ``limits``: the procedure's acceptance limits (the limits figure); ``ekf_history``: an
    :class:`benchctl.calib.ekf.EstimateHistory` of this recording's EKF solve; ``earlier``: the DUT's earlier
    results (``StoredResult`` of the results database), oldest first."""
    esc = html.escape
    color = {"PASS": "#1e8449", "MARGINAL": "#b9770e", "FAIL": "#c0392b"}.get(overall or "", "#555")
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>benchctl report</title>",
           "<style>body{font-family:sans-serif;margin:2em;max-width:1100px}td,th{padding:2px 10px;text-align:left}"
           "tr:nth-child(even){background:#f6f6f6}.v{font-size:2em;font-weight:bold}figure{margin:1.5em 0}"
           "figure svg{max-width:100%;height:auto}figcaption{font-size:0.9em;color:#333;max-width:60em}"
           ".note{background:#fff4d6;padding:0.5em}</style></head><body>",
           f"<h1>IMU calibration {esc(str(cal.imu.get('serial', '')))}</h1>"]
    if overall:
        out.append(f"<p class='v' style='color:{color}'>{esc(overall)}</p>")
    failed = [v for v in verdicts if v.verdict != "PASS"]
    if failed:
        out.append("<ul>" + "".join(f"<li><b>{esc(v.verdict)}</b> {esc(v.name)} = {v.value:.4g} "
                                    f"(limit {v.limit:.4g})</li>" for v in failed) + "</ul>")
    out.append("<p><a href='#figures'>Figures</a></p>")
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
    out += _figures(cal, recording, limits, ekf_history, earlier)
    out.append("</body></html>")
    return "\n".join(out)


def write_run_report(path, cal: Calibration, recording, verdicts=(), overall=None, comparisons=(), *, limits=None,
                     ekf_history=None, store_path=None) -> Path:
    """A run's report: its traceability record, the truth on a simulated run (RUN/sim-truth.yaml) and the DUT's
    earlier results from the results database at ``store_path`` (this result is not stored yet)."""
    from benchctl.solve import trace_record

    truth_path = Path(recording.path) / "sim-truth.yaml"
    truth = Calibration.read(truth_path) if truth_path.exists() else None
    return write_report(path, cal, verdicts, overall, recording, trace_record(recording), comparisons, truth,
                        limits=limits, ekf_history=ekf_history, earlier=earlier_results(store_path, cal))


def earlier_results(store_path, cal: Calibration) -> list:
    """The DUT's stored results (oldest first) from the results database at ``store_path`` (SQLite path or
    PostgreSQL URL), or [] (none, or unreachable: the report goes on without them)."""
    serial = cal.imu.get("serial")
    if store_path is None or not serial:
        return []
    try:
        from benchctl.store import ResultStore, is_url

        if not is_url(store_path) and not Path(store_path).exists():
            return []  # no database yet: nothing earlier (and none is created here)
        with ResultStore(store_path) as store:
            return list(store.history(str(serial)))
    except Exception:  # noqa: BLE001 - history is context; its absence must not cost the report
        return []


def write_report(path, cal: Calibration, verdicts=(), overall=None, recording=None, trace=None, comparisons=(),
                 truth: Calibration | None = None, **figures) -> Path:
    """Write the page (``figures``: the keyword arguments of :func:`render_report`)."""
    path = Path(path)
    path.write_text(render_report(cal, verdicts, overall, recording, trace, comparisons, truth, **figures),
                    encoding="utf-8")
    return path

"""Looking across runs: the parameters of stored results as numbers, Shewhart individuals control charts per
station, yield per procedure and station, and the station self-check on its reference IMU.

Control limits (an individuals chart, Montgomery, *Introduction to Statistical Quality Control*, 6.4): centre
line the mean of the baseline results, sigma = mean moving range / d2 with d2 = 1.128 (the spread between
consecutive results, which a slow drift does not inflate the way the plain standard deviation does), limits
centre +- 3 sigma. The baseline is the first ``baseline`` results of the series (all when fewer), so a station
that drifts later shows points beyond its own limits.
"""

from __future__ import annotations

import datetime as _dt
import html
from dataclasses import dataclass

import numpy as np

D2 = 1.128  # E[moving range of 2] / sigma for a normal variable
TRIADS = (("accelerometer", "S_f", "b_f", "m/s^2"), ("gyroscope", "S_w", "b_w", "rad/s"))
AXES = "xyz"


def parameters(cal) -> dict[str, float]:
    """Named numbers of one calibration: ``<triad>.scale_<a>`` (S_aa - 1), ``<triad>.misalign_<ab>`` (S_ab, a !=
    b; dimensionless), ``<triad>.bias_<a>`` (m/s^2 or rad/s)."""
    out = {}
    for triad, s_name, b_name, _ in TRIADS:
        S, b = np.asarray(getattr(cal, s_name)), np.asarray(getattr(cal, b_name))
        for i, a in enumerate(AXES):
            out[f"{triad}.scale_{a}"] = float(S[i, i] - 1.0)
        for i, a in enumerate(AXES):
            for j, c in enumerate(AXES):
                if i != j:
                    out[f"{triad}.misalign_{a}{c}"] = float(S[i, j])
        for i, a in enumerate(AXES):
            out[f"{triad}.bias_{a}"] = float(b[i])
    return out


def parameter_sigmas(cal) -> dict[str, float]:
    """The 1-sigma the solver gave each of :func:`parameters` (0 where the result has none)."""
    out = {}
    for triad, s_name, b_name, _ in TRIADS:
        S = getattr(cal, s_name + "_std", None)
        b = getattr(cal, b_name + "_std", None)
        S = np.zeros((3, 3)) if S is None else np.asarray(S)
        b = np.zeros(3) if b is None else np.asarray(b)
        for i, a in enumerate(AXES):
            out[f"{triad}.scale_{a}"] = float(S[i, i])
        for i, a in enumerate(AXES):
            for j, c in enumerate(AXES):
                if i != j:
                    out[f"{triad}.misalign_{a}{c}"] = float(S[i, j])
        for i, a in enumerate(AXES):
            out[f"{triad}.bias_{a}"] = float(b[i])
    return out


def unit_of(name: str) -> tuple[str, float]:
    """Display unit and factor of a parameter: ppm for scale and misalignment, the bias's own SI unit."""
    if ".bias_" in name:
        return ("m/s^2" if name.startswith("accelerometer") else "rad/s"), 1.0
    return "ppm", 1e6


@dataclass
class ControlSeries:
    """One parameter's values over time with its limits; ``out``: indices beyond the limits."""

    name: str
    times: list[_dt.datetime]
    values: np.ndarray
    centre: float
    sigma: float
    baseline: int

    @property
    def lower(self) -> float:
        return self.centre - 3 * self.sigma

    @property
    def upper(self) -> float:
        return self.centre + 3 * self.sigma

    @property
    def out(self) -> list[int]:
        return [i for i, v in enumerate(self.values) if not self.lower <= v <= self.upper]


def control_series(name: str, times, values, baseline: int = 20, sigma_floor: float = 0.0) -> ControlSeries:
    """``sigma_floor``: the least sigma (the results' own uncertainty: a baseline of a few results of one IMU
    can happen to lie closer together than its calibrations can tell apart)."""
    values = np.asarray(values, float)
    base = values[: max(2, min(baseline, len(values)))]
    sigma = float(np.mean(np.abs(np.diff(base))) / D2) if len(base) >= 2 else 0.0
    sigma = max(sigma, float(sigma_floor))
    return ControlSeries(name, list(times), values, float(np.mean(base)), sigma, len(base))


def parse_time(text: str | None) -> _dt.datetime:
    if not text:
        return _dt.datetime.fromtimestamp(0, _dt.timezone.utc)
    return _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))


def station_series(results, baseline: int = 20, floor: bool = False) -> dict[str, dict[str, ControlSeries]]:
    """{station: {parameter: series}} over ``results`` (StoredResult, oldest first); ``floor``: sigma at least
    the median 1-sigma the solver gave the baseline results (one IMU's series, as in :func:`self_check`)."""
    by_station: dict[str, list] = {}
    for r in results:
        by_station.setdefault(r.station or "?", []).append(r)
    out = {}
    for station, rows in sorted(by_station.items()):
        params = [parameters(r.calibration) for r in rows]
        sigmas = [parameter_sigmas(r.calibration) for r in rows[:baseline]] if floor else []
        times = [parse_time(r.created_at) for r in rows]
        out[station] = {name: control_series(name, times, [p[name] for p in params], baseline,
                                             float(np.median([s[name] for s in sigmas])) if floor else 0.0)
                        for name in params[0]}
    return out


def yields(results) -> list[dict]:
    """Pass / marginal / fail counts per (procedure, station)."""
    table: dict[tuple, dict] = {}
    for r in results:
        row = table.setdefault((r.procedure or "?", r.station or "?"),
                               {"procedure": r.procedure or "?", "station": r.station or "?", "PASS": 0,
                                "MARGINAL": 0, "FAIL": 0, "none": 0})
        row[r.verdict if r.verdict in ("PASS", "MARGINAL", "FAIL") else "none"] += 1
    rows = sorted(table.values(), key=lambda d: (d["procedure"], d["station"]))
    for row in rows:
        n = row["PASS"] + row["MARGINAL"] + row["FAIL"] + row["none"]
        row["n"] = n
        row["yield"] = (row["PASS"] + row["MARGINAL"]) / n if n else 0.0
    return rows


def self_check(results, reference: str, every_days: float, baseline: int = 20,
               now: _dt.datetime | None = None) -> dict:
    """The station's reference IMU: its latest result against the control limits of its own first ``baseline``
    calibrations (every parameter; sigma at least the median 1-sigma the solver gave them), and whether its
    scheduled calibration is overdue. ``results``: that station's, oldest first."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    rows = [r for r in results if r.dut_serial == reference]
    if not rows:
        return {"reference": reference, "n": 0, "overdue": True, "flagged": [], "in_control": False,
                "message": f"no result of the reference IMU {reference} yet"}
    params = [parameters(r.calibration) for r in rows]
    sigmas = [parameter_sigmas(r.calibration) for r in rows]
    times = [parse_time(r.created_at) for r in rows]
    flagged = []
    for name in params[0]:
        floor = float(np.median([s[name] for s in sigmas[:baseline]]))
        series = control_series(name, times, [p[name] for p in params], baseline, floor)
        if len(rows) > series.baseline and (len(rows) - 1) in series.out:
            unit, k = unit_of(name)
            flagged.append({"parameter": name, "value": series.values[-1] * k, "centre": series.centre * k,
                            "lower": series.lower * k, "upper": series.upper * k, "unit": unit})
    age_days = (now - times[-1]).total_seconds() / 86400.0
    overdue = age_days > every_days
    return {"reference": reference, "n": len(rows), "last": rows[-1].created_at, "age_days": age_days,
            "every_days": every_days, "overdue": overdue, "flagged": flagged,
            "in_control": not flagged and not overdue}


# ---------------------------------------------------------------------------------------------- the page
def chart_page(results, *, title: str = "benchctl control charts", baseline: int = 20,
               reference: str | None = None, reference_baseline: int = 4) -> str:
    """A self-contained HTML page: per station every parameter's individuals chart, then yield per procedure
    and station (plots as inline SVG)."""
    from benchctl.figures import figure_svg, pyplot

    plt = pyplot()
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>"
             "body{font-family:sans-serif;margin:1.5em;color:#222} .grid{display:flex;flex-wrap:wrap;gap:4px}"
             ".grid svg{width:330px;height:auto} table{border-collapse:collapse} td,th{border:1px solid #bbb;"
             "padding:2px 8px;text-align:right} .flag{color:#c00;font-weight:bold}</style></head><body>",
             f"<h1>{html.escape(title)}</h1><p>{len(results)} results. Individuals charts: centre = mean of the "
             f"first {baseline} results of each station, limits = centre &plusmn; 3 sigma with sigma = mean "
             "moving range / 1.128; red points are beyond the limits.</p>"]
    fleet = [r for r in results if r.dut_serial != reference]
    for station, series in station_series(fleet, baseline).items():
        flagged = sum(1 for s in series.values() if s.out)
        parts.append(f"<h2>Station {html.escape(station)}</h2><p>{len(next(iter(series.values())).values)} "
                     f"results; <span class='{'flag' if flagged else ''}'>{flagged} of {len(series)} parameters "
                     "with points beyond their limits</span></p><div class='grid'>")
        parts.extend(_series_svg(plt, figure_svg, s) for s in series.values())
        parts.append("</div>")
    if reference:
        ref_rows = [r for r in results if r.dut_serial == reference]
        for station, series in station_series(ref_rows, reference_baseline, floor=True).items():
            parts.append(f"<h2>Self-check: reference IMU {html.escape(reference)} on {html.escape(station)}</h2>"
                         f"<p>limits from its first {reference_baseline} calibrations (sigma at least the solver's own "
                         "1-sigma)</p><div class='grid'>")
            parts.extend(_series_svg(plt, figure_svg, s) for s in series.values())
            parts.append("</div>")
    rows = yields(results)
    parts.append("<h2>Yield per procedure and station</h2>")
    if rows:
        fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(rows)), 2.8))
        labels = [f"{r['procedure']}\n{r['station']}" for r in rows]
        ax.bar(labels, [100 * r["yield"] for r in rows], color="#4a8")
        for i, r in enumerate(rows):
            ax.text(i, 100 * r["yield"] + 1, f"{100 * r['yield']:.0f}% of {r['n']}", ha="center", fontsize=8)
        ax.set_ylim(0, 110)
        ax.set_ylabel("yield (pass + marginal), %")
        parts.append(figure_svg(fig))
        parts.append("<table><tr><th>procedure</th><th>station</th><th>n</th><th>pass</th><th>marginal</th>"
                     "<th>fail</th><th>yield</th></tr>" + "".join(
                         f"<tr><td>{html.escape(r['procedure'])}</td><td>{html.escape(r['station'])}</td>"
                         f"<td>{r['n']}</td><td>{r['PASS']}</td><td>{r['MARGINAL']}</td><td>{r['FAIL']}</td>"
                         f"<td>{100 * r['yield']:.1f}%</td></tr>" for r in rows) + "</table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _series_svg(plt, figure_svg, s: ControlSeries) -> str:
    unit, k = unit_of(s.name)
    fig, ax = plt.subplots(figsize=(3.6, 1.9))
    x = np.arange(1, len(s.values) + 1)
    ax.plot(x, s.values * k, "-o", color="#36a", markersize=2.5, linewidth=0.8)
    out = s.out
    if out:
        ax.plot(x[out], s.values[out] * k, "o", color="#d00", markersize=3.5)
    for level, style in ((s.centre, "-"), (s.lower, "--"), (s.upper, "--")):
        ax.axhline(level * k, color="#888", linestyle=style, linewidth=0.8)
    ax.axvspan(0.5, s.baseline + 0.5, color="#eee", zorder=0)
    ax.set_title(f"{s.name} [{unit}]" + (f"  {len(out)} out" if out else ""), fontsize=8,
                 color="#c00" if out else "#222")
    ax.tick_params(labelsize=6)
    ax.set_xlabel("result (oldest first)", fontsize=6)
    return figure_svg(fig)

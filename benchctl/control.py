"""Looking across runs: the parameters of stored results as numbers, Shewhart individuals control charts per
station with run rules, yield per procedure and station, and the station self-check on its reference IMU.

An individuals chart (Montgomery, *Introduction to Statistical Quality Control*, 6.4): the first ``baseline``
results of a series set its centre (their mean) and sigma (their mean moving range / 1.128, which a slow drift
inflates less than the plain standard deviation); every later result is judged by the run rules of
:mod:`benchctl.control_rules` (beyond the limits, 2 of 3 and 4 of 5 beyond their zones, a run on one side, a
trend), each with its threshold set by its false-alarm probability marginal over the baseline's own sampling
error. The classic centre +- 3 sigma of a 12-result baseline is too narrow: its sigma is off by 25 % (one
standard deviation) and its centre by 0.29 sigma, so an in-control result falls outside 1.8 % of the time, 7
times the 0.27 % the limits promise (the fleet charts' false alarms); from 12 results the same 0.27 % is 4.30
sigma, from 20 it is 3.72.

A chart page judges each chart at the Western Electric rate (every rule 0.27 % per point). The self-check judges
all 24 parameters of its reference IMU at once and holds the whole station to ``false_alarm`` per calibration
(each rule of each parameter at false_alarm / 120).
"""

from __future__ import annotations

import datetime as _dt
import html
from dataclasses import dataclass, field

import numpy as np

from benchctl.control_rules import (D2, RULES, WESTERN_ELECTRIC_A, RuleSet, floor_credible, rule_set,
                                    signal_table)

TRIADS = (("accelerometer", "S_f", "b_f", "m/s^2"), ("gyroscope", "S_w", "b_w", "rad/s"))
AXES = "xyz"
FLEET_BASELINE = 20  # results that set a station's fleet limits
REFERENCE_BASELINE = 5  # calibrations of the reference IMU that set its limits (a few weeks of a weekly check)
SELF_CHECK_FALSE_ALARM = 0.01  # probability that an in-control reference calibration raises any signal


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
    """One parameter's values over time with its limits and run rules; ``signals``: {index: [rules]} of the
    judged results (those after the baseline) at which a rule signals."""

    name: str
    times: list[_dt.datetime]
    values: np.ndarray
    centre: float
    sigma: float
    baseline: int
    rules: RuleSet
    signals: dict[int, list[str]] = field(default_factory=dict)

    @property
    def lower(self) -> float:
        return self.centre - self.rules.k1 * self.sigma

    @property
    def upper(self) -> float:
        return self.centre + self.rules.k1 * self.sigma

    @property
    def out(self) -> list[int]:
        """Every result (baseline included) beyond the limits."""
        return [i for i, v in enumerate(self.values) if not self.lower <= v <= self.upper]


def control_series(name: str, times, values, baseline: int = FLEET_BASELINE, sigma_floor: float = 0.0,
                   false_alarm: float = WESTERN_ELECTRIC_A) -> ControlSeries:
    """One parameter's chart. ``sigma_floor``: the least sigma (the results' own uncertainty: a baseline of a few
    results of one IMU can happen to lie closer together than its calibrations can tell apart);
    ``false_alarm``: each rule's probability of signalling at an in-control result."""
    return control_table([name], times, np.asarray(values, float)[:, None], baseline, [sigma_floor],
                         false_alarm)[0]


def control_table(names, times, values, baseline: int = FLEET_BASELINE, sigma_floors=None,
                  false_alarm: float = WESTERN_ELECTRIC_A) -> list[ControlSeries]:
    """Every parameter's chart at once: ``values`` of shape (results, parameters), oldest first."""
    x = np.asarray(values, float)
    base = x[:max(2, min(baseline, len(x)))]
    m = len(base)
    sigma = np.mean(np.abs(np.diff(base, axis=0)), axis=0) / D2 if m >= 2 else np.zeros(x.shape[1])
    floors = np.zeros(x.shape[1]) if sigma_floors is None else np.asarray(sigma_floors, float)
    floored = np.array([floor_credible(s, f, m) for s, f in zip(sigma, floors)], bool)
    sigma = np.where(floored, np.maximum(sigma, floors), sigma)
    centre = np.mean(base, axis=0)
    out: list[ControlSeries | None] = [None] * x.shape[1]
    for with_floor in (False, True):
        cols = np.flatnonzero(floored == with_floor)
        if not len(cols):
            continue
        rules = rule_set(false_alarm, m, with_floor)
        table = signal_table(x[:, cols], centre[cols], sigma[cols], m, rules)
        for j, col in enumerate(cols):
            fired = table[:, :, j]
            marks = {int(n): [r for r, f in zip(RULES, fired[:, n]) if f] for n in np.flatnonzero(fired.any(0))}
            out[col] = ControlSeries(names[col], list(times), x[:, col], float(centre[col]), float(sigma[col]), m,
                                     rules, marks)
    return out


def parse_time(text: str | None) -> _dt.datetime:
    if not text:
        return _dt.datetime.fromtimestamp(0, _dt.timezone.utc)
    return _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))


def station_series(results, baseline: int = FLEET_BASELINE, floor: bool = False,
                   false_alarm: float = WESTERN_ELECTRIC_A) -> dict[str, dict[str, ControlSeries]]:
    """{station: {parameter: series}} over ``results`` (StoredResult, oldest first); ``floor``: sigma at least
    the median 1-sigma the solver gave the baseline results (one IMU's series, as in :func:`self_check`)."""
    by_station: dict[str, list] = {}
    for r in results:
        by_station.setdefault(r.station or "?", []).append(r)
    out = {}
    for station, rows in sorted(by_station.items()):
        names, values, floors = parameter_table(rows, baseline if floor else 0)
        times = [parse_time(r.created_at) for r in rows]
        out[station] = dict(zip(names, control_table(names, times, values, baseline, floors, false_alarm)))
    return out


def parameter_table(rows, floor_from: int = 0) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """(names, values of shape (results, parameters), floors): the parameters of ``rows`` (StoredResult-like:
    ``.calibration``) and, when ``floor_from`` > 0, each one's median 1-sigma over the first ``floor_from``."""
    params = [parameters(r.calibration) for r in rows]
    names = list(params[0])
    values = np.array([[p[n] for n in names] for p in params])
    if not floor_from:
        return names, values, None
    sigmas = [parameter_sigmas(r.calibration) for r in rows[:floor_from]]
    return names, values, np.median(np.array([[s[n] for n in names] for s in sigmas]), axis=0)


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


def self_check_rate(false_alarm: float = SELF_CHECK_FALSE_ALARM, n_parameters: int = 24) -> float:
    """Each rule's false-alarm probability on each parameter when ``n_parameters`` are judged at once and the
    whole calibration must raise a false signal with probability at most ``false_alarm`` (the union bound)."""
    return false_alarm / (len(RULES) * n_parameters)


def self_check(results, reference: str, every_days: float, baseline: int = REFERENCE_BASELINE,
               false_alarm: float = SELF_CHECK_FALSE_ALARM, now: _dt.datetime | None = None) -> dict:
    """The station's reference IMU: every parameter of its calibrations after the first ``baseline`` judged by
    the run rules against the limits of that baseline (sigma at least the median 1-sigma the solver gave it),
    the whole calibration at ``false_alarm`` (:func:`self_check_rate`); and whether its scheduled calibration is
    overdue. A signal stays: the station is out of control from its first signal on, until the limits are set
    again after the repair (a baseline that starts later: the results from then on). ``results``: that
    station's, oldest first."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    rows = [r for r in results if r.dut_serial == reference]
    out = {"reference": reference, "n": len(rows), "every_days": every_days, "false_alarm": false_alarm}
    if not rows:
        return {**out, "overdue": True, "flagged": [], "in_control": False,
                "message": f"no result of the reference IMU {reference} yet"}
    names, values, floors = parameter_table(rows, baseline)
    times = [parse_time(r.created_at) for r in rows]
    flagged = []
    for series in control_table(names, times, values, baseline, floors, self_check_rate(false_alarm, len(names))):
        if not series.signals:
            continue
        unit, k = unit_of(series.name)
        first = min(series.signals)
        flagged.append({"parameter": series.name, "unit": unit, "value": series.values[-1] * k,
                        "centre": series.centre * k, "lower": series.lower * k, "upper": series.upper * k,
                        "first": rows[first].created_at, "first_index": first,
                        "first_rules": series.signals[first], "first_value": series.values[first] * k,
                        "signals": len(series.signals), "signalled": sorted(series.signals),
                        "latest": (len(rows) - 1) in series.signals})
    flagged.sort(key=lambda f: (f["first_index"], f["parameter"]))
    m = min(max(2, baseline), len(rows))
    age_days = (now - times[-1]).total_seconds() / 86400.0
    overdue = age_days > every_days
    return {**out, "baseline": m, "judged": len(rows) - m, "last": rows[-1].created_at, "age_days": age_days,
            "overdue": overdue, "flagged": flagged,
            "out_of_control_since": flagged[0]["first"] if flagged else None,
            "in_control": not flagged and not overdue}


def run_start_warning(store_target, station_id: str, schedule: dict,
                      now: _dt.datetime | None = None) -> dict | None:
    """What a run on a station with a self-check schedule (station file ``self_check:``) warns of at its start:
    the reference IMU's calibration overdue (or never made), or the station out of control; None when it is in
    control. The database not answering is itself said (the run goes on either way)."""
    from benchctl.store import ResultStore, describe

    reference = schedule["reference"]
    try:
        with ResultStore(store_target) as store:
            rows = store.query(station=station_id, dut=reference)
    except Exception as exc:  # noqa: BLE001 - the schedule is advice; the run does not depend on it
        return {"reference": reference, "message": f"self-check of station {station_id} not known: "
                f"{describe(store_target)}: {type(exc).__name__}: {exc}"}
    check = self_check(rows, reference, schedule["every_days"], schedule.get("baseline", REFERENCE_BASELINE),
                       schedule.get("false_alarm", SELF_CHECK_FALSE_ALARM), now)
    if check["in_control"]:
        return None
    said = []
    if check["n"] == 0:
        said.append(f"the reference IMU {reference} has no calibration on station {station_id} yet")
    elif check["overdue"]:
        said.append(f"the reference IMU {reference} was last calibrated {check['age_days']:.1f} days ago (every "
                    f"{check['every_days']:g} days)")
    if check["flagged"]:
        said.append(f"the station is out of control since {str(check['out_of_control_since'])[:19]} "
                    f"({', '.join(f['parameter'] for f in check['flagged'][:3])}"
                    f"{', ...' if len(check['flagged']) > 3 else ''})")
    return {"reference": reference, "overdue": check["overdue"], "out_of_control": bool(check["flagged"]),
            "message": "self-check: " + "; ".join(said) + f" (benchctl results selfcheck --station {station_id})"}


# ---------------------------------------------------------------------------------------------- the page
def chart_page(results, *, title: str = "benchctl control charts", baseline: int = FLEET_BASELINE,
               reference: str | None = None, reference_baseline: int = REFERENCE_BASELINE,
               false_alarm: float = SELF_CHECK_FALSE_ALARM) -> str:
    """A self-contained HTML page: per station every parameter's individuals chart with its run rules' signals
    (the reference IMU's calibrations apart, judged as :func:`self_check` judges them), then yield per procedure
    and station (plots as inline SVG)."""
    from benchctl.figures import figure_svg, pyplot

    plt = pyplot()
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>"
             "body{font-family:sans-serif;margin:1.5em;color:#222} .grid{display:flex;flex-wrap:wrap;gap:4px}"
             ".grid svg{width:330px;height:auto} table{border-collapse:collapse} td,th{border:1px solid #bbb;"
             "padding:2px 8px;text-align:right} .flag{color:#c00;font-weight:bold}</style></head><body>",
             f"<h1>{html.escape(title)}</h1><p>{len(results)} results. Individuals charts: the first {baseline} "
             "results of each station (grey band) set the centre (their mean) and sigma (mean moving range / "
             "1.128); every later result is judged by the run rules (beyond the limits, 2 of 3 or 4 of 5 beyond "
             "their zones, a run on one side of the centre, a steady trend), each rule at a false-alarm "
             f"probability of {100 * WESTERN_ELECTRIC_A:.2f} % per result with the baseline's own sampling error "
             "counted (so the limits lie wider than 3 sigma of a short baseline). Dashed: the limits; dotted: the "
             "zones of the 2-of-3 and 4-of-5 rules; red: results at which a rule signals.</p>"]
    fleet = [r for r in results if r.dut_serial != reference]
    for station, series in station_series(fleet, baseline).items():
        parts.append(_station_section(f"Station {station}", series, plt, figure_svg))
    if reference:
        ref_rows = [r for r in results if r.dut_serial == reference]
        rate = self_check_rate(false_alarm)
        for station, series in station_series(ref_rows, reference_baseline, floor=True, false_alarm=rate).items():
            parts.append(_station_section(
                f"Self-check: reference IMU {reference} on {station}", series, plt, figure_svg,
                f"limits from its first {reference_baseline} calibrations (sigma at least the solver's own "
                f"1-sigma); all its parameters judged at once: a false alarm in at most {100 * false_alarm:g} % "
                "of in-control calibrations"))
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


def _station_section(heading: str, series: dict[str, ControlSeries], plt, figure_svg, note: str = "") -> str:
    flagged = sum(1 for s in series.values() if s.signals)
    first = next(iter(series.values()))
    rules = first.rules
    return "".join([
        f"<h2>{html.escape(heading)}</h2><p>{len(first.values)} results{'; ' + html.escape(note) if note else ''}; "
        f"rules: beyond {rules.k1:.2f} sigma, 2 of 3 beyond {rules.k2:.2f}, 4 of 5 beyond {rules.k3:.2f}, a run "
        f"of {rules.run}, a trend of {rules.trend}; <span class='{'flag' if flagged else ''}'>{flagged} of "
        f"{len(series)} parameters signal</span></p><div class='grid'>",
        *(_series_svg(plt, figure_svg, s) for s in series.values()), "</div>"])


def _series_svg(plt, figure_svg, s: ControlSeries) -> str:
    unit, k = unit_of(s.name)
    fig, ax = plt.subplots(figsize=(3.6, 1.9))
    x = np.arange(1, len(s.values) + 1)
    ax.plot(x, s.values * k, "-o", color="#36a", markersize=2.5, linewidth=0.8)
    marked = sorted(s.signals)
    if marked:
        ax.plot(x[marked], s.values[marked] * k, "o", color="#d00", markersize=3.5)
    for level, style in ((s.centre, "-"), (s.lower, "--"), (s.upper, "--")):
        ax.axhline(level * k, color="#888", linestyle=style, linewidth=0.8)
    for z in (s.rules.k2, s.rules.k3):
        for side in (1, -1):
            ax.axhline((s.centre + side * z * s.sigma) * k, color="#bbb", linestyle=":", linewidth=0.6)
    ax.axvspan(0.5, s.baseline + 0.5, color="#eee", zorder=0)
    ax.set_title(f"{s.name} [{unit}]" + (f"  {len(marked)} signalled" if marked else ""), fontsize=8,
                 color="#c00" if marked else "#222")
    ax.tick_params(labelsize=6)
    ax.set_xlabel("result (oldest first)", fontsize=6)
    return figure_svg(fig)

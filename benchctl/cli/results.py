"""``benchctl results list|show|history|export|chart|selfcheck|sync``: looking across runs in the results
database (SQLite file or PostgreSQL URL, as ``run --store`` takes it)."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from benchctl.cli.common import number
from benchctl.control import FLEET_BASELINE, REFERENCE_BASELINE, SELF_CHECK_FALSE_ALARM
from benchctl.errors import EXIT_ABORTED, EXIT_FAIL, EXIT_PASS, BenchctlError, InputError

ACTIONS = ("list", "show", "history", "export", "chart", "selfcheck", "sync")


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=ACTIONS, help="list results, show one, a DUT's history, export with every "
                   "parameter, control charts (HTML), the station self-check, deliver an outbox")
    p.add_argument("id", nargs="?", type=number("id", low=1, high=2**63 - 1, integer=True), help="show: the result id")
    p.add_argument("--store", metavar="DB", default="runs/results.sqlite",
                   help="SQLite file or postgresql:// URL (default runs/results.sqlite)")
    p.add_argument("--dut", metavar="SERIAL")
    p.add_argument("--station", metavar="ID")
    p.add_argument("--procedure", metavar="NAME")
    p.add_argument("--since", metavar="DATE", help="ISO date or time (UTC), on the time the run made the result")
    p.add_argument("--limit", type=number("--limit", low=1, high=10**9, integer=True), help="at most this many (list: the newest)")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true")
    fmt.add_argument("--csv", action="store_true")
    p.add_argument("--out", metavar="FILE", help="chart: the HTML page (default control-charts.html)")
    p.add_argument("--baseline", type=number("--baseline", low=2, high=10**6, integer=True), default=None,
                   help=f"chart: a station's first results that set its limits (default {FLEET_BASELINE}); "
                   f"selfcheck: the reference IMU's (default: the station file's, else {REFERENCE_BASELINE})")
    p.add_argument("--reference", metavar="SERIAL", help="chart, selfcheck: the station's reference IMU (its "
                   "calibrations are charted apart from the station's DUTs)")
    p.add_argument("--every-days", type=number("--every-days", low=0, high=3650, low_open=True, unit="days"),
                   default=7.0, help="selfcheck: its schedule (default 7 days)")
    p.add_argument("--false-alarm", type=number("--false-alarm", low=0, high=0.5, low_open=True),
                   default=SELF_CHECK_FALSE_ALARM, metavar="P",
                   help="chart, selfcheck: probability that an in-control reference calibration is flagged "
                   f"(default {SELF_CHECK_FALSE_ALARM:g})")
    p.add_argument("--station-file", metavar="FILE", help="chart, selfcheck: take --station, --reference, "
                   "--every-days, the reference's baseline, --false-alarm and --store from a station file (self_check: "
                   "{reference, every_days, baseline, false_alarm}, store)")
    p.add_argument("--outbox", metavar="DIR", default="runs/outbox", help="sync: the outbox to deliver")


def run(args: argparse.Namespace) -> int:
    from benchctl.store import ResultStore

    try:
        if args.action in ("selfcheck", "chart") and args.station_file:
            _from_station_file(args)
        if not 0 < args.false_alarm < 0.5:
            raise InputError(f"--false-alarm: expected a probability between 0 and 0.5, got {args.false_alarm:g}")
        if args.baseline is not None and args.baseline < 2:
            raise InputError(f"--baseline: expected at least 2 results, got {args.baseline}")
        if args.action == "sync":
            return _sync(args)
        with ResultStore(args.store) as store:
            return ACTION_FUNCS[args.action](args, store)
    except BenchctlError as exc:
        print(f"benchctl results: {exc}", file=sys.stderr)
        return exc.exit_code
    except ImportError as exc:
        print(f"benchctl results: {exc}", file=sys.stderr)
        return EXIT_ABORTED


def _from_station_file(args) -> None:
    from benchctl.station import StationError, load_station

    try:
        config = load_station(args.station_file)
    except StationError as exc:
        raise InputError(str(exc)) from None
    if not config.self_check:
        raise InputError(f"{args.station_file}: no self_check: {{reference: SERIAL, every_days: N}}")
    args.station = args.station or config.id
    args.reference = args.reference or config.self_check["reference"]
    args.every_days = config.self_check["every_days"]
    args.reference_baseline = config.self_check.get("baseline")
    args.false_alarm = config.self_check.get("false_alarm", args.false_alarm)
    if config.store:
        args.store = config.store


def _query(args, store, **kw):
    return store.query(dut=args.dut, station=args.station, procedure=args.procedure, since=args.since, **kw)


def _row(r) -> dict:
    return {"id": r.id, "created_at": r.created_at, "dut": r.dut_serial, "station": r.station,
            "position": r.position, "procedure": r.procedure, "verdict": r.verdict, "method": r.method,
            "operator": r.operator, "run_dir": r.run_dir, "uid": r.uid, "stored_at": r.stored_at}


def _emit(args, rows: list[dict], columns: list[str]) -> None:
    if args.json:
        print(json.dumps(rows, indent=1, default=str))
    elif args.csv:
        writer = csv.DictWriter(sys.stdout, fieldnames=list(rows[0]) if rows else columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    else:
        widths = {c: max([len(c)] + [len(_cell(r.get(c))) for r in rows]) for c in columns}
        print("  ".join(c.ljust(widths[c]) for c in columns))
        for r in rows:
            print("  ".join(_cell(r.get(c)).ljust(widths[c]) for c in columns))
        print(f"({len(rows)} result{'s' if len(rows) != 1 else ''})")


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)[:19] if isinstance(value, str) and len(str(value)) > 19 and "T" in str(value) else str(value)


def _list(args, store) -> int:
    results = _query(args, store, limit=args.limit, newest_first=args.limit is not None)
    if args.limit is not None:
        results = results[::-1]
    _emit(args, [_row(r) for r in results], ["id", "created_at", "dut", "station", "position", "procedure",
                                             "verdict", "method"])
    return EXIT_PASS


def _show(args, store) -> int:
    if args.id is None:
        print("benchctl results show: give the result id (benchctl results list shows them)", file=sys.stderr)
        return EXIT_ABORTED
    r = store.get(args.id)
    if r is None:
        print(f"benchctl results show: no result {args.id} in {args.store}", file=sys.stderr)
        return EXIT_ABORTED
    if args.json:
        print(json.dumps({**_row(r), "calibration": r.calibration.to_dict()}, indent=1, default=str))
    else:
        for key, value in _row(r).items():
            print(f"{key:<11} {_cell(value)}")
        print("\n" + r.calibration.summary())
    return EXIT_PASS


def _history(args, store) -> int:
    if not args.dut:
        print("benchctl results history: give --dut SERIAL", file=sys.stderr)
        return EXIT_ABORTED
    return _export(args, store, columns=["id", "created_at", "station", "verdict", "accelerometer.scale_x",
                                         "accelerometer.bias_x", "gyroscope.scale_x", "gyroscope.bias_x"])


def _export(args, store, columns=None) -> int:
    from benchctl.control import parameters

    rows = [{**_row(r), **parameters(r.calibration)} for r in _query(args, store)]
    if columns is None and not (args.json or args.csv):
        args.csv = True  # export: every parameter, a table would not fit a terminal
    _emit(args, rows, columns or (list(rows[0]) if rows else ["id"]))
    return EXIT_PASS


def _chart(args, store) -> int:
    from benchctl.control import chart_page

    results = _query(args, store)
    if not results:
        print(f"benchctl results chart: no results match in {args.store}", file=sys.stderr)
        return EXIT_ABORTED
    out = Path(args.out or "control-charts.html")
    out.write_text(chart_page(results, baseline=args.baseline or FLEET_BASELINE, reference=args.reference,
                              reference_baseline=_reference_baseline(args, chart=True),
                              false_alarm=args.false_alarm),
                   encoding="utf-8")
    print(f"wrote {out} ({len(results)} results)")
    return EXIT_PASS


def _reference_baseline(args, chart: bool = False) -> int:
    """The reference IMU's baseline: --baseline (selfcheck; in a chart it is the station's), the station file's
    self_check.baseline, or REFERENCE_BASELINE."""
    given = None if chart else args.baseline
    return given or getattr(args, "reference_baseline", None) or REFERENCE_BASELINE


def _selfcheck(args, store) -> int:
    from benchctl.control import self_check

    if not (args.station and args.reference):
        print("benchctl results selfcheck: give --station ID and --reference SERIAL (or --station-file FILE)",
              file=sys.stderr)
        return EXIT_ABORTED
    check = self_check(store.query(station=args.station, dut=args.reference, since=args.since), args.reference,
                       args.every_days, _reference_baseline(args), args.false_alarm)
    if args.json:
        print(json.dumps(check, indent=1, default=str))
    else:
        print(self_check_text(args.station, check))
    return EXIT_PASS if check["in_control"] else EXIT_FAIL


def self_check_text(station: str, check: dict) -> str:
    """The self-check for a person: schedule, the rules' false-alarm rate, each flagged parameter, the verdict."""
    if check["n"] == 0:
        return f"station {station}: {check['message']}: SELF-CHECK DUE"
    lines = [f"station {station}, reference IMU {check['reference']}: {check['n']} calibrations, the last "
             f"{check['age_days']:.1f} days ago (every {check['every_days']:g} days"
             f"{': OVERDUE' if check['overdue'] else ''}); limits from the first {check['baseline']}, "
             f"{check['judged']} judged by the run rules (an in-control calibration flagged with probability "
             f"at most {check['false_alarm']:g})"]
    for f in check["flagged"]:
        lines.append(f"  FLAGGED {f['parameter']:<26} since {str(f['first'])[:19]} ({', '.join(f['first_rules'])} "
                     f"at {f['first_value']:+.4g} {f['unit']}); latest {f['value']:+.4g} {f['unit']}, limits "
                     f"[{f['lower']:+.4g}, {f['upper']:+.4g}], centre {f['centre']:+.4g}; {f['signals']} signal(s)")
    if check["in_control"]:
        lines.append("IN CONTROL")
    elif check["flagged"]:
        lines.append(f"OUT OF CONTROL since {str(check['out_of_control_since'])[:19]} (after the repair, set the "
                     "limits again: --since DATE)")
    else:
        lines.append("SELF-CHECK DUE")
    return "\n".join(lines)


def _sync(args) -> int:
    from benchctl.store import ResultStore, describe
    from benchctl.store.outbox import Outbox

    box = Outbox(args.outbox)
    waiting = len(box.pending())
    with ResultStore(args.store) as store:
        delivered = box.flush(store)
    print(f"delivered {len(delivered)} of {waiting} waiting result(s) from {args.outbox} to {describe(args.store)}")
    return EXIT_PASS


ACTION_FUNCS = {"list": _list, "show": _show, "history": _history, "export": _export, "chart": _chart,
                "selfcheck": _selfcheck}

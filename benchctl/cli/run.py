"""``benchctl run PROCEDURE`` and ``benchctl run --resume RUN``: the technician's main job.

Without ``--station`` the simulated station runs (emulated MTi on a pty, emulated ODrive on a virtual CAN bus,
virtual clock), so ``benchctl run procedures/paper-T40.yaml --yes`` works on any machine. Exit codes: 0 pass
(or marginal), 1 fail, 2 aborted or bad input, 3 the bench's own fault (disk, database, a driver); errors reach
the user as one line through :func:`benchctl.cli.main`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from benchctl.cli.common import number
from benchctl.errors import (EXIT_ABORTED, EXIT_BENCH_FAULT, EXIT_FAIL, EXIT_PASS, BenchFault, InputError,
                             exit_code_of)
from benchctl.interrupts import Interrupts
from benchctl.operators import AutoOperator, ConsoleOperator, load_answers
from benchctl.plan_check import refusal, station_plan_problems
from benchctl.reporters import ConsoleReporter, JsonReporter
from benchctl.resume import resume_info
from benchctl.runner import ResumeState, Runner, RunResult, new_run_dir, run_dir_name  # noqa: F401  run_dir_name: re-exported


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("procedure", nargs="?", help="procedure file (YAML), e.g. procedures/paper-T40.yaml")
    p.add_argument("--resume", metavar="RUN", help="continue an aborted run from its last complete mounting")
    p.add_argument("--station", metavar="FILE", help="station file (default: the simulated station)")
    p.add_argument("--out", metavar="RUN", help="run directory (default: runs/<UTC time>-<procedure>)")
    p.add_argument("--dut", metavar="SERIAL", help="device-under-test serial (default: the IMU's device id)")
    p.add_argument("--operator", default="", metavar="NAME", help="who runs the bench (goes into the result)")
    p.add_argument("--yes", action="store_true", help="confirm every mounting prompt (CI, automatic fixtures)")
    p.add_argument("--answers", metavar="FILE", help="answers to the prompts, a YAML list like [yes, yes, abort]")
    p.add_argument("--realtime", action="store_true", help="simulated station at wall-clock pace")
    p.add_argument("--speed", type=number("--speed", low=0.1, high=1000), default=None, metavar="X",
                   help="simulated station: virtual clock speed-up (default 50; lower it on a slow machine)")
    p.add_argument("--seed", type=number("--seed", low=0, high=2**32 - 1, integer=True), default=None,
                   help="simulated station: seed of the simulated IMU")
    p.add_argument("--imus", type=number("--imus", low=1, high=8, integer=True), default=None, metavar="N",
                   help="simulated station: N emulated IMUs on the fixture (1-8; each DUT in RUN/<serial>/)")
    p.add_argument("--no-solve", action="store_true", help="record only; solve later with benchctl solve")
    p.add_argument("--store", metavar="DB", help="results database to add the result to: an SQLite file or a "
                   "postgresql://USER@HOST:PORT/DB URL (default: the station file's store, else results.sqlite "
                   "beside the run directory; 'none' to skip)")
    p.add_argument("--outbox", metavar="DIR", help="where results wait while the database cannot be reached "
                   "(default: the station file's outbox, else outbox/ beside the run directory)")
    p.add_argument("--json", action="store_true", help="one JSON object per event on stdout, for automation")


# ============================================================================================== run
def _default_run_dir(procedure_name: str) -> Path:
    return new_run_dir("runs", procedure_name)


def _print_result(result: RunResult, station, out) -> None:
    if result.duts:
        _print_duts(result, out)
        return
    if result.calibration is None:
        return
    cal = result.calibration
    print("", file=out)
    print(cal.summary(), file=out)
    if result.verdicts:
        print("\nacceptance checks:", file=out)
        for v in result.verdicts:
            print(f"  {v.name:<28} {v.value:+.4g}  limit {v.limit:.4g}  {v.verdict}", file=out)
    truth_path = result.run_dir / "sim-truth.yaml"
    if truth_path.exists():
        from benchctl.calib.model import Calibration, truth_comparison

        print("\n" + truth_comparison(cal, Calibration.read(truth_path)), file=out)
    print(f"\nRESULT: {result.verdict}  ({result.run_dir / 'calibration.yaml'})", file=out)


def _load(args):
    """(procedure, station config, run directory, resume state, run.yaml of the run resumed) from the arguments;
    InputError (exit 2) for anything wrong with them."""
    from benchctl.procedure import load_procedure
    from benchctl.station import load_station, simulated_station_config

    if bool(args.procedure) == bool(args.resume):
        raise InputError("give a procedure file, or --resume RUN (not both)")
    if not args.resume:
        procedure = load_procedure(args.procedure)
        run_dir = Path(args.out) if args.out else _default_run_dir(procedure.name)
        overrides = {k: v for k, v in (("speed", args.speed), ("seed", args.seed), ("imus", args.imus))
                     if v is not None}
        if not args.station:
            config = simulated_station_config(**overrides)
        else:
            config = load_station(args.station)
            if overrides:
                if config.simulated is None:
                    raise InputError(f"--speed, --seed and --imus are for a simulated station; {args.station} "
                                     "names real drivers")
                config = dataclasses.replace(config, simulated={**config.simulated, **overrides})
        if args.dut and config.multi:
            raise InputError(f"--dut names one IMU; station {config.id!r} has {len(config.positions())} (each DUT "
                             "is named by the serial its IMU reports)")
        return procedure, config, run_dir, None, {}
    info = resume_info(args.resume)
    meta = info["meta"]
    proc_file = meta["procedure"].get("file")
    if not proc_file:
        raise InputError(f"{args.resume}/run.yaml: no procedure file recorded; cannot resume")
    procedure = load_procedure(proc_file)
    if procedure.sha256 != meta["procedure"].get("sha256"):
        raise InputError(f"{proc_file} changed since the run started (sha256 {procedure.sha256[:12]}..., "
                         f"recorded {str(meta['procedure'].get('sha256'))[:12]}...); restore it to resume")
    station_meta = meta.get("station") if isinstance(meta.get("station"), dict) else {}
    if station_meta.get("file"):
        config = load_station(station_meta["file"])
        if config.sha256 != station_meta.get("sha256"):
            print(f"benchctl run: note: {station_meta['file']} changed since the run started; resuming "
                  "with the file as it is now", file=sys.stderr)
    else:
        simulated = station_meta.get("simulated") if isinstance(station_meta.get("simulated"), dict) else {}
        config = simulated_station_config(**simulated)
    return procedure, config, Path(args.resume), ResumeState(completed=info["completed"], duts=info.get("duts")), meta


def _print_duts(result: RunResult, out) -> None:
    """One line per DUT of a several-IMU run: position, serial, status, verdict, its directory."""
    print("", file=out)
    print(f"{'position':<10} {'serial':<12} {'status':<9} {'verdict':<9} recording", file=out)
    for dut in result.duts:
        print(f"{dut.position:<10} {dut.serial or '?':<12} {dut.status:<9} {dut.verdict or '-':<9} {dut.run_dir or '-'}"
              + (f"  ({dut.message})" if dut.message and dut.status != "complete" else ""), file=out)
    print(f"\nRESULT: {result.verdict or result.status.upper()}  ({len(result.duts)} DUTs, {result.run_dir})",
          file=out)


def _json_result(result: RunResult) -> dict:
    out = {"event": "result", "exit_code": result.exit_code, "status": result.status, "verdict": result.verdict,
           "run": str(result.run_dir), "message": result.message, "resumable": result.resumable}
    if result.duts:
        out["duts"] = [{"position": d.position, "serial": d.serial, "status": d.status, "verdict": d.verdict,
                        "exit_code": d.exit_code, "run": str(d.run_dir) if d.run_dir else None,
                        "message": d.message} for d in result.duts]
    return out


def run(args: argparse.Namespace) -> int:
    from benchctl.station import build_station

    err = sys.stderr
    procedure, config, run_dir, resume, meta = _load(args)
    if procedure.site.get("shaft", "horizontal") != "horizontal":
        raise InputError(f"{procedure.path}: site.shaft: {procedure.site['shaft']}: benchctl run drives a "
                         "horizontal-shaft turntable (stations and the simulator have no vertical table yet); check "
                         "and crlb bound the plan; record a vertical table with its own logger and benchctl import it")
    problems = station_plan_problems(procedure, config)
    if problems:  # before anything starts: the table never moves for a plan beyond the station's limits
        raise InputError(refusal(problems))
    if args.answers:
        operator = load_answers(args.answers)
    elif args.yes:
        operator = AutoOperator()
    else:
        operator = ConsoleOperator()

    reporter = JsonReporter(sys.stdout) if args.json else ConsoleReporter(sys.stdout, procedure.bench_time_s())
    interrupts = Interrupts()
    interrupts.install()
    try:
        try:
            station = build_station(config, procedure.site, realtime=args.realtime,
                                    sample_rate_hz=procedure.sample_rate_hz)
        except Exception as exc:  # noqa: BLE001 - a station that cannot start is said plainly
            where = f"{config.path}: " if config.path else ""
            if isinstance(exc, ValueError):  # a driver refused an option of the station file: bad input
                raise InputError(f"{where}cannot start station {config.id!r}: {exc}") from exc
            raise BenchFault(f"{where}cannot start station {config.id!r}: {exit_code_of(exc)[1]}") from exc
        with station:
            if not args.json:
                where = "simulated station" if station.simulated else f"station {config.id}"
                duts = f", {len(station.imus)} IMUs" if config.multi else ""
                print(f"{procedure.name}: {len(procedure.mountings)} mountings, about "
                      f"{procedure.bench_time_s() / 60:.1f} min of bench time, on the {where}{duts}; run directory "
                      f"{run_dir}", flush=True)
            runner = Runner(procedure, station, run_dir, operator=operator, reporter=reporter, interrupts=interrupts,
                            operator_name=args.operator or meta.get("operator", ""),
                            dut=args.dut or ((meta.get("imu") or {}).get("serial") if resume else None),
                            resume=resume, solve=not args.no_solve,
                            store_path=None if args.store == "none" else (
                                args.store or config.store or Path(run_dir).resolve().parent / "results.sqlite"),
                            outbox_dir=args.outbox or config.outbox)
            result = runner.run()
    finally:
        reporter.close()
        interrupts.restore()
    if args.json:
        print(json.dumps(_json_result(result)))
    else:
        if result.status != "complete" or result.message:
            print(f"\nRUN {result.status.upper()}: {result.message}", file=err)
            if result.status != "complete":
                print(f"resume with: benchctl run --resume {result.run_dir}" if result.resumable else
                      f"this run cannot be resumed ({result.not_resumable_reason})", file=err)
        _print_result(result, station, sys.stdout)
    assert result.exit_code in (EXIT_PASS, EXIT_FAIL, EXIT_ABORTED, EXIT_BENCH_FAULT)
    return result.exit_code

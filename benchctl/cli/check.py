"""``benchctl check FILE``: validate a procedure (or station) file and print its plan.

For a procedure: every mounting and step with its ramp, settling time and duration, the total bench time, the
solvers, the acceptance limits and the predicted accuracy (Cramer-Rao bound). Exit code 0 for a valid file; 2
with a ``file:line: key: what was expected`` message, when the station (``--station``, default the simulated
one) cannot run the plan (:mod:`benchctl.plan_check`: its table limits, the IMU's rates, steps too short to
record), when the bound shows the plan cannot calibrate (a parameter not observable, a predicted bias 1-sigma
above the ``bias_std`` limit), or when the bound itself cannot be computed.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="procedure file (benchctl-procedure/1) or station file (benchctl-station/1)")
    p.add_argument("--station", metavar="FILE", help="station whose limits the plan must keep (default: the "
                   "simulated station)")
    p.add_argument("--json", action="store_true", help="print the procedure's bench time, predicted J's and "
                   "problems as JSON (format benchctl-check/1, benchctl/planner/predict.py) instead of the text")


def _fmt_s(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds:.0f} s ({seconds / 60:.1f} min)"


def describe_procedure(proc) -> str:
    from benchctl.procedure import SpinStep

    lines = [f"procedure {proc.name}: {proc.description}".rstrip(": "),
             f"  file {proc.path}  sha256 {proc.sha256}",
             f"  sample rate {proc.sample_rate_hz:g} Hz; site " + ", ".join(f"{k} {v}" for k, v in proc.site.items()),
             f"  solve: {', '.join(proc.methods)} (gauge {proc.gauge})"]
    plan = proc.plan()
    for m_index, mounting in enumerate(proc.mountings):
        axis = f", axis {mounting.axis} along the shaft" if mounting.axis else ""
        lines.append(f"  mounting {m_index + 1}: {mounting.name}{axis}")
        lines.append(f"    prompt: {mounting.prompt}")
        for entry in (e for e in plan if e["mounting"] == m_index):
            if entry["kind"] == "ramp-down":
                lines.append(f"    ramp to rest  {entry['ramp_s']:.1f} s")
                continue
            step = mounting.steps[entry["step"]]
            what = (f"spin {step.rate_rad_s:+g} rad/s at {step.accel_rad_s2:g} rad/s^2" if isinstance(step, SpinStep)
                    else "stop")
            lines.append(f"    {entry['step'] + 1}. {what:<34} ramp {entry['ramp_s']:5.1f} s  settle "
                         f"{entry['settle_s']:4.1f} s  record {entry['duration_s']:6.1f} s   (starts at "
                         f"{entry['start_s']:.1f} s)")
    lines.append(f"  total bench time {_fmt_s(proc.bench_time_s())} (remounting not included)")
    lim = proc.limits
    lines.append(f"  limits (MARGINAL above {lim.marginal:g} x limit, FAIL above it):")
    for triad, t in (("accelerometer", lim.accelerometer), ("gyroscope", lim.gyroscope)):
        given = {k: v for k, v in vars(t).items() if v is not None}
        lines.append(f"    {triad}: " + (", ".join(f"{k} {v:g}" for k, v in given.items()) or "none"))
    residual = {k: v for k, v in (("accel_rms", lim.accel_rms), ("gyro_rms", lim.gyro_rms)) if v is not None}
    lines.append("    residual: " + (", ".join(f"{k} {v:g}" for k, v in residual.items()) or "none"))
    return "\n".join(lines)


def predicted_accuracy(proc) -> tuple[str, list[str]]:
    """(text, problems): the Cramer-Rao bound of the plan (benchctl.planner.predict: with the noise and model a
    planned procedure says, else the paper's noise of 1e-3 per sample), and why the plan cannot calibrate, if it
    cannot (a missed planned target among them)."""
    try:
        from benchctl.planner.predict import predict
    except ImportError as exc:
        problem = f"the predicted accuracy could not be computed (the Cramer-Rao module does not import: {exc})"
        return f"  ! {problem}", [problem]
    try:
        report, result = predict(proc)
    except Exception as exc:  # noqa: BLE001 - a plan whose bound cannot be computed is not a checked plan
        problem = f"the predicted accuracy could not be computed ({type(exc).__name__}: {exc})"
        return f"  ! {problem}", [problem]
    units = {"accelerometer": ("", "rad", "m/s^2"), "gyroscope": ("", "rad", "rad/s")}
    noise = report["noise"]
    lines = [f"  predicted accuracy (Cramer-Rao bound, RMS 1-sigma, noise per sample accelerometer "
             f"{max(noise['accelerometer']):.3g} m/s^2, gyroscope {max(noise['gyroscope']):.3g} rad/s; "
             f"{noise['source']}):"]
    for triad, values in result.J.items():
        u = units.get(triad, ("", "", ""))
        lines.append(f"    {triad}: " + ", ".join(f"{k} {v:.3g}{' ' + unit if unit else ''}"
                                             for (k, v), unit in zip(values.items(), u)))
    for t in report["targets"]:
        lines.append(f"    target {t['label']}: predicted {t['predicted']:.3g} against {t['target']:.3g} "
                     f"{t['unit']} {'met' if t['met'] else 'MISSED'}".rstrip())
    if report["remount_s"] is not None:
        lines.append(f"  bench time with remounting ({report['mountings']} x {report['remount_s']:g} s): "
                     f"{_fmt_s(report['bench_time_s'])}")
    for problem in result.problems:
        lines.append(f"    ! {problem}")
    return "\n".join(lines), (list(result.problems) if not result.ok else [])


def range_problems(proc) -> list[str]:
    """Spins at or beyond the gyro's measurement range when the procedure states it (``imu.gyro_range``): every
    sample of such a spin would clip, and the solve would refuse it after the run (benchctl.calib.sanity)."""
    from benchctl.procedure import SpinStep

    limit = (getattr(proc, "imu_range", None) or {}).get("gyroscope_rad_s")
    if limit is None:
        return []
    return [f"mounting {m + 1} ({mounting.name}) step {i + 1}: the spin at {abs(step.rate_rad_s):g} rad/s is at or "
            f"beyond the gyroscope's range ({limit:g} rad/s, imu.gyro_range): every sample would clip; spin "
            "slower or use an IMU with a wider range"
            for m, mounting in enumerate(proc.mountings) for i, step in enumerate(mounting.steps)
            if isinstance(step, SpinStep) and abs(step.rate_rad_s) >= limit]


def describe_station(cfg) -> str:
    lines = [f"station {cfg.id}  (file {cfg.path}, sha256 {cfg.sha256})"]
    if cfg.simulated is not None:
        lines.append("  simulated: " + ", ".join(f"{k} {v}" for k, v in cfg.simulated.items()))
    else:
        lines.append(f"  imu: {cfg.imu.name} " + ", ".join(f"{k}={v}" for k, v in cfg.imu.options.items()))
        lines.append(f"  table: {cfg.table.name} " + ", ".join(f"{k}={v}" for k, v in cfg.table.options.items()))
    if cfg.site:
        lines.append("  site: " + ", ".join(f"{k} {v}" for k, v in cfg.site.items()))
    lim = cfg.table_limits
    lines.append(f"  table limits: max_rate {lim.max_rate_rad_s:g} rad/s, accel {lim.min_accel_rad_s2:g} to "
                 f"{lim.max_accel_rad_s2:g} rad/s^2, max_segment {lim.max_segment_s:g} s, max_run {lim.max_run_s:g} s")
    return "\n".join(lines)


def _print_json(proc) -> int:
    """``check --json``: the prediction report; exit 2 (and ``ok`` false) when the plan cannot calibrate."""
    import json

    from benchctl.errors import InputError
    from benchctl.planner.predict import predict

    try:
        report, result = predict(proc)
    except Exception as exc:  # noqa: BLE001 - a plan whose bound cannot be computed is not a checked plan
        raise InputError(f"{proc.path}: the predicted accuracy could not be computed ({type(exc).__name__}: "
                         f"{exc})") from exc
    print(json.dumps(report, indent=2))
    return 0 if result.ok else 2


def run(args: argparse.Namespace) -> int:
    from benchctl.errors import InputError
    from benchctl.plan_check import bound_work_problems, station_plan_problems
    from benchctl.procedure import MAX_FILE_BYTES, load_procedure
    from benchctl.station import load_station, simulated_station_config
    from benchctl.yamlpos import YamlDocument

    path = Path(args.file)
    head = YamlDocument.from_file(path, InputError, what="procedure or station file", max_bytes=MAX_FILE_BYTES).data
    if isinstance(head, dict) and str(head.get("format", "")).startswith("benchctl-station/"):
        print(describe_station(load_station(path)))
        return 0
    proc = load_procedure(path)
    station = load_station(args.station) if args.station else simulated_station_config()
    json_out = getattr(args, "json", False)
    if not json_out:
        print(describe_procedure(proc))
    problems = station_plan_problems(proc, station)
    if problems:
        if not json_out:
            print(f"  ! the station {station.id} cannot run this plan:")
            for problem in problems:
                print(f"    ! {problem}")
        raise InputError(f"{problems[0]}" + (f" (and {len(problems) - 1} more, marked ! above)"
                                             if len(problems) > 1 and not json_out else ""))
    work = bound_work_problems(proc)
    if work:
        raise InputError(str(work[0]))
    over_range = range_problems(proc)  # refused before the run (issue 16 item 3)
    if json_out:
        if over_range:
            raise InputError(over_range[0])
        return _print_json(proc)
    text, problems = predicted_accuracy(proc)
    print(text)
    for problem in over_range:
        print(f"    ! {problem}")
        problems.append(problem)
    if problems:
        raise InputError(f"{path}: the plan cannot calibrate as required ({len(problems)} problem(s), marked ! "
                         "above)")
    return 0

"""``benchctl plan SPEC --out PROCEDURE.yaml``: the shortest procedure whose bound meets a calibration spec.

Reads a plan spec (``benchctl-plan-spec/1``, :mod:`benchctl.planner.spec`), searches the plan of least bench time
(:mod:`benchctl.planner.search`), writes it as an ordinary procedure file, and prints the plan, its bench time, its
bound against every target and the paper-shaped plan that meets the same spec. ``--verify N`` adds a Monte Carlo
of N simulated and solved runs (local processes, or a Dask cluster with ``--scheduler``).

Exit status: 0 the plan is written (and, with --verify, met every target within its sampling error); 1 the Monte
Carlo missed a target or a trial failed (the plan is written all the same); 2 bad input, or no plan on this
bench meets the spec (the message names the target and what would meet it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from benchctl.cli.common import number


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="plan spec (benchctl-plan-spec/1)")
    p.add_argument("--out", required=True, metavar="PROCEDURE.yaml", help="procedure file to write")
    p.add_argument("--station", metavar="FILE", help="station whose table limits (max_rate, max_accel, "
                   "max_segment, max_run) bound the plan")
    p.add_argument("--verify", type=number("--verify", low=0, high=100_000, integer=True), default=0, metavar="N",
                   help="Monte Carlo of N simulated and solved runs of the plan (default 0: none)")
    p.add_argument("--jobs", type=number("--jobs", low=1, high=1024, integer=True), default=None, metavar="N",
                   help="--verify: local processes (default: every core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="--verify: run the trials on this Dask scheduler "
                   "(e.g. tcp://10.0.0.5:8786) instead of local processes")
    p.add_argument("--seed", type=number("--seed", low=0, high=2**32 - 1, integer=True), default=1,
                   help="--verify: seed of the first trial (default 1)")
    p.add_argument("--no-compare", action="store_true", help="skip the paper-shaped comparison")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _fmt_s(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds:.0f} s ({seconds / 60:.1f} min)"


def _limits_of(station_path: str):
    """The station's table limits (drivers.base.TableLimits: the file's table: limits over the driver's defaults)."""
    from benchctl.errors import InputError
    from benchctl.station import load_station

    try:
        cfg = load_station(station_path)
    except ValueError as exc:  # StationError: file, line and key in the message
        raise InputError(str(exc)) from None
    return cfg, cfg.table_limits


def result_dict(result, mc=None, out: Path | None = None, cpu_s: float | None = None) -> dict:
    spec = result.spec
    d = {
        "spec": str(spec.path) if spec.path else spec.name, "procedure": str(out) if out else None,
        "bench_time_s": result.bench_time_s, "recording_s": result.recording_s, "remount_s": result.remount_s,
        "ramps_and_settling_s": result.bench_time_s - result.recording_s - result.remount_s,
        "rate_rad_s": result.motion.rate_rad_s, "accel_rad_s2": result.motion.accel_rad_s2,
        "mountings": [{"axis": m.axis, "steps": [str(s) for s in m.steps]} for m in result.shape],
        "targets": [{"key": tg.key, "label": tg.label(), "unit": tg.unit(), "target": tg.value, "bound": b,
                     "met": bool(b <= tg.value)} for tg, b in zip(spec.targets, result.achieved)],
        "noise": {"accelerometer": list(spec.noise.accelerometer), "gyroscope": list(spec.noise.gyroscope),
                  "source": spec.noise.source},
        "plan_s": result.elapsed_s, "plan_cpu_s": cpu_s, "evaluated": result.evaluated,
    }
    if result.paper is not None:
        d["paper_shaped"] = {"T_s": result.paper.T_s, "bench_time_s": result.paper.bench_time_s,
                             "ratio": result.bench_time_s / result.paper.bench_time_s}
    if mc is not None:
        d["monte_carlo"] = mc.to_dict()
    return d


def render(result, out: Path, cpu_s: float) -> str:
    spec, bench = result.spec, result.bench
    fs = bench.sample_rate_hz
    sf, sw = spec.noise.per_sample(fs)
    lines = [f"plan for {spec.path or spec.name}: noise {spec.noise.source} (per sample: accelerometer "
             f"{max(sf):.3g} m/s^2, gyroscope {max(sw):.3g} rad/s at {fs:g} Hz)",
             f"  bench: max_rate {bench.max_rate_rad_s:g} rad/s, max_accel {bench.max_accel_rad_s2:g} rad/s^2, "
             f"settle {bench.settle_s:g} s, remount {bench.remount_s:g} s"
             + (f", max_segment {bench.max_segment_s:g} s" if math.isfinite(bench.max_segment_s) else "")
             + (f", max_run {bench.max_run_s:g} s" if math.isfinite(bench.max_run_s) else "")]
    for i, m in enumerate(result.procedure.mountings, start=1):
        steps = ", ".join(f"stop {s.duration_s:.2f} s" if s.kind == "stop" else
                          f"spin {s.rate_rad_s:+g} rad/s {s.duration_s:.2f} s" for s in m.steps)
        lines.append(f"  mounting {i} ({m.axis} along the shaft): {steps}")
    other = result.bench_time_s - result.recording_s - result.remount_s
    lines.append(f"  bench time {_fmt_s(result.bench_time_s)}: recording {result.recording_s:.1f} s, ramps and "
                 f"settling {other:.1f} s, remounting {len(result.shape)} x {bench.remount_s:g} s")
    lines.append("  bound (Cramer-Rao, 1-sigma) against the targets:")
    for tg, b in zip(spec.targets, result.achieved):
        unit = f" {tg.unit()}" if tg.unit() else ""
        lines.append(f"    {tg.label():<34} {b:9.3g} <= {tg.value:9.3g}{unit:7} ({100 * b / tg.value:5.1f} %)")
    if result.paper is not None:
        p = result.paper
        lines.append(f"  paper-shaped plan that meets the same spec (3 mountings, stop-spin-stop of equal T at "
                     f"{p.procedure.mountings[0].steps[1].rate_rad_s:g} rad/s): T = {p.T_s:g} s, bench time "
                     f"{_fmt_s(p.bench_time_s)}; this plan takes {100 * result.bench_time_s / p.bench_time_s:.1f} %"
                     " of it")
    lines.append(f"  wrote {out} (benchctl check {out} --json; benchctl run {out}); planned in "
                 f"{result.elapsed_s:.1f} s ({cpu_s:.1f} s CPU, {result.evaluated} candidate plans)")
    return "\n".join(lines)


def render_mc(mc) -> str:
    lines = [f"  Monte Carlo: {mc.trials} simulated and solved runs ({mc.where}, {mc.wall_s:.1f} s wall, median "
             f"trial {mc.median_trial_s:.2f} s):"]
    for c in mc.checks:
        verdict = "met" if c.met else "MISSED"
        lines.append(f"    {c.target.label():<34} {c.monte_carlo:9.3g} +- {c.sampling_error:8.2g} (bound "
                     f"{c.bound:9.3g}, target {c.target.value:9.3g}) {verdict}")
    for f in mc.failures:
        lines.append(f"    ! trial failed: {f}")
    lines.append("  every target met within its sampling error (2 sigma)" if mc.ok else
                 "  ! the Monte Carlo does not confirm the plan")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from benchctl.errors import BenchctlError

    try:
        return _run(args)
    except BenchctlError as exc:  # bad input or an infeasible spec: one line, no traceback
        print(f"benchctl plan: {exc}", file=sys.stderr)
        return exc.exit_code


def _run(args: argparse.Namespace) -> int:
    from benchctl.errors import EXIT_FAIL, InputError
    from benchctl.planner.search import plan
    from benchctl.planner.spec import load_spec
    from benchctl.planner.verify import monte_carlo

    if args.verify < 0:
        raise InputError(f"--verify: expected a number of trials >= 0, got {args.verify}")
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs: expected at least 1 process, got {args.jobs}")
    cpu0 = time.process_time()
    spec = load_spec(args.spec)
    limits = None
    if args.station:
        _, limits = _limits_of(args.station)
    out = Path(args.out)
    result = plan(spec, limits, compare=not args.no_compare)
    cpu = time.process_time() - cpu0
    try:
        out.write_text(result.text, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write the procedure ({exc.strerror})") from None
    mc = None
    if not args.json:
        print(render(result, out, cpu))
    if args.verify:
        sf, sw = spec.noise.per_sample(result.bench.sample_rate_hz)
        mc = monte_carlo(result.procedure, spec.targets, sf, sw, bound=result.bound, trials=args.verify,
                         seed0=args.seed, jobs=args.jobs, scheduler=args.scheduler,
                         lever_arm=spec.model.lever_arm)
        if not args.json:
            print(render_mc(mc))
    if args.json:
        print(json.dumps(result_dict(result, mc, out, cpu), indent=2))
    if mc is not None and not mc.ok:
        print(f"benchctl plan: {out}: the Monte Carlo of the plan missed a target or a trial failed",
              file=sys.stderr)
        return EXIT_FAIL
    return 0

"""Planned procedures against the paper's shape: bench time, bound and Monte Carlo for plan specs.

For each spec, ``benchctl plan``'s search (benchctl.planner.search.plan) gives the procedure of least bench time
whose bound meets every target, and the shortest paper-shaped plan (three mountings, stop-spin-stop of equal T at
2 rad/s) that meets the same spec. Both are then simulated and solved (``simulate`` and ``solve``, the
procedure's method ``auto``; fresh MEMS-grade truth, fixture errors, start angles and noise per trial), and each
target's Monte Carlo J is printed with its sampling error beside the bound. The plan's own time is measured in
wall and CPU seconds (one process; the Monte Carlo runs afterwards on --jobs processes).

    python benchmarks/plan.py specs/eol-issue18.yaml specs/accel-heavy.yaml specs/paper-T160-accuracy.yaml \
        --trials 50 --paper-trials 20 --jobs 2

The last table has one row per spec: bench times, their ratio, the worst bound/target and Monte Carlo/target over
the spec's targets (with the Monte Carlo's verdict: every target within 2 se), and the plan's CPU and wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.planner.search import plan  # noqa: E402
from benchctl.planner.spec import load_spec  # noqa: E402
from benchctl.planner.verify import monte_carlo  # noqa: E402


def _row(label, values, fmt="{:>10.3g}"):
    return f"  {label:<22}" + "".join(fmt.format(v) for v in values)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("specs", nargs="+")
    p.add_argument("--trials", type=int, default=50, help="Monte Carlo trials of the planned procedure")
    p.add_argument("--paper-trials", type=int, default=20, help="Monte Carlo trials of the paper-shaped plan "
                   "(0: none)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--seed0", type=int, default=1)
    args = p.parse_args(argv)
    summary = []
    for path in args.specs:
        spec = load_spec(path)
        cpu0, t0 = time.process_time(), time.perf_counter()
        result = plan(spec)
        plan_wall, plan_cpu = time.perf_counter() - t0, time.process_time() - cpu0
        sf, sw = spec.noise.per_sample(result.bench.sample_rate_hz)
        paper = result.paper
        print(f"# {path}: {result.evaluated} candidate plans searched in {plan_wall:.1f} s wall, {plan_cpu:.1f} s "
              f"CPU (paper-shaped comparison included)")
        labels = [f"{tg.triad[:3]} {tg.quantity[:5]}" + ("" if tg.entry is None else f"[{tg.entry}]")
                  for tg in spec.targets]
        print(f"  {'':<22}" + "".join(f"{x:>10}" for x in labels))
        print(_row("target", [tg.value for tg in spec.targets]))
        rows = [("planned", result.procedure, result.bound, result.bench_time_s, args.trials)]
        worst = {}
        if paper is not None:
            rows.append((f"paper T={paper.T_s:g}", paper.procedure, paper.bound, paper.bench_time_s,
                         args.paper_trials))
        for name, proc, bound, bench_s, trials in rows:
            achieved = [tg.achieved(bound.J, bound.std) for tg in spec.targets]
            print(_row(f"{name} bound/target", [a / tg.value for a, tg in zip(achieved, spec.targets)],
                       "{:>10.3f}"))
            worst[name] = [max(a / tg.value for a, tg in zip(achieved, spec.targets)), float("nan"), "-"]
            if trials:
                mc = monte_carlo(proc, spec.targets, sf, sw, bound=bound, trials=trials, jobs=args.jobs,
                                 seed0=args.seed0)
                print(_row(f"{name} MC/target", [c.monte_carlo / c.target.value for c in mc.checks], "{:>10.3f}"))
                print(_row(f"{name} 2 se/target", [2 * c.sampling_error / c.target.value for c in mc.checks],
                           "{:>10.3f}"))
                verdict = "every target met within 2 se" if mc.ok else "NOT met: " + ", ".join(
                    c.target.label() for c in mc.checks if not c.met) + "".join(f"; {f}" for f in mc.failures)
                worst[name][1:] = [max(c.monte_carlo / c.target.value for c in mc.checks),
                                   f"{trials}: {'met' if mc.ok else 'MISSED'}"]
                print(f"  {name}: {trials} trials, {mc.wall_s:.0f} s wall on {args.jobs} processes, median trial "
                      f"{mc.median_trial_s:.2f} s: {verdict}")
            print(f"  {name}: bench time {bench_s:.0f} s")
        steps = "; ".join(f"{m.axis}: " + ", ".join(
            "stop %.1f s" % s.duration_s if s.kind == "stop" else "spin %+g rad/s %.1f s" % (s.rate_rad_s, s.duration_s)
            for s in m.steps) for m in result.procedure.mountings)
        print(f"  plan: {steps}")
        ratio = result.bench_time_s / paper.bench_time_s if paper else float("nan")
        summary.append((spec.name, result.bench_time_s, paper.T_s if paper else float("nan"),
                        paper.bench_time_s if paper else float("nan"), ratio, *worst["planned"],
                        *(worst[rows[1][0]] if paper else [float("nan"), float("nan"), "-"]), plan_cpu, plan_wall))
        print()
    print("worst over the targets: bound/target and Monte Carlo/target (trials: every target met within 2 se?)")
    print(f"{'spec':<22}{'planned s':>10}{'paper T s':>10}{'paper s':>10}{'ratio':>7}{'bound':>7}{'MC':>7}"
          f"{'trials':>12}{'paper bound':>12}{'paper MC':>9}{'trials':>12}{'plan CPU s':>11}{'plan wall s':>12}")
    for name, b, T, pb, r, wb, wm, wv, pwb, pwm, pwv, cpu, wall in summary:
        print(f"{name:<22}{b:>10.0f}{T:>10.0f}{pb:>10.0f}{r:>7.3f}{wb:>7.3f}{wm:>7.3f}{wv:>12}{pwb:>12.3f}"
              f"{pwm:>9.3f}{pwv:>12}{cpu:>11.1f}{wall:>12.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

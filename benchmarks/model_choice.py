"""Is the sensor model chosen right? `auto` on the ideal sensor and on one with g-sensitivity and drift (issue 16).

For each trial the paper's procedure is simulated with fresh truth and noise and solved with `auto` (FFT, then
maximum likelihood with its own tests: the likelihood-ratio test of G at 0.1 %, the stops' random-walk test at
1 % per triad). Counted: trials in which the g-sensitivity or drift terms were added. Target: on the ideal sensor
at least 95 of 100 add neither; with G entries ~ N(0, 1e-4) and a bias random walk of 2e-5 per sqrt(s) every
trial adds both.

    python benchmarks/model_choice.py --trials 100 --T 40 --jobs 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402
from benchctl.solve import solve_recording  # noqa: E402

SENSORS = {"ideal": dict(), "gsens+drift": dict(g_sensitivity=1e-4, bias_rw=(2e-5, 2e-5))}


def one_trial(args):
    T, seed, sensor = args
    rec, _ = simulate_procedure(load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml"), seed=seed,
                                **SENSORS[sensor])
    try:
        cal = solve_recording(rec, "auto")
    except Exception as exc:  # counted, not hidden
        return sensor, None, None, f"{type(exc).__name__}: {exc}"
    return sensor, cal.G is not None, cal.bias_path is not None, None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--T", type=int, default=40)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--seed0", type=int, default=5000)
    args = p.parse_args(argv)
    tasks = [(args.T, args.seed0 + i, s) for s in SENSORS for i in range(args.trials)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(one_trial, tasks))
    print(f"# paper-T{args.T}, {args.trials} trials per sensor, auto; {time.perf_counter() - t0:.0f} s wall on "
          f"{args.jobs} processes")
    print(f"{'sensor':<12} {'G added':>8} {'drift added':>12} {'neither':>8} {'failed':>7}")
    for sensor in SENSORS:
        rows = [r for r in results if r[0] == sensor]
        ok = [r for r in rows if r[3] is None]
        g = sum(r[1] for r in ok)
        d = sum(r[2] for r in ok)
        neither = sum(not r[1] and not r[2] for r in ok)
        print(f"{sensor:<12} {g:>8d} {d:>12d} {neither:>8d} {len(rows) - len(ok):>7d}")
        for r in rows:
            if r[3] is not None:
                print(f"  failed: {r[3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

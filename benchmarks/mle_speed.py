"""Speed of the maximum-likelihood solver and of the Cramer-Rao bound, on one core.

The ML solve is timed on simulated recordings of the paper's experiment (procedures/paper-T{40,160}.yaml:
3 mountings x stop/spin/stop of T seconds at 100 Hz), started from the FFT solution as ``benchctl solve
--method auto`` does (the FFT itself is not counted; its time is printed beside), or from nominal values
when the FFT refuses the recording (a rate too non-uniform for its steadiness check). The bound is timed for each
procedure file. Median over repeats, BLAS limited to one thread.

    python benchmarks/mle_speed.py [--repeats 5]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy loads its BLAS

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.calib.crlb import crlb_for_procedure  # noqa: E402
from benchctl.calib.fft import NotObservable, solve_fft  # noqa: E402
from benchctl.calib.mle import solve_mle  # noqa: E402
from benchctl.calib.model import Calibration  # noqa: E402
from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402

NOMINAL = Calibration(S_f=np.eye(3), b_f=np.zeros(3), S_w=np.eye(3), b_w=np.zeros(3))
VARIANTS = {"uniform rate": {}, "2 cm lever arm": {"lever_arm_m": 0.02}, "wobble 0.01 rad": {"wobble_rad": 0.01}}


def timed(fn, repeats):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return float(np.median(walls)), float(np.median(cpus)), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"one BLAS thread; median of {args.repeats}; load average {os.getloadavg()[0]:.2f}")
    print(f"{'recording':26s} {'samples':>8s} {'fft s':>7s} {'mle wall s':>11s} {'mle cpu s':>10s} "
          f"{'model chosen':>16s}")
    for T in (40, 160):
        proc = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
        for name, kw in VARIANTS.items():
            rec, _ = simulate_procedure(proc, seed=7, **kw)
            try:
                fft_wall, _, start = timed(lambda: solve_fft(rec), 1)
                fft_text = f"{fft_wall:7.2f}"
            except NotObservable:  # the FFT refuses a strongly non-uniform rate: ML starts from nominal values
                start, fft_text = NOMINAL, f"{'refused':>7s}"
            wall, cpu, cal = timed(lambda: solve_mle(rec, start), args.repeats)
            sel = cal.extra["model_selection"]
            chosen = f"{'lever, ' if sel['lever_arm'] else ''}H={sel['harmonics']}"
            print(f"{'T=%d %s' % (T, name):26s} {len(rec.t):8d} {fft_text} {wall:11.3f} {cpu:10.3f} "
                  f"{chosen:>16s}")
    print()
    print(f"{'bound of a procedure':26s} {'wall s':>8s} {'cpu s':>8s}   (uniform rate; with lever arm)")
    for path in sorted((ROOT / "procedures").glob("*.yaml")):
        proc = load_procedure(path)
        wall, cpu, _ = timed(lambda: crlb_for_procedure(proc), args.repeats)
        wall_l, cpu_l, _ = timed(lambda: crlb_for_procedure(proc, lever_arm=True), args.repeats)
        print(f"{proc.name:26s} {wall:8.3f} {cpu:8.3f}   {wall_l:8.3f} {cpu_l:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Efficiency of the maximum-likelihood solver: Monte Carlo RMS errors (J1-J3) beside the Cramer-Rao bound.

For each variant the paper's procedure is simulated with fresh MEMS-grade truth, fixture errors, table phases
and noise per trial and solved as ``benchctl solve --method auto`` does (FFT, then ML; ML from nominal
values when the FFT refuses a recording as not steady, as it does for the 0.01 rad wobble). Printed per J: the
Monte Carlo RMS of the ML solver, the bound of the procedure (``benchctl crlb``: nominal geometry, mean over
start angles; the extended model when the variant has a lever arm or wobble) and the RMS of the per-recording
bounds (each trial's own geometry, at the ML estimate), with the ratios. The issue asks for ML/bound <= 1.2
(uniform rate, no lever arm) and <= 1.4 (2 cm lever arm or wobble), and bound vs Monte Carlo within 10 %.
An RMS over n trials x m entries scatters by about 1/sqrt(2 n m) (n = 100: 4 % for J1, J3; 3 % for J2).

    python benchmarks/mle_efficiency.py --trials 100 [--T 40,160] [--variants paper,lever,wobble]
"""

from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.calib.crlb import crlb_for_procedure, crlb_for_recording  # noqa: E402
from benchctl.calib.fft import NotObservable, solve_fft  # noqa: E402
from benchctl.calib.mle import solve_mle  # noqa: E402
from benchctl.calib.model import Calibration, j_metrics, parameter_errors  # noqa: E402
from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402

NOMINAL = Calibration(S_f=np.eye(3), b_f=np.zeros(3), S_w=np.eye(3), b_w=np.zeros(3))
VARIANTS = {  # simulate_procedure keywords, bound model (lever arm, harmonics), required ML/bound
    "paper": (dict(), (False, 0), 1.2),
    "lever": (dict(lever_arm_m=0.02), (True, 0), 1.4),
    "wobble": (dict(wobble_rad=0.01), (False, 1), 1.4),
}
KEYS = [(t, j) for t in ("accelerometer", "gyroscope") for j in ("J1", "J2", "J3")]


def one_trial(args):
    T, variant, seed = args
    sim_kw, (lever, harmonics), _ = VARIANTS[variant]
    proc = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
    rec, truth = simulate_procedure(proc, seed=seed, **sim_kw)
    try:
        start = solve_fft(rec)
    except NotObservable:  # a rate too non-uniform for the FFT's steadiness check: ML from nominal values
        start = NOMINAL
    cal = solve_mle(rec, start)
    bound = crlb_for_recording(rec, sigma_f=1e-3, sigma_w=1e-3, calibration=cal, lever_arm=lever,
                               harmonics=harmonics)
    sel = cal.extra["model_selection"]
    return parameter_errors(cal, truth), bound.J, (sel["lever_arm"], sel["harmonics"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--T", default="40")
    ap.add_argument("--variants", default="paper,lever,wobble")
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    args = ap.parse_args()
    for T in [int(x) for x in args.T.split(",")]:
        for variant in args.variants.split(","):
            sim_kw, (lever, harmonics), required = VARIANTS[variant]
            with ProcessPoolExecutor(args.workers) as pool:
                results = list(pool.map(one_trial, [(T, variant, 5000 + i) for i in range(args.trials)]))
            measured = j_metrics([r[0] for r in results])
            rec_bound = {t: {j: float(np.sqrt(np.mean([r[1][t][j] ** 2 for r in results]))) for _, j in KEYS}
                         for t, _ in KEYS}
            proc = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
            plan_bound = crlb_for_procedure(proc, lever_arm=lever, harmonics=harmonics).J
            chosen = sorted({r[2] for r in results})
            print(f"\nT = {T} s, variant {variant} {sim_kw or ''}: {args.trials} trials, ML model chosen "
                  f"(lever arm, harmonics): {chosen}; bound model: lever arm {lever}, harmonics {harmonics}")
            print(f"{'':16s} {'ML RMS':>10s} {'plan bound':>11s} {'ML/plan':>8s} {'run bound':>10s} "
                  f"{'ML/run':>7s}   required ML/bound <= {required}")
            for t, j in KEYS:
                m, p, b = measured[t][j], plan_bound[t][j], rec_bound[t][j]
                print(f"{t[:5] + ' ' + j:16s} {m:10.3e} {p:11.3e} {m / p:8.3f} {b:10.3e} {m / b:7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

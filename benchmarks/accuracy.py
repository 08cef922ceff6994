"""Monte Carlo accuracy of the solvers on the paper's experiment (DESIGN.md section 7).

For each T the procedure ``procedures/paper-T{T}.yaml`` is simulated with fresh MEMS-grade truth, fixture
errors, table phases and noise per trial; every method solves the same recordings; J1-J3 (RMS over trials and
entries, after removing the gauge) are printed beside the paper's tables, the Cramer-Rao bound of the same
experiment (benchctl.calib.crlb, when present) and the simple sigma/sqrt(N) reference of paper-notes.md
(N = samples of one T-second segment; scale: sigma/(g sqrt N) and sigma/(w sqrt N)).

    python benchmarks/accuracy.py --method fft --trials 50
    python benchmarks/accuracy.py --method fft,ekf,mle --trials 100 --variant earth-tilt
    python benchmarks/accuracy.py --method auto --trials 50 --T 40,160 --variant gsens   # issue 16
    python benchmarks/accuracy.py --method auto --trials 50 --T 40,160 --variant drift

Variants gsens (gyro g-sensitivity, G entries ~ N(0, 1e-4) (rad/s)/(m/s^2)) and drift (bias random walk 2e-5
per sqrt(s) on both triads): the bound is that of the extended model (G estimated; per-segment biases with the
random-walk prior), and the `z RMS` column is the RMS of error / reported sigma over every parameter and trial
(an honest sigma gives about 1).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.calib.model import j_metrics, normalised_errors, parameter_errors  # noqa: E402
from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402
from benchctl.solve import solve_recording  # noqa: E402

PAPER = {  # paper-notes.md, Tables 1 (Fourier) and 2 (Kalman): acc J1 J2 J3, gyro J1 J2 J3
    "fft": {40: (5.19e-07, 3.39e-07, 2.33e-05, 2.53e-07, 4.17e-07, 2.92e-06),
            80: (4.15e-07, 2.27e-07, 1.53e-05, 2.63e-07, 2.35e-07, 2.48e-06),
            160: (3.79e-07, 1.87e-07, 1.45e-05, 1.59e-07, 2.12e-07, 1.70e-06)},
    "ekf": {40: (1.37e-07, 3.18e-07, 1.26e-06, 1.04e-07, 5.03e-06, 1.87e-06),
            80: (8.29e-08, 2.54e-07, 1.22e-06, 8.60e-08, 4.19e-06, 1.44e-06),
            160: (7.01e-08, 1.81e-07, 1.19e-06, 7.32e-08, 3.33e-06, 9.02e-07)},
}
VARIANTS = {  # simulate_procedure keywords, solver lever-arm setting
    "paper": (dict(), False),
    "earth-tilt": (dict(earth_rate=True, tilt_deg=1.0), False),
    "lever": (dict(lever_arm_m=0.02), True),
    "wobble": (dict(wobble_rad=1e-3), False),
    "gsens": (dict(g_sensitivity=1e-4), False),
    "drift": (dict(bias_rw=(2e-5, 2e-5)), False),
}
BOUND_MODEL = {"gsens": dict(g_sensitivity=True), "drift": dict(drift=(2e-5, 2e-5))}
KEYS = [("accelerometer", "J1"), ("accelerometer", "J2"), ("accelerometer", "J3"),
        ("gyroscope", "J1"), ("gyroscope", "J2"), ("gyroscope", "J3")]


def one_trial(args):
    T, seed, methods, variant = args
    sim_kw, lever = VARIANTS[variant]
    procedure = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
    recording, truth = simulate_procedure(procedure, seed=seed, **sim_kw)
    out = {}
    for method in methods:
        t0 = time.perf_counter()
        try:
            if method == "fft-closed":  # the closed form alone, without the feature-level polish
                from benchctl.calib.fft import solve_fft
                cal = solve_fft(recording, lever_arm=lever, refine=False)
            else:
                cal = solve_recording(recording, method, lever_arm=lever)
            z = normalised_errors(cal, truth)
            out[method] = (parameter_errors(cal, truth), time.perf_counter() - t0, z)
        except Exception as exc:  # a failed trial is counted, not hidden
            out[method] = (f"{type(exc).__name__}: {exc}", time.perf_counter() - t0, None)
    return out


def crlb_row(T: int, variant: str):
    try:
        from benchctl.calib.crlb import crlb_for_procedure
    except ImportError:
        return None
    sim_kw, lever = VARIANTS[variant]
    procedure = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
    res = crlb_for_procedure(procedure, sigma_f=1e-3, sigma_w=1e-3, lever_arm=lever,
                             earth_rate=sim_kw.get("earth_rate", False),
                             tilt_rad=np.radians(sim_kw.get("tilt_deg", 0.0)),
                             harmonics=1 if variant == "wobble" else 0, **BOUND_MODEL.get(variant, {}))
    return tuple(res.J[a][j] for a, j in KEYS)


def simple_reference(T: int, sigma_f=1e-3, sigma_w=1e-3, g=9.81, rate=2.0, fs=100.0):
    n = T * fs
    return (sigma_f / (g * np.sqrt(n)),) * 2 + (sigma_f / np.sqrt(n),) + (sigma_w / (rate * np.sqrt(n)),) * 2 + (
        sigma_w / np.sqrt(n),)


def fmt(row):
    return " ".join(f"{v:9.2e}" if v is not None else f"{'-':>9}" for v in row)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", default="fft", help="comma-separated: fft, ekf, mle, auto, fft-closed (closed "
                   "form without the polish)")
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--T", default="40,80,160", help="comma-separated spin/stop durations, s")
    p.add_argument("--variant", choices=sorted(VARIANTS), default="paper")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--seed0", type=int, default=1000)
    args = p.parse_args(argv)
    methods = args.method.split(",")
    Ts = [int(x) for x in args.T.split(",")]
    print(f"# variant {args.variant}, {args.trials} trials per T, methods {methods}; J = RMS over trials and "
          "entries after the Procrustes gauge removal")
    header = f"{'T s':>5} {'row':<14} " + " ".join(f"{a[:3] + ' ' + j:>9}" for a, j in KEYS)
    measured: dict[str, dict[int, tuple]] = {m: {} for m in methods + ["CRLB"]}
    for T in Ts:
        tasks = [(T, args.seed0 + i, methods, args.variant) for i in range(args.trials)]
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(one_trial, tasks))
        wall = time.perf_counter() - t0
        print(header)
        bound = crlb_row(T, args.variant)
        for method in methods:
            good = [r[method][0] for r in results if not isinstance(r[method][0], str)]
            failed = [r[method][0] for r in results if isinstance(r[method][0], str)]
            times = [r[method][1] for r in results]
            J = j_metrics(good) if good else None
            row = tuple(J[a][j] for a, j in KEYS) if J else (None,) * 6
            measured[method][T] = row
            zs = [r[method][2] for r in results if r[method][2] is not None]
            z_rms = float(np.sqrt(np.mean(np.concatenate(zs) ** 2))) if zs else float("nan")
            print(f"{T:5d} {method + ' MC':<14} {fmt(row)}   z RMS {z_rms:.2f}, median solve "
                  f"{np.median(times):.3f} s" + (f", {len(failed)} failed: {failed[0]}" if failed else ""))
            if bound and J:
                print(f"{T:5d} {method + ' J/CRLB':<14} " + " ".join(f"{r / b:9.2f}" for r, b in zip(row, bound)))
            if method in PAPER and args.variant == "paper":
                print(f"{T:5d} {'paper ' + method:<14} {fmt(PAPER[method][T])}")
        if bound:
            measured["CRLB"][T] = bound
            print(f"{T:5d} {'CRLB':<14} {fmt(bound)}")
        print(f"{T:5d} {'sigma/sqrt(N)':<14} {fmt(simple_reference(T))}")
        print(f"# T={T}: {args.trials} trials in {wall:.1f} s wall on {args.jobs} processes\n")
    if args.variant == "paper":
        bench_time_view(measured)
    return 0


def bench_time_view(measured: dict) -> None:
    """Shortest T (s per stop and spin) at which each method reaches the paper's T = 160 FFT accuracy.

    A measured T that already reaches the target is reported as such; beyond the longest measured T the
    white-noise scaling J ~ T^-1/2 (seen in every row of the Monte Carlo) extrapolates from it. Bench time
    is about 9 T plus ramps and remounting.
    """
    target = PAPER["fft"][160]
    print("# bench time: shortest T reaching the paper's T=160 FFT accuracy (Table 1); '~' extrapolated as "
          "J ~ T^-1/2 from the longest measured T")
    print(f"{'row':<14} " + " ".join(f"{a[:3] + ' ' + j:>9}" for a, j in KEYS))
    for name, rows in measured.items():
        if not rows or any(v is None for r in rows.values() for v in r):
            continue
        cells = []
        for i, goal in enumerate(target):
            reached = [T for T in sorted(rows) if rows[T][i] <= goal]
            if reached:
                cells.append(f"{reached[0]:>9d}")
            else:
                T_max = max(rows)
                cells.append(f"{'~' + format(T_max * (rows[T_max][i] / goal) ** 2, '.3g'):>9}")
        print(f"{name:<14} " + " ".join(cells))
    print()


if __name__ == "__main__":
    sys.exit(main())

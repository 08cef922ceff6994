"""Convergence region of the generalized Kalman filter (the seed paper's Fig. 1; algorithms.md 4.3).

Two grids of true initial errors, as in the paper (off-diagonal terms zero, initial attitude error zero apart
from what the static alignment leaves):

* gyro:  scale-factor error P1 (all three diagonal entries of S_w - I) x gyro bias error P2 (rad/s);
* accel: scale-factor error Q1 (diagonal of S_f - I) x accelerometer bias error Q2 (m/s^2).

In every cell and for each of several noise seeds the paper's experiment (procedures/paper-T{T}.yaml, paper
noise) is simulated with a truth S = I + diag(+-P1), b = +-P2 (signs drawn per axis, the other triad exact) and
solved from the nominal start (S = I, b = 0, the default prior of benchctl.calib.ekf.Prior). A run counts as

    converged   the solver returned a result within ``--tol`` of the truth (gauge removed),
    diverged    the solver raised SolverDiverged (reported to the user, no result written),
    wrong       the solver returned a result farther than ``--tol`` from the truth (a silent failure).

A cell is G when all its seeds converged, S when none did, and the fraction otherwise. ``--init fft`` starts
every run from the FFT solution instead. Cells run in parallel over processes.

    python benchmarks/convergence.py                      # both grids, nominal start, T = 40 s
    python benchmarks/convergence.py --init fft --seeds 2
    python benchmarks/convergence.py --grid gyro --T 160 --png benchmarks/convergence_gyro.png

``--block-study`` instead compares block lengths (benchctl.calib.ekf docstring) on the same recordings: J1-J3
from the nominal start on MEMS-grade truth, the run time, and how many runs diverged.

    python benchmarks/convergence.py --block-study --trials 8 --T 40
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

from benchctl.calib.ekf import SolverDiverged, solve_ekf  # noqa: E402
from benchctl.calib.model import parameter_errors  # noqa: E402
from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402
from sim import physics  # noqa: E402

GRIDS = {  # scale-factor errors (dimensionless) x bias errors (rad/s for the gyro, m/s^2 for the accelerometer)
    "gyro": ([1e-3, 1e-2, 3e-2, 0.1, 0.2, 0.3, 0.4], [1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3]),
    "accel": ([1e-3, 1e-2, 3e-2, 0.1, 0.2, 0.3, 0.4], [1e-3, 1e-2, 0.1, 0.3, 1.0, 3.0]),
}


def truth_errors(grid: str, scale: float, bias: float, seed: int) -> physics.SensorErrors:
    signs = np.random.default_rng(10_000 + seed).choice([-1.0, 1.0], size=(2, 3))
    S, b = np.eye(3) + np.diag(signs[0] * scale), signs[1] * bias
    if grid == "gyro":
        return physics.SensorErrors(S_w=S, b_w=b)
    return physics.SensorErrors(S_f=S, b_f=b)


def one_run(args):
    grid, i, j, seed, T, init, tol = args
    scales, biases = GRIDS[grid]
    procedure = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
    recording, truth = simulate_procedure(procedure, seed=seed, errors=truth_errors(grid, scales[i], biases[j], seed))
    t0 = time.perf_counter()
    try:
        start = None
        if init == "fft":
            from benchctl.calib.fft import solve_fft

            start = solve_fft(recording, lever_arm=False)
        cal = solve_ekf(recording, init=start)
    except SolverDiverged:
        return grid, i, j, "diverged", float("nan"), time.perf_counter() - t0
    except Exception as exc:  # the FFT start can fail (e.g. a non-positive-definite ellipsoid); counted apart
        return grid, i, j, f"error: {type(exc).__name__}", float("nan"), time.perf_counter() - t0
    errs = parameter_errors(cal, truth)
    worst = max(float(np.max(np.abs(v))) for triad in errs.values() for v in triad.values())
    return grid, i, j, "converged" if worst < tol else "wrong", worst, time.perf_counter() - t0


def cell_label(outcomes: list[str]) -> str:
    ok = sum(o == "converged" for o in outcomes)
    if ok == len(outcomes):
        return "G"
    if ok == 0:
        return "S" if all(o == "diverged" for o in outcomes) else "S!" if "wrong" in outcomes else "S"
    return f"{ok}/{len(outcomes)}"


def boundary(grid: str, table: dict) -> list[str]:
    """Per bias error: the largest scale error up to which every smaller one converged in all seeds."""
    scales, biases = GRIDS[grid]
    lines = []
    for j, b in enumerate(biases):
        last = None
        for i, s in enumerate(scales):
            if table[i, j] != "G":
                break
            last = s
        lines.append(f"bias {b:g}: converges up to scale error {last:g}" if last is not None else
                     f"bias {b:g}: no convergence even at scale error {scales[0]:g}")
    return lines


def plot(results: dict, path: Path, init: str, T: int, seeds: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grids = list(results)
    fig, axes = plt.subplots(1, len(grids), figsize=(6.2 * len(grids), 4.8), squeeze=False)
    for ax, grid in zip(axes[0], grids):
        scales, biases = GRIDS[grid]
        frac = results[grid]["fraction"]
        ax.imshow(frac.T, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
        for i in range(len(scales)):
            for j in range(len(biases)):
                ax.text(i, j, results[grid]["label"][i, j], ha="center", va="center", fontsize=9)
        ax.set_xticks(range(len(scales)), [f"{s:g}" for s in scales])
        ax.set_yticks(range(len(biases)), [f"{b:g}" for b in biases])
        unit = "rad/s" if grid == "gyro" else "m/s²"
        ax.set_xlabel(f"initial {grid} scale-factor error ({'P1' if grid == 'gyro' else 'Q1'})")
        ax.set_ylabel(f"initial {grid} bias error ({'P2' if grid == 'gyro' else 'Q2'}), {unit}")
        ax.set_title(f"{grid}: G converged, S diverged (reported), S! wrong result")
    fig.suptitle(f"EKF convergence region, start {init}, T = {T} s, {seeds} noise seeds per cell")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


BLOCKINGS = {"0.02/0.5 s": (0.02, 0.5), "0.05/0.5 s": (0.05, 0.5), "default 0.1/0.5 s": (0.1, 0.5),
             "0.2/1.0 s": (0.2, 1.0)}


def block_trial(args):
    T, seed = args
    from benchctl.calib import ekf

    procedure = load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml")
    recording, truth = simulate_procedure(procedure, seed=seed)
    out = {}
    for name, (moving, stop) in BLOCKINGS.items():
        ekf.BLOCK_MOVING_S, ekf.BLOCK_STOP_S = moving, stop
        t0 = time.perf_counter()
        try:
            cal = solve_ekf(recording)
            out[name] = (parameter_errors(cal, truth), time.perf_counter() - t0)
        except SolverDiverged:
            out[name] = (None, time.perf_counter() - t0)
    return out


def block_study(T: int, trials: int, jobs: int) -> None:
    from benchctl.calib.model import j_metrics

    with ProcessPoolExecutor(jobs) as pool:
        res = list(pool.map(block_trial, [(T, 2000 + i) for i in range(trials)]))
    keys = [("accelerometer", "J1"), ("accelerometer", "J2"), ("accelerometer", "J3"),
            ("gyroscope", "J1"), ("gyroscope", "J2"), ("gyroscope", "J3")]
    print(f"## block measurements, T = {T} s, {trials} trials, MEMS truth, nominal start\n")
    print("| blocks (moving/stop) | " + " | ".join(f"{a[:5]} {j}" for a, j in keys) + " | median solve s |")
    print("|---" * 8 + "|")
    for name in BLOCKINGS:
        good = [r[name][0] for r in res if r[name][0] is not None]
        times = [r[name][1] for r in res]
        cells = [f"{j_metrics(good)[a][j]:.3g}" for a, j in keys] if good else ["-"] * 6
        print(f"| {name} | " + " | ".join(cells) + f" | {np.median(times):.2f} |"
              + (f" {len(res) - len(good)} of {len(res)} diverged" if len(good) < len(res) else ""))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", choices=["gyro", "accel", "both"], default="both")
    p.add_argument("--T", type=int, default=40, choices=[40, 80, 160], help="segment duration of the plan, s")
    p.add_argument("--seeds", type=int, default=3, help="noise seeds (and sign draws) per cell")
    p.add_argument("--init", choices=["nominal", "fft"], default="nominal")
    p.add_argument("--tol", type=float, default=1e-3, help="largest gauge-free error of a converged result")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--png", type=Path, help="figure to write (default benchmarks/convergence_<init>.png)")
    p.add_argument("--block-study", action="store_true", help="compare block lengths instead (see above)")
    p.add_argument("--trials", type=int, default=8, help="trials of the block study")
    args = p.parse_args(argv)
    if args.block_study:
        block_study(args.T, args.trials, args.jobs)
        return 0
    grids = ["gyro", "accel"] if args.grid == "both" else [args.grid]
    tasks = [(g, i, j, 100 + s, args.T, args.init, args.tol)
             for g in grids for i in range(len(GRIDS[g][0])) for j in range(len(GRIDS[g][1]))
             for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        runs = list(pool.map(one_run, tasks, chunksize=2))
    wall = time.perf_counter() - t0

    results = {}
    for g in grids:
        scales, biases = GRIDS[g]
        outcomes = {(i, j): [] for i in range(len(scales)) for j in range(len(biases))}
        for grid, i, j, outcome, _, _ in runs:
            if grid == g:
                outcomes[i, j].append(outcome)
        label = np.empty((len(scales), len(biases)), object)
        frac = np.zeros((len(scales), len(biases)))
        for (i, j), o in outcomes.items():
            label[i, j] = cell_label(o)
            frac[i, j] = sum(x == "converged" for x in o) / len(o)
        results[g] = {"label": label, "fraction": frac, "outcomes": outcomes}
        unit = "rad/s" if g == "gyro" else "m/s^2"
        print(f"\n## {g} grid, start {args.init}, T = {args.T} s, {args.seeds} seeds per cell "
              f"(rows: bias error {unit}; columns: scale-factor error)\n")
        print("| bias \\ scale | " + " | ".join(f"{s:g}" for s in scales) + " |")
        print("|---" * (len(scales) + 1) + "|")
        for j in reversed(range(len(biases))):
            print(f"| {biases[j]:g} | " + " | ".join(label[i, j] for i in range(len(scales))) + " |")
        counts = {k: sum(o.count(k) for o in outcomes.values()) for k in ("converged", "diverged", "wrong")}
        other = sum(len(o) for o in outcomes.values()) - sum(counts.values())
        print(f"\nruns: {counts['converged']} converged, {counts['diverged']} diverged (reported), "
              f"{counts['wrong']} wrong results returned, {other} start failures")
        print("boundary: " + "; ".join(boundary(g, label)))
    times = [r[5] for r in runs]
    print(f"\n# {len(runs)} runs in {wall:.1f} s wall on {args.jobs} processes (median run {np.median(times):.2f} s)")
    png = args.png or ROOT / "benchmarks" / f"convergence_{args.init}.png"
    plot(results, png, args.init, args.T, args.seeds)
    print(f"# figure: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

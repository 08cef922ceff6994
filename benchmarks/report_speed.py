"""How long report.html takes to draw, per figure: the paper's T = 40 s procedure simulated in memory, solved
with the FFT method (the result) and the EKF (its estimate history), then each figure of
benchctl.report_figures drawn ``--repeats`` times; medians in s, the SVG size in kB, and the whole page.

    python benchmarks/report_speed.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from benchctl import report_figures as rf
from benchctl.calib.ekf import EstimateHistory, estimate_noise, solve_ekf
from benchctl.calib.fft import solve_fft
from benchctl.procedure import load_procedure
from benchctl.report import render_report
from benchctl.simulate import simulate_procedure

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    proc = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
    rec, truth = simulate_procedure(proc, seed=5)
    cal = solve_fft(rec)
    history = EstimateHistory()
    solve_ekf(rec, history=history)
    noise = estimate_noise(rec)
    rf._pyplot()  # the import of matplotlib is paid once per process, outside the figures
    jobs = {"limits": lambda: [rf.limits_figure(cal, proc.limits)],
            "residuals (2)": lambda: rf.residual_figures(cal, rec, noise),
            "record (3 mountings)": lambda: rf.record_figures(rec),
            "spin spectra": lambda: rf.spectrum_figures(rec),
            "EKF history": lambda: [rf.ekf_history_figure(history)],
            "Allan deviation": lambda: [rf.allan_figure(rec, noise)],
            }
    print(f"{'figure':<26} {'median s':>9} {'kB':>6}")
    for name, job in jobs.items():
        times, size = [], 0
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            figures = [f for f in job() if f is not None]
            times.append(time.perf_counter() - t0)
            size = sum(len(f.svg) for f in figures) // 1000
        print(f"{name:<26} {statistics.median(times):9.2f} {size:6d}")
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        page = render_report(cal, proc.limits.evaluate(cal), "PASS", rec, {}, (), truth, limits=proc.limits,
                             ekf_history=history)
        times.append(time.perf_counter() - t0)
    print(f"{'whole page':<26} {statistics.median(times):9.2f} {len(page) // 1000:6d}")


if __name__ == "__main__":
    main()

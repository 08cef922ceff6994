"""Read/write speed of benchctl-recording/1 for a paper-T160-sized run (about 150 000 samples).

Usage: python benchmarks/recording_speed.py [--rows N] [--repeats R]
Prints the median over repeats of writing (one shot) and reading, for the 7 required columns and for the
9 columns the runner writes (temp, counter), and the parse floor: numpy's loadtxt on the same values rounded
to 3 decimals (tokenising without the slow path of correctly rounded 17-digit conversion).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchctl.recording import Segment, read_recording, write_recording


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=150_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.rows
    t = np.arange(n) / 100.0
    accel = np.array([0.1, -0.2, 9.81]) + 1e-3 * rng.standard_normal((n, 3))
    gyro = 1e-3 * rng.standard_normal((n, 3))
    segs = [Segment(1, "stop", 0.0, float(t[-1]))]
    print(f"rows: {n}, repeats: {args.repeats} (median)")
    print(f"{'case':<44} {'write s':>8} {'read s':>8} {'MB':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        cases = {
            "required columns (7)": {},
            "with temp, counter (9)": {"temp": 25 + 0.1 * rng.standard_normal(n), "counter": np.arange(n) % 65536},
            "parse floor: 7 columns, 3 decimals": "round",
        }
        for i, (name, extra) in enumerate(cases.items()):
            a, g = (np.round(accel, 3), np.round(gyro, 3)) if extra == "round" else (accel, gyro)
            ex = {} if extra == "round" else extra
            k = [0]

            def write():
                k[0] += 1
                write_recording(Path(tmp) / f"{i}-{k[0]}", {"sample_rate_hz": 100.0}, t, a, g, segs, ex)

            w = _timed(write, args.repeats)
            run = Path(tmp) / f"{i}-1"
            r = _timed(lambda: read_recording(run), args.repeats)
            mb = (run / "imu.csv").stat().st_size / 1e6
            print(f"{name:<44} {w:8.3f} {r:8.3f} {mb:6.1f}")


if __name__ == "__main__":
    main()

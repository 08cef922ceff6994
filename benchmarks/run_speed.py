"""Wall time and accuracy of `benchctl run` on the simulated station (real drivers, emulated devices).

Usage: python benchmarks/run_speed.py [--procedure procedures/paper-T40.yaml] [--runs 3] [--speed 50]
Prints, per run: wall time of the run (recording + solve), samples, and the gauge-free J1-J3 of the result
against sim-truth.yaml (section 7 of DESIGN.md), then the median wall time.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from benchctl.calib.model import Calibration, j_metrics, parameter_errors
from benchctl.procedure import load_procedure
from benchctl.operators import AutoOperator
from benchctl.runner import Runner
from benchctl.station import build_station, simulated_station_config

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procedure", default=str(ROOT / "procedures" / "paper-T40.yaml"))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--speed", type=float, default=50.0)
    args = ap.parse_args()
    procedure = load_procedure(args.procedure)
    print(f"{procedure.name}: {procedure.bench_time_s():.0f} s of bench time, virtual clock x{args.speed:g}")
    print(f"{'seed':>4} {'wall s':>7} {'samples':>8} {'verdict':>8} | {'acc J1':>8} {'acc J2':>8} {'acc J3':>8} | "
          f"{'gyr J1':>8} {'gyr J2':>8} {'gyr J3':>8}")
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(1, args.runs + 1):
            run_dir = Path(tmp) / f"run{seed}"
            t0 = time.perf_counter()
            config = simulated_station_config(seed=seed, speed=args.speed)
            with build_station(config, procedure.site, sample_rate_hz=procedure.sample_rate_hz) as station:
                result = Runner(procedure, station, run_dir, operator=AutoOperator()).run()
            wall = time.perf_counter() - t0
            walls.append(wall)
            if result.calibration is None:
                print(f"{seed:>4} {wall:7.1f} {'-':>8} {result.status:>8} | {result.message}")
                continue
            j = j_metrics(parameter_errors(result.calibration, Calibration.read(run_dir / "sim-truth.yaml")))
            a, g = j["accelerometer"], j["gyroscope"]
            samples = sum(1 for _ in open(run_dir / "imu.csv")) - 1
            print(f"{seed:>4} {wall:7.1f} {samples:>8} {result.verdict:>8} | {a['J1']:8.2e} {a['J2']:8.2e} "
                  f"{a['J3']:8.2e} | {g['J1']:8.2e} {g['J2']:8.2e} {g['J3']:8.2e}")
    print(f"median wall time: {statistics.median(walls):.1f} s over {len(walls)} runs")


if __name__ == "__main__":
    main()

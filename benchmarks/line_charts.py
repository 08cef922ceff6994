"""Control charts of simulated production runs on an ageing station (benchctl results chart), and its self-check.

30 DUTs (independent simulated tactical-grade IMUs: unit-to-unit spread 1000 ppm) are calibrated one a day on
station ``sim-line-1`` with the paper's T = 40 procedure (batch simulation, FFT solver), and every 3rd day the
station's reference IMU (always the same truth, fresh noise and fixture errors). The station is stable until day
``--ageing-from``, then ages: the turntable's rate calibration drifts (its encoder wheel wears), the shaft turning
``--rate-error-ppm`` faster than commanded on the last day, growing linearly from 0. The solvers take the
commanded rate as the truth, so every gyro scale factor they report grows by that much: the parameter drift the
charts and the self-check are there to catch (simulated exactly: a gyro seeing (1 + e) times the commanded rate
reads S_w (1 + e) w, so the recording is that of an IMU with S_w (1 + e) on a perfect table).
``--wobble-mrad``: a second kind of wear, the shaft's rate non-uniformity (periodic in the table angle), which the
FFT model does not have: a result whose residuals disagree with the noise is refused (no calibration written),
counted here as refused. The results go into a results database; the page is ``benchctl results chart``'s.

    .venv/bin/python benchmarks/line_charts.py --out docs/control-charts.html --screenshot docs/control-charts.png
    .venv/bin/python benchmarks/line_charts.py --rate-error-ppm 0 --out /tmp/stable.html     # a stable station
"""

from __future__ import annotations

import argparse
import datetime as _dt
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402
from benchctl.calib.sanity import ResultRejected  # noqa: E402
from benchctl.solve import solve_recording  # noqa: E402
from benchctl.store import ResultStore, result_record  # noqa: E402
from sim.physics import SensorErrors  # noqa: E402

REFERENCE_SEED = 999


def one_run(procedure, seed: int, wobble_rad: float, rate_error: float, errors=None):
    """The FFT calibration of one simulated run on a table turning (1 + rate_error) times the commanded rate."""
    if errors is None:
        errors = SensorErrors.random(np.random.default_rng([seed, 17]), "tactical")
    errors = replace(errors, S_w=errors.S_w * (1.0 + rate_error))
    recording, _ = simulate_procedure(procedure, seed=seed, grade="tactical", wobble_rad=wobble_rad, errors=errors)
    return solve_recording(recording, method="fft")


def summarise(store_target: str, baseline: int) -> None:
    """What the chart page shows, as a table: per chart (the fleet's, the reference IMU's as the self-check judges
    it) the parameters with a signal, the signals by rule and the first judged result that signalled."""
    from benchctl.control import REFERENCE_BASELINE, self_check_rate, station_series

    with ResultStore(store_target) as store:
        results = store.query()
    charts = {"fleet (DUTs)": (station_series([r for r in results if r.dut_serial != "REF-001"], baseline),
                               baseline),
              "reference IMU (self-check)": (station_series([r for r in results if r.dut_serial == "REF-001"],
                                                            REFERENCE_BASELINE, floor=True,
                                                            false_alarm=self_check_rate()), REFERENCE_BASELINE)}
    print("| chart | results (baseline) | parameters with a signal | signals by rule | first signal at judged result |")
    print("|---|---:|---:|---|---:|")
    for label, (by_station, m) in charts.items():
        for series in by_station.values():
            first = next(iter(series.values()))
            flagged = [s for s in series.values() if s.signals]
            by_rule: dict[str, int] = {}
            for s in flagged:
                for rules in s.signals.values():
                    for r in rules:
                        by_rule[r] = by_rule.get(r, 0) + 1
            earliest = min((min(s.signals) for s in flagged), default=None)
            print(f"| {label} | {len(first.values)} ({m}) | {len(flagged)} of {len(series)} | "
                  f"{', '.join(f'{k}: {v}' for k, v in sorted(by_rule.items())) or '-'} | "
                  f"{'-' if earliest is None else earliest - m + 1} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--days", type=int, default=30)
    p.add_argument("--rate-error-ppm", type=float, default=300.0, help="table rate error on the last day")
    p.add_argument("--ageing-from", type=int, default=15, help="the first day the station ages")
    p.add_argument("--wobble-mrad", type=float, default=0.0, help="shaft rate non-uniformity on the last day")
    p.add_argument("--baseline", type=int, default=10)
    p.add_argument("--store", help="results database (default: a new SQLite file in a temporary folder)")
    p.add_argument("--out", default="control-charts.html")
    p.add_argument("--screenshot", help="PNG of the page in headless Chromium")
    args = p.parse_args(argv)

    procedure = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
    store_target = args.store or str(Path(tempfile.mkdtemp(prefix="line-charts-")) / "results.sqlite")
    start = (_dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(days=args.days)).replace(microsecond=0)
    # the reference IMU: one truth for every self-check, fresh noise and fixture errors each time
    reference = SensorErrors.random(np.random.default_rng(REFERENCE_SEED), "tactical")
    t0 = time.perf_counter()
    refused = []
    with ResultStore(store_target) as store:
        for day in range(args.days):
            age = max(0, day - args.ageing_from + 1) / max(1, args.days - args.ageing_from)
            wobble, rate_error = args.wobble_mrad * 1e-3 * age, args.rate_error_ppm * 1e-6 * age
            seeds = [100 + day] + ([REFERENCE_SEED] if day % 3 == 0 else [])
            for k, seed in enumerate(seeds):
                is_ref = seed == REFERENCE_SEED
                try:
                    cal = one_run(procedure, 5000 + day if is_ref else seed, wobble, rate_error,
                                  reference if is_ref else None)
                except ResultRejected as exc:
                    refused.append(f"day {day} {'REF-001' if is_ref else seed}: {str(exc)[:90]}")
                    continue
                serial = "REF-001" if is_ref else f"SIM-{seed:04d}"
                cal.imu = {"serial": serial}
                cal.source.update(station={"id": "sim-line-1"}, procedure={"name": procedure.name,
                                                                            "sha256": procedure.sha256})
                verdict = "FAIL" if any(v.verdict == "FAIL" for v in procedure.limits.evaluate(cal)) else "PASS"
                when = (start + _dt.timedelta(days=day, hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ")
                store.add_record(result_record(cal, verdict, f"runs/day{day:02d}-{serial}", created_at=when))
        n = store.count()
    print(f"{n} results in {time.perf_counter() - t0:.1f} s into {store_target}; station stable until day "
          f"{args.ageing_from - 1}, then the table rate error grows to {args.rate_error_ppm:g} ppm and the wobble to "
          f"{args.wobble_mrad:g} mrad on day {args.days - 1}; {len(refused)} results refused by the result check")
    for line in refused:
        print("  refused:", line)
    summarise(store_target, args.baseline)
    cli = [sys.executable, "-m", "benchctl.cli", "results"]
    subprocess.run(cli + ["chart", "--store", store_target, "--out", args.out, "--baseline", str(args.baseline),
                          "--reference", "REF-001"], check=True, cwd=ROOT)
    check = subprocess.run(cli + ["selfcheck", "--store", store_target, "--station", "sim-line-1", "--reference",
                                  "REF-001", "--every-days", "7"], cwd=ROOT, capture_output=True, text=True)
    print(check.stdout.strip())
    if args.screenshot:
        browser = shutil.which("chromium") or shutil.which("chromium-browser")
        if browser is None:
            print("no chromium: apt-get install chromium for the screenshot")
            return 1
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        "--window-size=1400,3500", f"--screenshot={Path(args.screenshot).resolve()}",
                        Path(args.out).resolve().as_uri()], check=True, capture_output=True, timeout=120)
        print(f"wrote {args.screenshot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

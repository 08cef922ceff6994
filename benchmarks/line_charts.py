"""Control charts of simulated production runs on an ageing station (benchctl results chart), and its self-check.

30 DUTs (independent simulated tactical-grade IMUs: unit-to-unit spread 1000 ppm) are calibrated one a day on
station ``sim-line-1`` with the paper's T = 40 procedure (batch simulation, FFT solver), and every 3rd day the
station's reference IMU (always the same truth, fresh noise and fixture errors). The station ages: its bearing
wears, the shaft's rate non-uniformity (wobble, periodic in the table angle) grows linearly from 0 to
``--wobble-mrad`` over the days. The FFT solver does not model it, so its results move away from the truth as
the wobble grows: the drift the charts and the self-check are there to catch. The results go into a results
database; the page is ``benchctl results chart``'s.

    .venv/bin/python benchmarks/line_charts.py --out docs/control-charts.html --screenshot docs/control-charts.png
"""

from __future__ import annotations

import argparse
import datetime as _dt
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402
from benchctl.solve import solve_recording  # noqa: E402
from benchctl.store import ResultStore, result_record  # noqa: E402
from sim.physics import SensorErrors  # noqa: E402

REFERENCE_SEED = 999


def one_run(procedure, seed: int, wobble_rad: float, errors=None):
    recording, truth = simulate_procedure(procedure, seed=seed, grade="tactical", wobble_rad=wobble_rad,
                                          errors=errors)
    return solve_recording(recording, method="fft"), truth


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--days", type=int, default=30)
    p.add_argument("--wobble-mrad", type=float, default=1.0, help="shaft rate non-uniformity on the last day")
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
    with ResultStore(store_target) as store:
        for day in range(args.days):
            wobble = args.wobble_mrad * 1e-3 * day / max(1, args.days - 1)
            seeds = [100 + day] + ([REFERENCE_SEED] if day % 3 == 0 else [])
            for k, seed in enumerate(seeds):
                is_ref = seed == REFERENCE_SEED
                cal, _ = one_run(procedure, 5000 + day if is_ref else seed, wobble, reference if is_ref else None)
                serial = "REF-001" if is_ref else f"SIM-{seed:04d}"
                cal.imu = {"serial": serial}
                cal.source.update(station={"id": "sim-line-1"}, procedure={"name": procedure.name,
                                                                            "sha256": procedure.sha256})
                verdict = "FAIL" if any(v.verdict == "FAIL" for v in procedure.limits.evaluate(cal)) else "PASS"
                when = (start + _dt.timedelta(days=day, hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ")
                store.add_record(result_record(cal, verdict, f"runs/day{day:02d}-{serial}", created_at=when))
        n = store.count()
    print(f"{n} results in {time.perf_counter() - t0:.1f} s into {store_target}")
    cli = [sys.executable, "-m", "benchctl.cli", "results"]
    subprocess.run(cli + ["chart", "--store", store_target, "--out", args.out, "--baseline", str(args.baseline),
                          "--reference", "REF-001"], check=True, cwd=ROOT)
    check = subprocess.run(cli + ["selfcheck", "--store", store_target, "--station", "sim-line-1", "--reference",
                                  "REF-001", "--baseline", "4", "--every-days", "7"], cwd=ROOT,
                           capture_output=True, text=True)
    print(check.stdout.strip())
    if args.screenshot:
        browser = shutil.which("chromium") or shutil.which("chromium-browser")
        if browser is None:
            print("no chromium: apt-get install chromium for the screenshot")
            return 1
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        "--window-size=1400,2400", f"--screenshot={Path(args.screenshot).resolve()}",
                        Path(args.out).resolve().as_uri()], check=True, capture_output=True, timeout=120)
        print(f"wrote {args.screenshot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of reading and solving a recording: median over repeats, one process (one core).

    python benchmarks/speed.py --T 160 --method fft --repeats 7
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.recording import read_recording, write_recording  # noqa: E402
from benchctl.simulate import simulate_procedure  # noqa: E402
from benchctl.solve import solve_recording  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--T", default="40,160")
    p.add_argument("--method", default="fft")
    p.add_argument("--lever-arm", choices=("auto", "on", "off"), default="off")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    lever = {"auto": "auto", "on": True, "off": False}[args.lever_arm]
    print(f"{'T s':>5} {'samples':>8} {'method':>6} {'read s':>8} {'solve s':>8} {'total s':>8}   (median of "
          f"{args.repeats}, lever arm {args.lever_arm})")
    for T in (int(x) for x in args.T.split(",")):
        rec, _ = simulate_procedure(load_procedure(ROOT / "procedures" / f"paper-T{T}.yaml"), seed=1)
        with tempfile.TemporaryDirectory() as tmp:
            write_recording(Path(tmp) / "run", rec.meta, rec.t, rec.accel, rec.gyro, rec.segments, rec.extra)
            reads, solves = [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                r = read_recording(Path(tmp) / "run")
                t1 = time.perf_counter()
                solve_recording(r, args.method, lever_arm=lever)
                t2 = time.perf_counter()
                reads.append(t1 - t0), solves.append(t2 - t1)
        rm, sm = statistics.median(reads), statistics.median(solves)
        print(f"{T:5d} {len(rec.t):8d} {args.method:>6} {rm:8.3f} {sm:8.3f} {rm + sm:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

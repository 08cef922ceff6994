"""The recording reader with pyarrow's CSV parser (extra ``fast``) against numpy's ``loadtxt`` path, the
reader before issue 15 (issue 15 item 1), on the T = 160 s and T = 640 s recordings of paper-T160.

Usage: python benchmarks/reader_speed.py [--repeats 7] [--data DIR]

Each row reads the same run with ``read_recording`` both ways, alternating which goes first from pair to pair;
it prints the median wall time and CPU time (all threads of the process: pyarrow parses on several) of each and
the median of the per-pair ratios, and checks that both give the same bits. The recordings (seed 1) are
simulated into --data (default: a temporary folder) unless they are there (the same layout as cli_speed.py).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cli_speed import recordings  # noqa: E402  (the same simulated runs)

from benchctl import recording as rec_mod  # noqa: E402


def timed(read, run: Path):
    t0, c0 = time.perf_counter(), time.process_time()
    rec = read(run)
    return time.perf_counter() - t0, time.process_time() - c0, rec


def numpy_path(run: Path):
    with mock.patch.object(rec_mod, "_read_numbers_arrow", lambda path, ncol: None):
        return rec_mod.read_recording(run)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--data", type=Path)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = recordings(args.data or Path(tmp))
        print(f"{args.repeats} pairs per row, medians; ratio = median over the pairs of numpy / pyarrow\n")
        print("| recording | samples | pyarrow wall s | numpy wall s | wall ratio | pyarrow CPU s | numpy CPU s | "
              "CPU ratio | same bits |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
        for T, run in runs.items():
            fast, slow = [], []
            same = True
            for i in range(args.repeats + 1):  # the first pair fills the page cache and is discarded
                order = ((rec_mod.read_recording, fast), (numpy_path, slow))
                got = [(out, timed(read, run)) for read, out in (order if i % 2 else order[::-1])]
                a, b = (g[1][2] for g in got)
                same &= all(np.array_equal(getattr(a, k).view(np.uint64), getattr(b, k).view(np.uint64))
                            for k in ("t", "accel", "gyro"))
                if i:
                    for out, (wall, cpu, _) in got:
                        out.append((wall, cpu))
            med = statistics.median
            print(f"| T = {T} s | {len(a.t)} | {med(w for w, _ in fast):.3f} | {med(w for w, _ in slow):.3f} | "
                  f"{med(s[0] / f[0] for f, s in zip(fast, slow)):.2f} | {med(c for _, c in fast):.3f} | "
                  f"{med(c for _, c in slow):.3f} | {med(s[1] / f[1] for f, s in zip(fast, slow)):.2f} | "
                  f"{'yes' if same else 'NO'} |", flush=True)


if __name__ == "__main__":
    main()

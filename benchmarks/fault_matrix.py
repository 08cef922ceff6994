"""The fault-injection matrix on the simulated station: prints one row per case (benchmarks/README_reliability.md).

    .venv/bin/python benchmarks/fault_matrix.py [--kills 20] [--single-kills N] [--power-cuts 8] [--seed 3]
        [--speed X] [--out DIR]

Cases: uninterrupted reference runs; SIGKILL of the controller process at --single-kills random points of a
run (each a run of its own, killed once and resumed; default --kills), and one run killed at --kills points in
turn; power cuts at random journal events (only what was fsynced survives); a full disk on each file of the run
directory; the results database out of reach (with the local outbox, and without one); a checksum-valid
corrupted SampleTimeFine every 500 frames. Each case on a bench of its own (emulated devices fresh). A resume
that ends in the bench's own fault (exit 3, an emulator starved of the CPU) is resumed again, up to 3 times,
and said in the notes. Columns: the faulted run's exit code, samples published before the fault and missing after, the
table at rest after the fault, the resume's exit code, the recording complete, and the final result's RMS and
largest error against sim-truth.yaml in its own sigma (about 1 and below ~3.5 for an uninterrupted run of 54
parameters). The harness is the tests' (tests/fault_harness.py, tests/fault_cases.py).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _row(case, wall_s: float) -> str:
    fault_exit = ("-" if case.fault.startswith("none") else "killed") if case.fault_exit is None else str(case.fault_exit)
    resume = "-" if case.resume_exit is None else str(case.resume_exit)
    notes = "; ".join(case.notes)
    return (f"| {case.fault} | {fault_exit} | {case.lost_samples} | {'yes' if case.at_rest else 'NO'} | {resume} | "
            f"{'yes' if case.complete else 'NO'} | {case.rms_z:.2f} | {case.max_z:.2f} | {wall_s:.1f} | {notes} |")


def main() -> None:
    import pytest

    from fast_runs import FAST, fast_procedure
    from fault_cases import (corrupted_frames_case, database_case, disk_full_case, power_cut_case, reference_run,
                             sigkill_case, sigkill_chain)
    from fault_harness import Bench, journal_lines, reference_points

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--single-kills", type=int, default=None, help="runs killed once each (default: --kills)")
    p.add_argument("--speed", type=float, default=None, help="virtual clock speed of the bench (default: the "
                   "harness's)")
    p.add_argument("--power-cuts", type=int, default=8)
    p.add_argument("--references", type=int, default=3)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="fault-matrix-"))
    base.mkdir(parents=True, exist_ok=True)
    proc_file = base / "fast-3.yaml"
    proc_file.write_text(FAST)
    procedure = fast_procedure(base)
    rng = np.random.default_rng(args.seed)
    cases = []
    print("| fault | faulted run exit | published samples lost | table at rest | resume exit | recording complete "
          "| RMS error/sigma | max abs error/sigma | wall s | notes |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def record(fn, *a, **k):
        t0 = time.monotonic()
        case = fn(*a, **k)
        cases.append(case)
        print(_row(case, time.monotonic() - t0), flush=True)
        return case

    bench_options = {"speed": args.speed} if args.speed else {}
    single = args.kills if args.single_kills is None else args.single_kills

    def on_bench(fn, *a):
        bench = Bench(seed=args.seed, **bench_options)  # a bench per case, as in the tests
        try:
            return fn(bench, *a)
        finally:
            bench.close()

    for k in range(args.references):
        record(on_bench, reference_run, proc_file, base / f"reference-{k}")
    points = reference_points(base / "reference-0")
    lines = journal_lines(base / "reference-0")
    names = {v: f"{k[0]} (mounting {k[1]}, step {k[2]})" if k[1] else k[0] for k, v in points.items()}
    for k, point in enumerate(np.sort(rng.integers(1, lines + 1, size=single))):
        record(on_bench, sigkill_case, proc_file, base / f"kill-{k}", points, int(point),
               f"line {point}/{lines}: {names.get(int(point), '?')}")
    record(on_bench, sigkill_chain, proc_file, base / "kill-chain", points,
           np.sort(rng.integers(1, lines - 2, size=args.kills)))
    events = ["step_end", "segment_start", "rate_reached", "mounting_end", "prompt", "run_end", "solved"]
    with pytest.MonkeyPatch.context() as mp:
        for k in range(args.power_cuts):
            event = events[k % len(events)]
            nth = 1 if event in ("run_end", "solved") else int(rng.integers(1, 4 if event == "mounting_end" else 8))
            record(power_cut_case, procedure, base / f"cut-{k}" / "run", base / f"cut-{k}" / "after", mp, event, nth)
        for k, (name, budget) in enumerate([("imu.csv", 250_000), ("table.csv", 3_000), ("journal.jsonl", 4_000),
                                            ("run.yaml.tmp", 8_000), ("calibration.yaml", 0)]):
            (base / f"full-{k}").mkdir()
            record(disk_full_case, procedure, base / f"full-{k}" / "run", mp, name, budget)
    for outbox in (True, False):
        (base / f"db-{outbox}").mkdir()
        record(database_case, procedure, base / f"db-{outbox}" / "run", outbox)
    for k in range(3):
        record(corrupted_frames_case, procedure, base / f"corrupt-{k}" / "run", 500, args.seed + k)

    faulted = [c for c in cases if not c.fault.startswith("none")]
    z_faulted = np.concatenate([c.z for c in faulted if c.z is not None])
    z_ref = np.concatenate([c.z for c in cases if c.fault.startswith("none") and c.z is not None])
    print(f"\n{len(faulted)} faulted cases: published samples lost {sum(c.lost_samples for c in faulted)}, table at "
          f"rest in {sum(c.at_rest for c in faulted)}, resumed to exit 0 in "
          f"{sum(c.resume_exit == 0 for c in faulted)}, recording complete in {sum(c.complete for c in faulted)}")
    print(f"RMS error/sigma pooled over the faulted cases' results: {np.sqrt(np.mean(z_faulted**2)):.2f} "
          f"({z_faulted.size} parameters); over the uninterrupted runs: {np.sqrt(np.mean(z_ref**2)):.2f}")
    print(f"run directories in {base}")


if __name__ == "__main__":
    main()

"""How fast malformed files are refused, and what the accuracy bound of a plan costs in memory.

    .venv/bin/python benchmarks/bad_inputs.py [--repeats 5]

Part 1: each hostile file through the reader that takes it (procedure, station, run.yaml), median wall time of
the refusal over the repeats, and the first words of the located error. Part 2: peak memory (tracemalloc) of
``benchctl check``'s Cramer-Rao bound for one spin of N samples per mounting: the figure behind
``benchctl.plan_check.BOUND_BYTES_PER_SAMPLE``, with which check refuses a plan whose bound would not fit before
it allocates anything.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BOMB = "".join(f"{c}: &{c} [" + ",".join([f"*{p}"] * 9 if p else ['"lol"'] * 9) + "]\n"
               for p, c in zip([""] + list("abcdefgh"), "abcdefghi"))
CASES = {
    f"alias bomb ({len(BOMB)} bytes, 9^9 values)": BOMB.encode(),
    "20 000-level flow nesting": b"[" * 20000 + b"]" * 20000,
    "2 000-level block nesting": "".join("  " * i + "- \n" for i in range(2000)).encode(),
    "recursive alias": b"a: &x [1, *x]\n",
    "not UTF-8 (byte 0xe9 on line 14)": (ROOT / "procedures" / "paper-T40.yaml").read_bytes().replace(
        b"label side", b"\xe9tiquette side"),
    "timestamp out of range": b"created: 2026-13-45\n",
    "a 5000-digit integer": b"n: " + b"9" * 5000 + b"\n",
    "python tag": b"x: !!python/object/apply:os.system [ls]\n",
    "NUL byte": b"a: 1\n\x00\n",
    "1.5 MiB of comment (over the 1 MiB limit)": b"# " + b"x" * (3 << 19) + b"\n",
}


def _readers(tmp: Path):
    from benchctl.procedure import load_procedure
    from benchctl.recording import read_recording
    from benchctl.station import load_station

    run = tmp / "run"
    run.mkdir()
    return {"procedure": (tmp / "p.yaml", load_procedure), "station": (tmp / "s.yaml", load_station),
            "run.yaml": (run / "run.yaml", lambda path: read_recording(path.parent))}


def refusal_table(repeats: int) -> None:
    print("| file | reader | median refusal, ms | the error begins |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        readers = _readers(Path(d))
        for name, content in CASES.items():
            for reader, (path, read) in readers.items():
                path.write_bytes(content)
                times, message = [], ""
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    try:
                        read(path)
                        message = "(accepted)"
                    except ValueError as exc:
                        message = str(exc).replace(str(path), path.name)
                    times.append(time.perf_counter() - t0)
                print(f"| {name} | {reader} | {1e3 * statistics.median(times):.1f} | {message[:90]} |")


def bound_memory_table() -> None:
    from benchctl.calib.crlb import check_plan
    from benchctl.procedure import load_procedure

    print("\n| spin samples per mounting | bound peak memory, MB | per sample, bytes | wall s |")
    print("|---|---|---|---|")
    base = None
    with tempfile.TemporaryDirectory() as d:
        for seconds in (40, 400, 2000):
            text = "format: benchctl-procedure/1\nname: long\nsample_rate: 100 Hz\nmountings:\n" + "".join(
                f"  - {{name: {a}, axis: '{a}', prompt: p, steps: [{{stop: {{duration: 10 s}}}}, "
                f"{{spin: {{rate: 2 rad/s, duration: {seconds} s}}}}, {{stop: {{duration: 10 s}}}}]}}\n"
                for a in ("+x", "+y", "+z"))
            path = Path(d) / "long.yaml"
            path.write_text(text)
            proc = load_procedure(path)
            tracemalloc.start()
            t0 = time.perf_counter()
            check_plan(proc)
            wall = time.perf_counter() - t0
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            n = seconds * 100
            if base is None:
                base = (n, peak)
            per = (peak - base[1]) / (n - base[0]) if n != base[0] else float("nan")
            print(f"| {n} | {peak / 1e6:.1f} | {per:.0f} | {wall:.2f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    refusal_table(args.repeats)
    bound_memory_table()


if __name__ == "__main__":
    main()

"""Xbus parser throughput, the 10^6-byte fuzz run, and the CPU share of a live 2 kHz acquisition.

    .venv/bin/python benchmarks/xbus_throughput.py [--frames 200000] [--fuzz-bytes 1000000] [--live-s 10]
    .venv/bin/python benchmarks/xbus_throughput.py --only live --live-s 600 --live-read batch   # 10 min at 2 kHz

1. Frames/s on one core (process CPU time, best of --repeats): the MTData2 frames the serial driver asks for
   (PacketCounter, SampleTimeFine, Acceleration, RateOfTurn, Temperature, StatusWord; f32; 61 bytes), fed in
   chunks of 4 KiB and of 64 KiB. The general path (XbusParser: framing; + Mtdata2Decoder or decode_mtdata2;
   + the per-sample driver path to ImuSample), and the stream path (drivers.xbus_stream: XbusStreamParser
   framing + checksum + decoding over arrays; + the time base check to a SampleBatch, which is the driver's
   whole path from bytes to samples; + ImuSample objects, what read() hands out one by one).
2. Fuzz: tests/test_xbus_fuzz.run_fuzz on >= 10^6 random and corrupted bytes, both parser settings.
3. Live: the emulated MTi in a process of its own (sim/serve_xsens.py, real clock, shipped at 115200 baud) on a
   pty; XsensSerialImu in this process finds it at 115200, switches it to 2 000 000 baud for 2000 Hz, then
   reads for --live-s seconds with read_batch() (the recorder's path) and, for comparison, with read().
   Checked: every PacketCounter in sequence (0 lost), every time exactly 5 ticks after the one before; CPU
   share = this process's CPU time (all its threads) / wall time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

from drivers import xbus  # noqa: E402
from drivers.xbus import Xdi  # noqa: E402


def driver_frames(n: int) -> bytes:
    rng = np.random.default_rng(0)
    acc = rng.normal(0, 5, (n, 3))
    gyr = rng.normal(0, 1, (n, 3))
    frames = []
    for k in range(n):
        payload = xbus.encode_mtdata2([
            (Xdi.PACKET_COUNTER, k & 0xFFFF), (Xdi.SAMPLE_TIME_FINE, (5 * k) & 0xFFFFFFFF),
            (Xdi.ACCELERATION, acc[k]), (Xdi.RATE_OF_TURN, gyr[k]), (Xdi.TEMPERATURE, 25.0),
            (Xdi.STATUS_WORD, 1)])
        frames.append(xbus.build_message(xbus.Mid.MT_DATA2, payload))
    return b"".join(frames)


def _timed(fn) -> tuple[float, object]:
    t0 = time.process_time()
    result = fn()
    return time.process_time() - t0, result


def _best(fn, repeats: int) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        dt, result = _timed(fn)
        best = min(best, dt)
    return best, result


def parser_table(n: int, repeats: int = 3) -> list[tuple[str, int, float]]:
    """(path, chunk bytes, frames/s)."""
    from drivers.timebase import TimeBase
    from drivers.xbus_stream import Mtdata2Samples, XbusStreamParser
    from drivers.xsens_serial import READ_BATCH_BYTES, XsensSerialImu

    stream = driver_frames(n)
    rows = []
    for size in (4096, READ_BATCH_BYTES, 65536):  # READ_BATCH_BYTES: what the driver feeds at a time at 2 kHz
        chunks = [stream[i : i + size] for i in range(0, len(stream), size)]

        def framing(parser):
            return sum(len(parser.feed(c)) for c in chunks)

        def framing_and_decoding():
            parser, decode = xbus.XbusParser({0xFF}, True), xbus.Mtdata2Decoder()
            return sum(1 for c in chunks for m in parser.feed(c) if decode(m.data))

        def driver_path():  # the round-1 driver: per-frame decode and time check to ImuSample
            imu = XsensSerialImu("unused")
            timebase = TimeBase(10_000)
            timebase.set_rate(2000)
            parser, decode, count = xbus.XbusParser({0xFF}, True), xbus.Mtdata2Decoder(), 0
            for c in chunks:
                for m in parser.feed(c):
                    d = decode(m.data)
                    temp = d.get(Xdi.TEMPERATURE)
                    item = (d[Xdi.ACCELERATION], d[Xdi.RATE_OF_TURN], temp[0] if temp else None, d.get(Xdi.STATUS_WORD))
                    for (a, g, tt, st), ticks, cnt in timebase.push(d[Xdi.SAMPLE_TIME_FINE], d[Xdi.PACKET_COUNTER], item):
                        imu.stats.samples += 1
                        count += 1
            return count

        def stream_framing():
            parser = XbusStreamParser({0xFF}, True)
            return sum(getattr(item, "n", 1) for c in chunks for item in parser.feed_batches(c))

        def stream_samples(objects: bool):
            timebase = TimeBase(10_000)
            timebase.set_rate(2000)
            samples = Mtdata2Samples(XbusStreamParser({0xFF}, True), timebase, "bench")
            count = 0
            for c in chunks:
                for batch in samples.feed(c):
                    count += len(batch.samples()) if objects else len(batch)
            return count + sum(len(b) for b in samples.flush())

        for name, fn in (("general: framing (BID filter + tiling check)", lambda: framing(xbus.XbusParser({0xFF}, True))),
                         ("general: framing (no filters)", lambda: framing(xbus.XbusParser())),
                         ("general: framing + MTData2 decoding (cached layout)", framing_and_decoding),
                         ("general: per-sample path to ImuSample", driver_path),
                         ("stream: framing + checksum + decoding (arrays)", stream_framing),
                         ("stream: bytes to samples (SampleBatch, time base)", lambda: stream_samples(False)),
                         ("stream: bytes to ImuSample objects (read())", lambda: stream_samples(True))):
            dt, count = _best(fn, repeats)
            assert count == n, (name, count)
            rows.append((name, size, n / dt))
    return rows


def fuzz_table(n_bytes: int) -> list[tuple]:
    from test_xbus_fuzz import run_fuzz

    rows = []
    for name, bids, check in (("no filters", None, False), ("BID 0xFF + tiling check (driver)", {0xFF}, True)):
        t0 = time.perf_counter()
        res = run_fuzz(n_bytes, seed=2026, bids=bids, check_mtdata2=check)
        rows.append((name, res, time.perf_counter() - t0))
    return rows


def live(seconds: float, rate_hz: int = 2000, use_batches: bool = True) -> dict:
    """The emulated MTi in its own process; this process's CPU per wall second while the driver streams."""
    import subprocess

    from drivers.xsens_serial import XsensSerialImu

    emulator = subprocess.Popen([sys.executable, "-m", "sim.serve_xsens", "--baudrate", "115200"], cwd=ROOT,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        port = emulator.stdout.readline().strip()
        with XsensSerialImu(port, timeout_s=2.0, min_wall_timeout_s=2.0) as imu:
            found = imu.baudrate
            imu.configure(rate_hz)
            switched = imu.baudrate
            imu.start()
            first = imu.read_batch()
            ticks, counters = [np.rint(first.t * 1e4).astype(np.int64)], [first.counter]
            wall0, proc0 = time.monotonic(), time.process_time()
            n = 0
            while time.monotonic() - wall0 < seconds:
                if use_batches:
                    batch = imu.read_batch()
                    ticks.append(np.rint(batch.t * 1e4).astype(np.int64))
                    counters.append(batch.counter)
                    n += len(batch)
                else:
                    s = imu.read()
                    ticks.append(np.array([round(s.t * 1e4)]))
                    counters.append(np.array([s.counter]))
                    n += 1
            wall, proc_cpu = time.monotonic() - wall0, time.process_time() - proc0
            stats = imu.stats
            events = imu.take_events()
    finally:
        emulator.stdin.close()
        emulator.wait(timeout=10)
    ticks, counters = np.concatenate(ticks), np.concatenate(counters)
    return {"samples": n, "wall_s": wall, "rate": n / wall, "cpu": proc_cpu / wall, "lost": stats.lost_samples,
            "counter_steps_ok": bool(np.all(np.diff(counters) % 65536 == 1)),
            "times_exact": bool(np.all(np.diff(ticks) == 10_000 // rate_hz)), "found_baud": found,
            "baud": switched, "checksum_errors": stats.checksum_errors, "time_repaired": stats.time_repaired,
            "baud_events": [e["event"] for e in events if e["event"].startswith("imu_baudrate")]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fuzz-bytes", type=int, default=1_000_000)
    ap.add_argument("--live-s", type=float, default=10.0)
    ap.add_argument("--live-read", choices=["batch", "single", "both"], default="both",
                    help="live part: read_batch() (the recorder's path), read() one sample at a time, or both")
    ap.add_argument("--only", choices=["parser", "fuzz", "live"], action="append",
                    help="run only these parts (repeatable; default all)")
    args = ap.parse_args()
    parts = set(args.only or ["parser", "fuzz", "live"])

    if "parser" in parts:
        print(f"1. Frames/s, one core (best of {args.repeats}), {args.frames} MTData2 frames of 61 bytes "
              f"(target: the whole stream path >= 1 000 000)")
        print(f"   {'path':<56} {'chunk':>6} {'frames/s':>12}")
        for name, size, rate in parser_table(args.frames, args.repeats):
            print(f"   {name:<56} {size // 1024:>4} KiB {rate:>12,.0f}")

    if "fuzz" in parts:
        print(f"\n2. Fuzz, {args.fuzz_bytes:,} bytes of valid, random, bit-flipped and truncated frames in random chunks")
        print(f"   {'parser':<34} {'bytes':>9} {'inserted':>8} {'recovered':>9} {'shadowed':>8} {'corrupt':>7}"
              f" {'cs err':>7} {'failures':>8} {'time s':>7}")
        for name, r, dt in fuzz_table(args.fuzz_bytes):
            print(f"   {name:<34} {r.bytes_in:>9,} {r.frames_inserted:>8} {r.frames_recovered:>9} {r.shadowed:>8}"
                  f" {r.corrupted_inserted:>7} {r.checksum_errors:>7} {len(r.failures):>8} {dt:>7.2f}")
            for f in r.failures[:5]:
                print(f"      FAILURE: {f}")

    if "live" in parts:
        print(f"\n3. Live: emulated MTi (own process, shipped at 115200 baud) on a pty, real clock, 2000 Hz, "
              f"{args.live_s:g} s")
        print(f"   {'read path':<12} {'baud found -> used':>20} {'samples':>9} {'rate Hz':>9} {'lost':>5} "
              f"{'counters':>9} {'times':>6} {'cs err':>6} {'CPU % of a core':>16}")
        for use_batches in {"batch": (True,), "single": (False,), "both": (True, False)}[args.live_read]:
            r = live(args.live_s, use_batches=use_batches)
            print(f"   {'read_batch' if use_batches else 'read':<12} {r['found_baud']:>9} -> {r['baud']:>7} "
                  f"{r['samples']:>9} {r['rate']:>9.1f} {r['lost']:>5} {'in seq' if r['counter_steps_ok'] else 'GAPS':>9}"
                  f" {'exact' if r['times_exact'] else 'OFF':>6} {r['checksum_errors']:>6} {100 * r['cpu']:>16.2f}")


if __name__ == "__main__":
    main()

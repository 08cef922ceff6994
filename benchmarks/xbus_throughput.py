"""Xbus parser throughput, the 10^6-byte fuzz run, and the CPU share of a live 2 kHz acquisition.

    /work/venv/bin/python benchmarks/xbus_throughput.py [--frames 200000] [--fuzz-bytes 1000000] [--live-s 10]

1. Parser frames/s on one core (process CPU time): the MTData2 frames the serial driver asks for (PacketCounter,
   SampleTimeFine, Acceleration, RateOfTurn, Temperature, StatusWord; f32; 61 bytes), fed in 4 KiB chunks.
   Rows: framing only (XbusParser as the driver uses it: BID filter + MTData2 tiling check, and unfiltered),
   framing + MTData2 decoding (Mtdata2Decoder), and the driver's whole path to ImuSample.
2. Fuzz: tests/test_xbus_fuzz.run_fuzz on >= 10^6 random and corrupted bytes, both parser settings.
3. Live: the emulated MTi on a pty at 2000 Hz on the real clock (2 Mbaud), XsensSerialImu reading in this
   thread; CPU share = this thread's CPU time / wall time (and the whole process, emulator thread included).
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


def parser_table(n: int) -> list[tuple[str, float]]:
    stream = driver_frames(n)
    chunks = [stream[i : i + 4096] for i in range(0, len(stream), 4096)]
    rows = []

    def framing(parser):
        return sum(len(parser.feed(c)) for c in chunks)

    for name, parser in (("framing (driver: BID filter + tiling check)", xbus.XbusParser({0xFF}, True)),
                         ("framing (no filters)", xbus.XbusParser())):
        dt, count = _timed(lambda: framing(parser))
        assert count == n
        rows.append((name, n / dt))

    def framing_and_decoding():
        parser, decode = xbus.XbusParser({0xFF}, True), xbus.Mtdata2Decoder()
        return sum(1 for c in chunks for m in parser.feed(c) if decode(m.data))

    dt, count = _timed(framing_and_decoding)
    rows.append(("framing + MTData2 decoding (cached layout)", n / dt))

    def framing_and_general_decoding():
        parser = xbus.XbusParser({0xFF}, True)
        return sum(1 for c in chunks for m in parser.feed(c) if xbus.decode_mtdata2(m.data))

    dt, count = _timed(framing_and_general_decoding)
    rows.append(("framing + MTData2 decoding (general path)", n / dt))

    from drivers.xsens_serial import XsensSerialImu

    imu = XsensSerialImu("unused")
    imu._parser, imu._decode = xbus.XbusParser({0xFF}, True), xbus.Mtdata2Decoder()

    def driver_path():
        queue, deliver, count = imu._queue, imu._deliver, 0
        for c in chunks:
            for m in imu._parser.feed(c):
                imu._on_message(m)
            while queue:
                deliver(queue.popleft())
                count += 1
        return count

    dt, count = _timed(driver_path)
    assert count == n and imu.stats.lost_samples == 0
    rows.append(("driver path to ImuSample (gaps, unwrap, stats)", n / dt))
    return rows


def fuzz_table(n_bytes: int) -> list[tuple]:
    from test_xbus_fuzz import run_fuzz

    rows = []
    for name, bids, check in (("no filters", None, False), ("BID 0xFF + tiling check (driver)", {0xFF}, True)):
        t0 = time.perf_counter()
        res = run_fuzz(n_bytes, seed=2026, bids=bids, check_mtdata2=check)
        rows.append((name, res, time.perf_counter() - t0))
    return rows


def live(seconds: float, rate_hz: int = 2000) -> dict:
    from drivers.xsens_serial import XsensSerialImu
    from sim.xsens_device import XsensSerialEmulator

    class Clock:
        def now(self):
            return time.monotonic()

        def sleep(self, s):
            time.sleep(s)

    rng = np.random.default_rng(1)

    def source(t):
        n = len(t)
        return (rng.normal([0, 0, 9.81], 1e-3, (n, 3)), rng.normal(0, 1e-3, (n, 3)), np.full(n, 25.0))

    emu = XsensSerialEmulator(source, Clock(), baudrate=2_000_000)
    emu.start()
    try:
        with XsensSerialImu(emu.path, baudrate=2_000_000, clock=Clock()) as imu:
            imu.configure(rate_hz)
            imu.start()
            imu.read()
            wall0, thread0, proc0 = time.monotonic(), time.thread_time(), time.process_time()
            n = 0
            while time.monotonic() - wall0 < seconds:
                imu.read()
                n += 1
            wall, thread_cpu, proc_cpu = (time.monotonic() - wall0, time.thread_time() - thread0,
                                          time.process_time() - proc0)
            stats = imu.stats
    finally:
        emu.close()
    return {"samples": n, "wall_s": wall, "rate": n / wall, "driver_cpu": thread_cpu / wall,
            "process_cpu": proc_cpu / wall, "lost": stats.lost_samples, "checksum_errors": stats.checksum_errors}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--fuzz-bytes", type=int, default=1_000_000)
    ap.add_argument("--live-s", type=float, default=10.0)
    args = ap.parse_args()

    print(f"1. Parser throughput, one core, {args.frames} MTData2 frames of 61 bytes (target >= 200 000 frames/s)")
    print(f"   {'path':<50} {'frames/s':>12}")
    for name, rate in parser_table(args.frames):
        print(f"   {name:<50} {rate:>12,.0f}")

    print(f"\n2. Fuzz, {args.fuzz_bytes:,} bytes of valid, random, bit-flipped and truncated frames in random chunks")
    print(f"   {'parser':<34} {'bytes':>9} {'inserted':>8} {'recovered':>9} {'shadowed':>8} {'corrupt':>7}"
          f" {'cs err':>7} {'failures':>8} {'time s':>7}")
    for name, r, dt in fuzz_table(args.fuzz_bytes):
        print(f"   {name:<34} {r.bytes_in:>9,} {r.frames_inserted:>8} {r.frames_recovered:>9} {r.shadowed:>8}"
              f" {r.corrupted_inserted:>7} {r.checksum_errors:>7} {len(r.failures):>8} {dt:>7.2f}")
        for f in r.failures[:5]:
            print(f"      FAILURE: {f}")

    print(f"\n3. Live acquisition: emulated MTi at 2000 Hz on a pty, real clock, {args.live_s:g} s")
    r = live(args.live_s)
    print(f"   samples {r['samples']} in {r['wall_s']:.2f} s ({r['rate']:.1f} Hz), lost {r['lost']}, checksum errors "
          f"{r['checksum_errors']}")
    print(f"   CPU share: driver thread {100 * r['driver_cpu']:.1f} % of one core; whole process (with the "
          f"emulator thread) {100 * r['process_cpu']:.1f} %")


if __name__ == "__main__":
    main()

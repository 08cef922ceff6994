"""The serial driver's stream path (drivers.xbus_stream through XsensSerialImu.read_batch): the same samples as
read(), corrupted streams, and the must-show figure in short: 2 kHz over a pty from an emulator in its own
process, after the driver switched the baud rate itself, zero samples lost, exact times, at most 2 % of a core
(benchmarks/xbus_throughput.py runs the same path for 10 minutes)."""

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchctl.clock import VirtualClock
from drivers.xsens_serial import XsensSerialImu
from sim.xsens_device import XsensSerialEmulator
from test_xsens_serial import F32_REL, smooth_source

ROOT = Path(__file__).resolve().parents[1]


def test_read_batch_and_read_give_one_stream_of_samples():
    clock = VirtualClock(speed=50)
    emu = XsensSerialEmulator(smooth_source, clock, baudrate=2_000_000)
    emu.start()
    try:
        with XsensSerialImu(emu.path, clock=clock, timeout_s=5.0, min_wall_timeout_s=1.0) as imu:
            imu.configure(1000)
            imu.start()
            got = []
            while len(got) < 8000:
                got += [imu.read() for _ in range(7)]
                got += imu.read_batch().samples()
            stats = imu.stats
    finally:
        emu.close()
    t = np.array([s.t for s in got])
    ticks = np.rint(t * 1e4).astype(np.int64)
    assert np.all(np.diff(ticks) == 10) and np.array_equal(t, ticks / 1e4)
    assert np.all(np.diff([s.counter for s in got]) % 65536 == 1) and stats.lost_samples == 0
    assert stats.samples == len(got)
    accel, gyro, temp = smooth_source(t)
    np.testing.assert_allclose([s.accel for s in got], accel, rtol=F32_REL, atol=1e-7)
    np.testing.assert_allclose([s.gyro for s in got], gyro, rtol=F32_REL, atol=1e-7)
    np.testing.assert_allclose([s.temperature for s in got], temp, rtol=F32_REL)


def test_batches_through_corruption_garbage_and_checksum_valid_errors():
    clock = VirtualClock(speed=50)
    emu = XsensSerialEmulator(smooth_source, clock, baudrate=2_000_000, corrupt_valid_every=500)
    emu.start()
    try:
        with XsensSerialImu(emu.path, clock=clock, timeout_s=5.0, min_wall_timeout_s=1.0) as imu:
            imu.configure(400)
            emu.corrupt_samples({100, 101, 2000, 5555})
            imu.start()
            emu.inject_garbage(bytes([0xFA, 0xFF, 0x36, 0x3C]) + bytes(range(70)))
            batches = []
            while sum(map(len, batches)) < 8000:
                batches.append(imu.read_batch())
            stats = imu.stats
    finally:
        emu.close()
    counter = np.concatenate([b.counter for b in batches])
    ticks = np.rint(np.concatenate([b.t for b in batches]) * 1e4).astype(np.int64)
    lost = set(range(counter[0], counter[-1] + 1)) - set(counter.tolist())
    assert lost == set(emu.corrupted_counters)  # the frames the checksum caught, nothing else
    assert np.all((np.diff(ticks) - 25 * (np.diff(counter) % 65536)) == 0)  # every time on its counter's tick
    assert stats.time_repaired >= 15 and stats.lost_samples == len(lost) and stats.checksum_errors >= 4


def test_2_khz_from_an_emulator_process_after_switching_the_baud_rate_under_2_percent_of_a_core():
    emulator = subprocess.Popen([sys.executable, "-m", "sim.serve_xsens", "--baudrate", "115200"], cwd=ROOT,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        port = emulator.stdout.readline().strip()
        with XsensSerialImu(port, timeout_s=2.0, min_wall_timeout_s=2.0) as imu:
            assert imu.baudrate == 115200
            imu.configure(2000)
            assert imu.baudrate == 2_000_000
            imu.start()
            batches = [imu.read_batch()]
            first, wall0, cpu0 = len(batches[0]), time.monotonic(), time.process_time()
            # 5 s of stream (10 000 samples); a loaded host may deliver them later (the deadline is generous)
            while sum(map(len, batches)) - first < 10_000 and time.monotonic() - wall0 < 60.0:
                batches.append(imu.read_batch())
            cpu_s, n = time.process_time() - cpu0, sum(map(len, batches)) - first
            cpu_share = cpu_s / (n / 2000)  # CPU seconds per second of 2 kHz stream
            stats = imu.stats
    finally:
        emulator.stdin.close()
        emulator.wait(timeout=10)
    counter = np.concatenate([b.counter for b in batches])
    ticks = np.rint(np.concatenate([b.t for b in batches]) * 1e4).astype(np.int64)
    assert n >= 10_000 and stats.lost_samples == 0 and stats.checksum_errors == 0
    assert np.all(np.diff(counter) % 65536 == 1) and np.all(np.diff(ticks) == 5)
    assert cpu_share <= 0.02, f"{100 * cpu_share:.2f} % of a core"

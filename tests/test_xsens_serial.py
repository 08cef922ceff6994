"""XsensSerialImu against the emulated MTi on a pty (protocols.md 1 and 9.1), on a fast virtual clock."""

import os
import pty
import time
import tty

import numpy as np
import pytest
import serial

from benchctl.clock import VirtualClock
from drivers import load_imu_driver, xbus
from drivers.base import DeviceError, Disconnected, DriverError, DriverTimeout
from drivers.xsens_serial import PortBusy, XsensSerialImu
from sim.physics import World
from sim.xsens_device import XsensSerialEmulator, serial_emulator_on_tempdir

BAUD = 2_000_000  # enough for 2 kHz of 61-byte frames
F32_REL = 2.0**-23


def smooth_source(t):
    """A deterministic source with every axis different and changing (m/s^2, rad/s, deg C)."""
    t = np.asarray(t, float)
    accel = np.column_stack([np.sin(t), np.cos(2 * t), 9.81 + 0.1 * np.sin(3 * t)])
    gyro = np.column_stack([0.5 * np.sin(0.7 * t), -0.2 + 0.01 * t, 0.3 * np.cos(t)])
    return accel, gyro, 25.0 + 0.01 * t


@pytest.fixture
def clock():
    return VirtualClock(speed=50)


@pytest.fixture
def emulator(clock):
    emu = XsensSerialEmulator(smooth_source, clock, baudrate=BAUD)
    emu.start()
    yield emu
    emu.close()


def open_imu(emu, clock, **kw):
    """The driver on the emulator's port. Waits are generous (5 s of clock time, 1 s of wall time at least):
    on a loaded test machine the emulator's thread can be off the CPU for a good part of a second."""
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("min_wall_timeout_s", 1.0)
    imu = XsensSerialImu(emu.path, baudrate=kw.pop("baudrate", BAUD), clock=clock, **kw)
    imu.open()
    return imu


def record(imu, n):
    return [imu.read() for _ in range(n)]


def test_registry_name_loads_this_driver():
    assert load_imu_driver("xsens-serial") is XsensSerialImu


def test_device_info_and_streamed_data_skipped_at_open(emulator, clock):
    with open_imu(emulator, clock) as imu:
        # the emulator powers up measuring (as a real MTi without WakeUpAck): frames came before the ack
        assert emulator.frames_sent > 0 and emulator.commands_seen[0] == xbus.Mid.GOTO_CONFIG
        info = imu.device_info()
        assert (info.serial, info.model, info.firmware) == ("03700001", "MTi-630-SIM", "1.12.0")


def test_60_s_at_400_hz_zero_lost_and_exact_times(emulator, clock):
    with open_imu(emulator, clock) as imu:
        imu.configure(400)
        imu.start()
        samples = record(imu, 400 * 60)
        imu.stop()
    ticks = np.array([round(s.t * 1e4) for s in samples])
    t = np.array([s.t for s in samples])
    assert np.all(np.diff(ticks) == 25)  # 2.5 ms, every sample, no gap
    assert np.array_equal(t, ticks / 1e4)  # stamped exactly on the 10 kHz sample grid
    counters = np.array([s.counter for s in samples])
    assert np.all(np.diff(counters) % 65536 == 1)
    assert imu.stats.lost_samples == 0 and imu.stats.gaps == 0 and imu.stats.checksum_errors == 0
    # values are the source at exactly those times, to float32 rounding
    accel, gyro, temp = smooth_source(t)
    np.testing.assert_allclose([s.accel for s in samples], accel, rtol=F32_REL, atol=1e-7)
    np.testing.assert_allclose([s.gyro for s in samples], gyro, rtol=F32_REL, atol=1e-7)
    np.testing.assert_allclose([s.temperature for s in samples], temp, rtol=F32_REL)
    assert all(s.status & xbus.Status.SELF_TEST_OK and not xbus.is_clipped(s.status) for s in samples)


def test_injected_corruption_loses_exactly_the_corrupted_frames(emulator, clock):
    corrupt = {10, 11, 500, 4321, 9000}
    with open_imu(emulator, clock) as imu:
        imu.configure(400)
        # asked in Config: sample indices of the measurement period that GoToMeasurement starts
        emulator.corrupt_samples(corrupt)
        emulator.drop_samples({700})
        imu.start()
        emulator.inject_garbage(bytes([0xFA, 0xFF, 0x36, 0x10]) + bytes(range(40)))
        samples = record(imu, 10_000 - len(corrupt) - 1)
    counters = [s.counter for s in samples]
    first = counters[0]
    seen = set(counters)
    missing = {c for c in range(first, counters[-1] + 1) if c not in seen}
    assert missing == set(emulator.corrupted_counters) | set(emulator.dropped_counters)
    assert len(emulator.corrupted_counters) == len(corrupt) and len(emulator.dropped_counters) == 1
    assert emulator.next_sample_index >= 10_000
    assert imu.stats.checksum_errors >= len(corrupt)  # the garbage may add candidate failures of its own
    assert imu.stats.lost_samples == len(corrupt) + 1 and imu.stats.gaps == 5  # 10-11 adjacent: one gap
    ticks = np.array([round(s.t * 1e4) for s in samples])
    assert set(np.diff(ticks)) <= {25, 50, 75}


@pytest.mark.parametrize("precision", ["f32", "fp1220", "fp1632", "f64"])
def test_every_number_format_end_to_end(emulator, clock, precision):
    with open_imu(emulator, clock, precision=precision) as imu:
        imu.configure(100)
        imu.start()
        samples = record(imu, 200)
    t = np.array([s.t for s in samples])
    accel, gyro, _ = smooth_source(t)
    tol = {"f32": 1e-6 * 10, "fp1220": 2.0**-21, "fp1632": 2.0**-33, "f64": 1e-15}[precision]
    np.testing.assert_allclose([s.accel for s in samples], accel, rtol=0, atol=tol)
    np.testing.assert_allclose([s.gyro for s in samples], gyro, rtol=0, atol=tol)


def test_sample_time_fine_wraps_without_a_jump(clock):
    emu = XsensSerialEmulator(smooth_source, clock, baudrate=BAUD)
    emu.start()
    try:
        with open_imu(emu, clock) as imu:
            imu.configure(1000)
            # SampleTimeFine wraps 2 s of clock time after this (samples from GoToMeasurement on all arrive)
            emu.sample_time_offset_ticks = 2**32 - round(clock.now() * 1e4) - 20_000
            imu.start()
            samples = record(imu, 5000)
    finally:
        emu.close()
    ticks = np.array([round(s.t * 1e4) for s in samples])
    assert np.all(np.diff(ticks) == 10) and ticks[0] < 2**32 < ticks[-1]


def test_world_source_values_are_the_truth_at_the_sample_times(clock):
    """Fed by sim.physics.World.imu_raw (noise off, so a second world gives the same truth at any times)."""
    feed, truth = World.default(seed=3, sigma_f=0.0, sigma_w=0.0), World.default(seed=3, sigma_f=0.0, sigma_w=0.0)
    emu = XsensSerialEmulator(feed.imu_raw, clock, baudrate=BAUD)
    emu.start()
    try:
        with open_imu(emu, clock) as imu:
            imu.configure(200)
            imu.start()
            samples = record(imu, 400)
    finally:
        emu.close()
    t = np.array([s.t for s in samples])
    accel, gyro, _ = truth.imu_raw(t)
    np.testing.assert_allclose([s.accel for s in samples], accel, rtol=F32_REL, atol=1e-6)
    np.testing.assert_allclose([s.gyro for s in samples], gyro, rtol=F32_REL, atol=1e-9)


def test_clipping_flags_are_kept_per_sample(emulator, clock):
    emulator.set_ranges(accel_m_s2=9.9)  # z reads 9.81 + 0.1 sin(3t): clips on the peaks
    with open_imu(emulator, clock) as imu:
        imu.configure(100)
        imu.start()
        samples = record(imu, 300)
    clipped = [s for s in samples if xbus.is_clipped(s.status)]
    assert 0 < len(clipped) < len(samples) and imu.stats.clipped_samples == len(clipped)
    for s in clipped:
        assert s.status & xbus.Status.CLIP_ACC_Z and not s.status & xbus.Status.CLIP_ACC_X
        assert s.accel[2] == pytest.approx(9.9, rel=F32_REL)
    assert max(s.accel[2] for s in samples) == pytest.approx(9.9, rel=F32_REL)


def test_stall_raises_timeout_within_the_bound(emulator, clock):
    with open_imu(emulator, clock, timeout_s=1.0, min_wall_timeout_s=0.25) as imu:
        imu.configure(100)
        imu.start()
        record(imu, 50)
        emulator.stall()
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match="no IMU sample within"):
            while True:
                imu.read()
        assert time.monotonic() - t0 < 3.0


def test_disconnect_raises_and_a_returning_port_reopens(clock):
    emu = serial_emulator_on_tempdir(smooth_source, clock, baudrate=BAUD)
    path = emu.start()
    try:
        imu = open_imu(emu, clock)
        imu.configure(100)
        imu.start()
        record(imu, 20)
        emu.disconnect()
        t0 = time.monotonic()
        with pytest.raises(Disconnected, match=path):
            while True:
                imu.read()
        assert time.monotonic() - t0 < 2.0
        imu.close()
        with pytest.raises(Disconnected, match="cannot open"):
            imu.open()  # unplugged: the by-id style link is gone
        emu.reconnect()
        imu.open()
        imu.configure(100)
        imu.start()
        assert len(record(imu, 20)) == 20 and imu.stats.lost_samples == 0
        imu.close()
        imu.close()  # safe twice
    finally:
        emu.close()


def test_missing_port_fails_at_once():
    imu = XsensSerialImu("/dev/does-not-exist-ttyUSB9")
    t0 = time.monotonic()
    with pytest.raises(Disconnected, match="/dev/does-not-exist-ttyUSB9"):
        imu.open()
    assert time.monotonic() - t0 < 1.0


def test_silent_port_times_out_with_a_diagnosis():
    master, slave = pty.openpty()
    tty.setraw(slave)
    try:
        imu = XsensSerialImu(os.ttyname(slave), timeout_s=0.2, config_attempts=2)
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match="no bytes at all"):
            imu.open()
        assert time.monotonic() - t0 < 1.5
    finally:
        os.close(master)
        os.close(slave)


def test_wrong_baud_rate_is_named(clock):
    emu = XsensSerialEmulator(smooth_source, clock, baudrate=115200)
    emu.start()
    try:
        imu = XsensSerialImu(emu.path, baudrate=921600, clock=clock, timeout_s=0.5, config_attempts=2)
        with pytest.raises(DriverTimeout, match="wrong baud rate"):
            imu.open()
        with XsensSerialImu(emu.path, baudrate=115200, clock=clock) as imu:  # the right one works
            assert imu.device_info().serial == "03700001"
    finally:
        emu.close()


def test_port_is_opened_exclusively(emulator, clock):
    with open_imu(emulator, clock):
        with pytest.raises(PortBusy, match="in use"):
            XsensSerialImu(emulator.path, baudrate=BAUD, clock=clock).open()


def test_device_refusal_and_bandwidth_are_clear_errors(emulator, clock):
    with open_imu(emulator, clock) as imu:
        with pytest.raises(DeviceError, match="InvalidPeriod"):
            imu.configure(300)  # not a divisor of the 10 kHz sample clock
        with pytest.raises(ValueError, match="whole number of Hz"):
            imu.configure(2500)

    slow = XsensSerialEmulator(smooth_source, clock, baudrate=115200)
    slow.start()
    try:
        with open_imu(slow, clock, baudrate=115200, switch_baudrate=False) as imu:
            with pytest.raises(DriverError, match="needs 244000 baud"):
                imu.configure(400)
    finally:
        slow.close()


def test_read_before_open_is_an_error():
    with pytest.raises(DriverError, match="not open"):
        XsensSerialImu("/dev/null").read()


def test_restart_after_stop_continues_the_time_line(emulator, clock):
    with open_imu(emulator, clock) as imu:
        imu.configure(200)
        imu.start()
        first = record(imu, 100)
        imu.stop()
        imu.start()
        second = record(imu, 100)
    assert second[0].t > first[-1].t
    assert imu.stats.lost_samples == 0 and np.all(np.diff([s.t for s in second]) > 0)


def test_device_that_streams_but_never_answers_fails_in_bounded_time():
    """The wait for GoToConfig's ack restarts while MTData2 keeps coming (a backlog ahead of the reply), but only
    up to a limit: a device that streams and ignores the host is still an error, not a hang."""
    import threading

    master, slave = pty.openpty()
    tty.setraw(slave)
    stop = threading.Event()
    frame = xbus.build_message(xbus.Mid.MT_DATA2, xbus.encode_mtdata2([(xbus.Xdi.PACKET_COUNTER, 1)]))

    def stream():
        while not stop.is_set():
            try:
                os.write(master, frame * 4)
            except OSError:
                pass
            time.sleep(0.002)

    feeder = threading.Thread(target=stream, daemon=True)
    feeder.start()
    try:
        imu = XsensSerialImu(os.ttyname(slave), timeout_s=0.05, config_attempts=2, min_wall_timeout_s=0.05)
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match="no GoToConfig acknowledgement"):
            imu.open()
        elapsed = time.monotonic() - t0
        assert 0.1 < elapsed < 2 * 20 * 0.05 + 1.0  # restarted (more than 2 x 0.05 s), and bounded
    finally:
        stop.set()
        feeder.join()
        os.close(master)
        os.close(slave)


def test_loop_url_opens_and_the_echo_is_named():
    """serial_for_url handles URLs: loop:// opens like a port, and a port that only echoes is told apart."""
    imu = XsensSerialImu("loop://", timeout_s=0.1, config_attempts=2, min_wall_timeout_s=0.1)
    with pytest.raises(DriverTimeout, match="only echoes"):
        imu.open()


def test_socket_url_reaches_the_emulator_through_a_tcp_bridge(emulator, clock):
    """socket://127.0.0.1:PORT (a serial-to-Ethernet converter): a relay between a TCP socket and the pty."""
    import socket
    import threading

    server = socket.create_server(("127.0.0.1", 0))
    host_port = server.getsockname()[1]
    stop = threading.Event()

    def relay():
        conn, _ = server.accept()
        conn.settimeout(0.01)
        with serial.Serial(emulator.path, BAUD, timeout=0.005) as tty_side, conn:
            while not stop.is_set():
                try:
                    data = conn.recv(65536)
                    if not data:
                        return
                    tty_side.write(data)
                except socket.timeout:
                    pass
                data = tty_side.read(tty_side.in_waiting or 1)
                if data:
                    conn.sendall(data)

    bridge = threading.Thread(target=relay, daemon=True)
    bridge.start()
    try:
        with XsensSerialImu(f"socket://127.0.0.1:{host_port}", baudrate=BAUD, clock=clock, timeout_s=5.0,
                            min_wall_timeout_s=1.0) as imu:
            assert imu.device_info().serial == "03700001"
            imu.configure(200)
            imu.start()
            samples = record(imu, 400)
        assert np.all(np.diff([round(s.t * 1e4) for s in samples]) == 50) and imu.stats.lost_samples == 0
    finally:
        stop.set()
        bridge.join(timeout=2)
        server.close()

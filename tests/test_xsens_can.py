"""XsensCanImu: the shipped DBC against protocols.md section 2, and the driver against the emulated MTi on a
python-can ``virtual`` bus and through python-can ``slcan`` over a pty (sim/slcan_adapter.py)."""

import itertools
import struct
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchctl.clock import VirtualClock
from drivers import load_imu_driver, xbus
from drivers.base import DriverTimeout, ProtocolError
from drivers.xsens_can import STATUS_BITS, XsensCanImu, load_dbc, status_word
from sim.xsens_device import XsensCanEmulator

_channels = itertools.count()


def smooth_source(t):
    t = np.asarray(t, float)
    accel = np.column_stack([np.sin(t), np.cos(2 * t), 9.81 + 0.1 * np.sin(3 * t)])
    gyro = np.column_stack([0.5 * np.sin(0.7 * t), -0.2 + 0.01 * t, 0.3 * np.cos(t)])
    return accel, gyro, 25.0 + 0.01 * t


DB = load_dbc()


# ----------------------------------------------------------------------------------------------- DBC
def test_dbc_golden_vectors():
    assert len(DB.messages) == 26
    assert DB.decode_message(0x032, bytes.fromhex("0200fc000001")) == {"gyrX": 1.0, "gyrY": -2.0,
                                                                        "gyrZ": 0.001953125}
    assert DB.encode_message(0x034, {"accX": 0.0, "accY": 0.0, "accZ": 9.81}) == bytes.fromhex("0000000009cf")
    assert DB.encode_message(0x051, {"Temperature": -5.5}) == bytes.fromhex("fa80")
    flags = DB.decode_message(0x011, bytes.fromhex("00000101"), decode_choices=False)
    assert {k for k, v in flags.items() if v} == {"SelfTestOk", "ClipAccX"}
    assert status_word(flags) == int(xbus.Status.SELF_TEST_OK | xbus.Status.CLIP_ACC_X)


def test_dbc_ids_and_scales_follow_the_table():
    expect = {0x001: "Error", 0x005: "SampleTime", 0x006: "GroupCounter", 0x011: "StatusWord",
              0x032: "RateOfTurn", 0x034: "Acceleration", 0x051: "Temperature", 0x061: "RateOfTurnHR",
              0x062: "AccelerationHR", 0x021: "Quaternion", 0x031: "DeltaV", 0x033: "DeltaQ"}
    for frame_id, name in expect.items():
        assert DB.get_message_by_frame_id(frame_id).name == name
    for name, scale in (("Acceleration", 2**-8), ("RateOfTurn", 2**-9), ("Temperature", 2**-8),
                        ("AccelerationHR", 2**-8), ("RateOfTurnHR", 2**-9)):
        for sig in DB.get_message_by_name(name).signals:
            assert (sig.byte_order, sig.is_signed, sig.length, sig.scale) == ("big_endian", True, 16, scale)
    # full int16 range, so a clipped +-128 m/s^2 still encodes
    assert DB.encode_message("Acceleration", {"accX": 127.99, "accY": -128, "accZ": 0}, strict=True)


@settings(deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_status_word_bits_round_trip_through_the_dbc(word):
    known = sum(((1 << w) - 1) << b for b, w in STATUS_BITS.values())
    decoded = DB.decode_message(0x011, struct.pack(">I", word), decode_choices=False)
    assert status_word(decoded) == word & known


def test_registry_name_loads_this_driver():
    assert load_imu_driver("xsens-can") is XsensCanImu


# ----------------------------------------------------------------------------------------------- virtual bus
@pytest.fixture
def clock():
    return VirtualClock(speed=50)


@pytest.fixture
def bench(clock):
    """(emulator, driver) on a fresh virtual channel; the driver is open, the emulator not yet started."""
    channel = f"xsens-can-{next(_channels)}"
    dev_bus = can.Bus(interface="virtual", channel=channel)
    emu = XsensCanEmulator(smooth_source, clock, dev_bus, rate_hz=100)
    # generous waits: on a loaded machine the emulator's and the Notifier's threads can be off the CPU for long
    imu = XsensCanImu("virtual", channel, clock=clock, serial="SIM-0001", timeout_s=5.0, min_wall_timeout_s=3.0)
    imu.open()
    yield emu, imu
    imu.close()
    emu.close()
    dev_bus.shutdown()


def test_virtual_bus_20_s_zero_lost_exact_times(bench):
    emu, imu = bench
    emu.start()
    imu.configure(100)
    imu.start()
    samples = [imu.read() for _ in range(2000)]
    ticks = np.array([round(s.t * 1e4) for s in samples])
    t = np.array([s.t for s in samples])
    assert np.all(np.diff(ticks) == 100) and np.array_equal(t, ticks / 1e4)
    assert imu.stats.lost_samples == 0 and imu.incomplete_groups <= 1  # 1: joined the stream mid-group
    accel, gyro, temp = smooth_source(t)
    half_lsb_acc, half_lsb_gyr = 2.0**-9, 2.0**-10  # CAN quantisation: 2^-8 m/s^2, 2^-9 rad/s
    np.testing.assert_allclose([s.accel for s in samples], accel, rtol=0, atol=half_lsb_acc)
    np.testing.assert_allclose([s.gyro for s in samples], gyro, rtol=0, atol=half_lsb_gyr)
    np.testing.assert_allclose([s.temperature for s in samples], temp, rtol=0, atol=2.0**-9)
    assert imu.device_info().serial == "SIM-0001"


def test_dropped_groups_and_frames_are_counted(bench):
    emu, imu = bench
    emu.drop_samples({50, 51, 300})
    emu.drop_frames(0x034, {100})  # the Acceleration frame of one sample only
    imu.start()  # no rate given: nothing to check, so the driver listens before the device streams
    emu.start()
    samples = [imu.read() for _ in range(497)]
    assert samples[0].counter == 0 and samples[-1].counter == 500
    missing = set(range(501)) - {s.counter for s in samples}
    assert missing == {50, 51, 100, 300} and emu.dropped_counters == [50, 51, 300]
    assert imu.stats.lost_samples == 4 and imu.stats.gaps == 3 and imu.incomplete_groups == 1
    # the group that lost its Acceleration frame did not lend values to its neighbours
    t = np.array([s.t for s in samples])
    np.testing.assert_allclose([s.accel for s in samples], smooth_source(t)[0], atol=2.0**-9)


def test_clipping_flags_over_can(bench):
    emu, imu = bench
    emu.set_ranges(gyro_rad_s=0.4)  # gyro x = 0.5 sin(0.7 t) clips on the peaks
    emu.start()
    imu.configure(100)
    imu.start()
    samples = [imu.read() for _ in range(600)]
    clipped = [s for s in samples if s.status & xbus.Status.CLIP_GYR_X]
    assert clipped and imu.stats.clipped_samples == len(clipped) < len(samples)
    assert all(abs(s.gyro[0]) == pytest.approx(0.4, abs=2.0**-10) for s in clipped)


def test_rate_mismatch_is_reported_at_start(bench):
    emu, imu = bench
    emu.start()
    imu.configure(200)
    with pytest.raises(ProtocolError, match="streams at 100 Hz, 200 Hz expected"):
        imu.start()


def test_stall_times_out_within_the_bound(bench):
    emu, imu = bench
    emu.start()
    imu.configure(100)
    imu.start()
    [imu.read() for _ in range(10)]
    emu.stall()
    imu.min_wall_timeout_s = 0.25  # the bound under test: 1 s of clock time, at least 0.25 s of wall time
    t0 = time.monotonic()
    with pytest.raises(DriverTimeout, match="no complete IMU sample"):
        while True:
            imu.read(timeout_s=1.0)
    assert time.monotonic() - t0 < 2.0


def test_sample_time_wraps_without_a_jump(bench, clock):
    emu, imu = bench
    imu.start()  # listening before the device streams: every group is seen
    emu.sample_time_offset_ticks = 2**32 - round(clock.now() * 1e4) - 30_000  # wraps 3 s of clock time from now
    emu.start()
    samples = [imu.read() for _ in range(600)]
    ticks = np.array([round(s.t * 1e4) for s in samples])
    assert np.all(np.diff(ticks) == 100) and ticks[0] < 2**32 < ticks[-1]


def test_joining_mid_group_never_mixes_samples(bench):
    """Frames already queued when the driver starts may begin in the middle of a group; those are dropped,
    not combined with the next group's SampleTime."""
    emu, imu = bench
    emu.start()
    time.sleep(0.05)
    imu.start()  # drains what was queued, possibly mid-group
    samples = [imu.read() for _ in range(300)]
    t = np.array([s.t for s in samples])
    np.testing.assert_allclose([s.accel for s in samples], smooth_source(t)[0], atol=2.0**-9)
    np.testing.assert_allclose([s.gyro for s in samples], smooth_source(t)[1], atol=2.0**-10)


# ----------------------------------------------------------------------------------------------- slcan on a pty
def test_slcan_over_a_pty():
    from sim.slcan_adapter import SlcanAdapter

    clock = VirtualClock(speed=10)  # SLCAN lines are parsed in Python on both sides: keep the frame rate modest
    channel = f"xsens-slcan-{next(_channels)}"
    dev_bus = can.Bus(interface="virtual", channel=channel)
    adapter_bus = can.Bus(interface="virtual", channel=channel)
    adapter = SlcanAdapter(adapter_bus).start()
    emu = XsensCanEmulator(smooth_source, clock, dev_bus, rate_hz=100)
    try:
        with XsensCanImu("slcan", adapter.port, bitrate=1_000_000, clock=clock, timeout_s=5.0,
                         min_wall_timeout_s=3.0, bus_kwargs={"sleep_after_open": 0}) as imu:
            emu.start()
            imu.configure(100)
            imu.start()
            samples = [imu.read() for _ in range(300)]
        assert adapter.bitrate == 1_000_000
        ticks = np.array([round(s.t * 1e4) for s in samples])
        steps = np.diff(ticks)
        assert np.all(steps % 100 == 0) and np.all(steps > 0)
        # an adapter whose host falls behind drops frames (so may a loaded test machine); each lost sample is
        # counted, and no sample is made of two groups
        assert imu.stats.lost_samples == np.sum(steps // 100 - 1)
        if adapter.dropped_to_host == 0:
            assert imu.stats.lost_samples == 0
        t = ticks / 1e4
        np.testing.assert_allclose([s.accel for s in samples], smooth_source(t)[0], atol=2.0**-9)
    finally:
        emu.close()
        adapter.close()
        adapter_bus.shutdown()
        dev_bus.shutdown()

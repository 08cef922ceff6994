"""The line-based serial IMU family (drivers/line_serial.py) against its emulated board on a pty
(sim/line_serial_device.py): configurable columns, scales, rates, commands, checksums; the time base checked."""

import math

import numpy as np
import pytest

from benchctl.clock import VirtualClock
from drivers.base import DriverTimeout
from drivers.line_serial import LineSerialImu, nmea_checksum
from sim.line_serial_device import LineSerialEmulator
from test_xsens_serial import smooth_source

G = 9.80665
# An evaluation board as many stream: $IMU,counter,t ms,accel mg,gyro mdps,temp; NMEA checksum; ODR commands
EVB = dict(columns=["counter", "t", "ax", "ay", "az", "gx", "gy", "gz", "temp"], prefix="$IMU,", checksum="nmea",
           accel_scale=G / 1000, gyro_scale=math.pi / 180 / 1000, time_scale=1e-3, counter_modulus=65536,
           rates=[50, 100, 200, 400], rate_command="ODR {rate:g}\n", start_command="START\n",
           stop_command="STOP\n", ack="OK")


@pytest.fixture
def clock():
    return VirtualClock(speed=20)


def board(clock, emulator_options=(), **settings):
    emu = LineSerialEmulator(smooth_source, clock, **settings, **dict(emulator_options))
    emu.start()
    imu = LineSerialImu(emu.path, clock=clock, timeout_s=5.0, min_wall_timeout_s=1.0, **settings)
    imu.open()
    return emu, imu


def read(imu, n):
    """At least n samples (whole batches: nothing read is left out)."""
    out = []
    while len(out) < n:
        out += imu.read_batch().samples()
    return out


def test_nmea_checksum_is_the_xor_between_dollar_and_star():
    assert nmea_checksum(b"VNRRG,01") == 0x72  # protocols.md 7.1 golden line $VNRRG,01*72


def test_evaluation_board_at_200_hz_exact_times_and_values(clock):
    emu, imu = board(clock, {"decimals": 3, "banner": "ACME EVB v1.2 ready"}, **EVB)
    try:
        imu.configure(200)
        imu.start()
        samples = read(imu, 1000)
        imu.stop()
    finally:
        imu.close()
        emu.close()
    assert emu.rate_hz == 200 and "ODR 200" in emu.commands_seen and "START" in emu.commands_seen
    t = np.array([s.t for s in samples])
    assert np.all(np.round(np.diff(t) * 1e6) == 5000)  # 5 ms board ticks, none lost
    assert np.all(np.diff([s.counter for s in samples]) % 65536 == 1) and imu.stats.lost_samples == 0
    # the values are the source at the board's times, to the 3 decimals of mg and mdps written
    t_world = t - t[0] + (samples[0].counter / 200.0) + emu._t0 - emu._t_power  # board clock -> stream start
    accel, gyro, temp = smooth_source(emu._t0 + np.array([s.counter for s in samples]) / 200.0)
    np.testing.assert_allclose([s.accel for s in samples], accel, atol=0.6e-3 * G / 1000)
    np.testing.assert_allclose([s.gyro for s in samples], gyro, atol=0.6e-3 * math.pi / 180 / 1000)
    np.testing.assert_allclose([s.temperature for s in samples], temp, atol=0.6e-3)
    assert np.allclose(t_world, t, atol=1e-3)


def test_whitespace_csv_without_counter_and_a_wrapping_millisecond_clock(clock):
    settings = dict(columns=["t", "ax", "ay", "az", "gx", "gy", "gz"], delimiter=None, time_scale=1e-3,
                    time_wrap=10_000, rates=[100])  # the ms clock wraps every 10 s
    emu, imu = board(clock, **settings)
    try:
        imu.configure(100)
        imu.start()
        samples = read(imu, 2500)[:2500]  # 25 s: two wraps
    finally:
        imu.close()
        emu.close()
    t = np.array([s.t for s in samples])
    assert np.all(np.round(np.diff(t) * 1e3) == 10) and t[-1] - t[0] == pytest.approx(24.99)


def test_counter_only_board_times_from_the_counter_and_gaps_counted(clock):
    settings = dict(columns=["counter", "ax", "ay", "az", "gx", "gy", "gz", "-"], counter_modulus=256, rates=[400])
    emu, imu = board(clock, **settings)
    try:
        imu.configure(400)
        imu.start()
        first = [imu.read() for _ in range(10)]
        emu.drop_samples(range(emu._k + 100, emu._k + 103))
        samples = first + read(imu, 1500)
    finally:
        imu.close()
        emu.close()
    ticks = np.round(np.array([s.t for s in samples]) * 400).astype(int)
    steps = np.diff(ticks)
    assert set(steps) == {1, 4} and list(steps).count(4) == 1  # 3 lost, the counter wraps at 256 unnoticed
    assert imu.stats.lost_samples == 3 and imu.stats.gaps == 1


def test_corrupted_board_times_are_repaired_from_the_counter(clock):
    emu, imu = board(clock, **EVB)
    try:
        imu.configure(100)
        emu.corrupt_time_every(199)
        imu.start()
        samples = read(imu, 2000)
        events = imu.take_events()
    finally:
        imu.close()
        emu.close()
    t = np.array([s.t for s in samples])
    assert np.all(np.round(np.diff(t) * 1e3) == 10) and imu.stats.lost_samples == 0
    assert imu.stats.time_repaired >= 9 and all(e["event"] == "imu_time_repaired" for e in events)


def test_an_output_rate_some_percent_off_is_the_board_clock_not_a_fault(clock):
    emu, imu = board(clock, {"odr_error": 0.03}, **EVB)  # the sensor runs 3 % fast against the board clock
    try:
        imu.configure(100)
        imu.start()
        samples = read(imu, 500)
    finally:
        imu.close()
        emu.close()
    dt = np.diff([s.t for s in samples])
    assert imu.stats.time_repaired == 0 and imu.stats.lost_samples == 0
    assert np.mean(dt) == pytest.approx(0.01 / 1.03, rel=2e-3)  # the board's times, not the nominal grid


def test_chatter_garbage_and_bad_checksums_are_skipped_and_counted(clock):
    emu, imu = board(clock, **EVB)
    try:
        imu.configure(100)
        imu.start()
        read(imu, 50)
        emu.inject_garbage(b"counter,t,ax,ay,az\r\n\x00\xff\xfa junk\r\n$IMU,1,2,3*00\r\n" + b"x" * 3000 + b"\r\n")
        samples = read(imu, 300)
    finally:
        imu.close()
        emu.close()
    assert imu.bad_lines >= 3 and imu.stats.checksum_errors >= 1 and imu.stats.discarded_bytes > 3000
    assert np.all(np.round(np.diff([s.t for s in samples]) * 1e3) == 10)


def test_settings_are_checked_and_named():
    with pytest.raises(ValueError, match="unknown \\['acc_x'\\]"):
        LineSerialImu("x", columns=["t", "acc_x", "ay", "az", "gx", "gy", "gz"])
    with pytest.raises(ValueError, match="need 't'"):
        LineSerialImu("x", columns=["ax", "ay", "az", "gx", "gy", "gz"])
    with pytest.raises(ValueError, match="checksum must be one of none, nmea"):
        LineSerialImu("x", checksum="crc")


def test_unknown_rate_and_a_silent_board(clock):
    emu, imu = board(clock, {"streaming": False}, **{**EVB, "ack": None, "start_command": None})
    try:
        with pytest.raises(ValueError, match="streams at 50, 100, 200, 400 Hz, not 300"):
            imu.configure(300)
        imu.configure(100)
        imu.start()
        imu.min_wall_timeout_s = 0.2
        with pytest.raises(DriverTimeout, match="no IMU sample within 0.5 s"):
            imu.read(timeout_s=0.5)
    finally:
        imu.close()
        emu.close()


def test_the_driver_class_gives_its_board_emulator(clock):
    emu = LineSerialImu.emulator(smooth_source, clock, **EVB)
    assert isinstance(emu, LineSerialEmulator) and emu.prefix == "$IMU," and emu.rate_command == "ODR {rate:g}\n"


def test_the_example_station_builds_the_line_serial_driver():
    from pathlib import Path

    from benchctl.station import build_station, load_station

    station = build_station(load_station(Path(__file__).resolve().parents[1] / "stations" / "line-serial-example.yaml"), {})
    try:
        imu = station.imu
        assert isinstance(imu, LineSerialImu) and imu.prefix == b"$IMU," and imu.rates == [50, 100, 200, 400]
        assert imu.device_info().serial == "EVB42-0007" and imu.accel_scale == pytest.approx(G / 1000)
    finally:
        station.close()

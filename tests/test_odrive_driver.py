"""ODriveCanTable against the emulated ODrive on a python-can virtual bus (one process)."""

import math
import time
import uuid

import can
import numpy as np
import pytest

from benchctl.clock import VirtualClock
from drivers.base import DriverTimeout, TableFault, TableLimits, table_safe_state
from drivers.odrive_can import ODriveCanTable
from sim.odrive_device import (ERR_CURRENT_LIMIT_VIOLATION, ERR_WATCHDOG_TIMER_EXPIRED, VEL_RAMP_RATE_ENDPOINT,
                               EmulatedODrive)

F32_REL = 2.0**-23  # f32 rounding of rev/s on the wire


class Rig:
    """An emulated drive and the driver on one fresh virtual channel; everything closed at the end."""

    def __init__(self, drive_kw=None, driver_kw=None):
        self.channel = uuid.uuid4().hex
        self.dev_bus = can.Bus(interface="virtual", channel=self.channel)
        self.sniffer = can.Bus(interface="virtual", channel=self.channel)
        self.drive = EmulatedODrive(self.dev_bus, **(drive_kw or {})).start()
        kw = dict(channel=self.channel, node=self.drive.node)
        kw.update(driver_kw or {})
        self.table = ODriveCanTable(**kw)

    def close(self):
        self.table.close()
        self.drive.close()
        self.dev_bus.shutdown()
        self.sniffer.shutdown()

    def wait_drive(self, predicate, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            snap = self.drive.snapshot()
            if predicate(snap):
                return snap
            time.sleep(0.005)
        raise AssertionError(f"{what} not within {timeout_s} s: {self.drive.snapshot()}")


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        r = Rig(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_connect_without_a_drive_names_the_bus():
    table = ODriveCanTable(channel=uuid.uuid4().hex, node=3, connect_timeout_s=0.2)
    try:
        with pytest.raises(DriverTimeout, match=r"node 3 on virtual:.*no heartbeat"):
            table.connect()
    finally:
        table.close()


def test_enable_sends_the_golden_sequence(rig):
    r = rig(drive_kw=dict(vel_ramp_rate_rev_s2=20.0))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(2 * math.pi, 20.0)  # 1 rev/s direct drive
    seen = []
    while (msg := r.sniffer.recv(0.0)) is not None:
        if not msg.is_remote_frame and msg.arbitration_id not in (0x001, 0x009):
            seen.append((msg.arbitration_id, bytes(msg.data)))
    ids = [i for i, _ in seen]
    first = {i: d for i, d in reversed(seen)}
    assert ids.index(0x018) < ids.index(0x00B) < ids.index(0x007)
    assert first[0x018] == bytes.fromhex("00")
    assert first[0x00B] == bytes.fromhex("0200000002000000")
    assert first[0x007][:4] == bytes.fromhex("08000000")
    # the host ramp ends on exactly 1.0 rev/s, re-sent periodically
    r.wait_drive(lambda s: s.input_vel_rev_s == 1.0, 1.0, "1.0 rev/s setpoint")
    time.sleep(0.02)
    while r.sniffer.recv(0.0) is not None:  # drop the ramp
        pass
    time.sleep(0.2)
    feeds = [m for m in iter(lambda: r.sniffer.recv(0.0), None) if m.arbitration_id == 0x00D]
    assert len(feeds) >= 2 and all(bytes(m.data) == bytes.fromhex("0000803f00000000") for m in feeds)


@pytest.mark.parametrize("gear_ratio,rate", [(1.0, 2.0), (1.0, -0.5), (36.0, 1.5)])
def test_achieved_rate_matches_commanded_rate(rig, gear_ratio, rate):
    # the station's limits: the driver's default follows the firmware's vel_limit (2 turn/s at the motor)
    r = rig(drive_kw=dict(gear_ratio=gear_ratio, vel_ramp_rate_rev_s2=50.0 * gear_ratio),
            driver_kw=dict(gear_ratio=gear_ratio, limits=TableLimits(max_rate_rad_s=2.0)))
    r.table.connect()
    r.table.enable()
    accel = 8.0
    r.table.set_rate(rate, accel)
    time.sleep(abs(rate) / accel + 0.15)
    st = r.table.state()
    assert st.enabled and st.fault is None
    assert st.rate_rad_s == pytest.approx(rate, rel=4 * F32_REL)
    snap = r.drive.snapshot()
    assert snap.rate_rad_s == pytest.approx(rate, rel=4 * F32_REL)
    # angle feedback follows the shaft: table rad, not motor turns
    assert st.angle_rad == pytest.approx(r.drive.shaft.state(st.t)[0], abs=abs(rate) * 0.02 + 1e-6)
    r.table.stop()
    assert abs(r.table.state().rate_rad_s) <= r.table.rest_rate_rad_s
    r.table.disable()
    assert r.drive.snapshot().idle


def _max_abs_accel(shaft, t0, t1, n=4000):
    t = np.linspace(t0, t1, n)
    return float(np.max(np.abs(shaft.state(t)[2])))


def test_acceleration_limit_is_exact_when_the_drive_ramps(rig):
    endpoint = VEL_RAMP_RATE_ENDPOINT  # the emulated firmware's id of controller.config.vel_ramp_rate
    r = rig(drive_kw=dict(vel_ramp_rate_endpoint=endpoint, vel_ramp_rate_rev_s2=100.0),
            driver_kw=dict(vel_ramp_rate_endpoint=endpoint))
    r.table.connect()
    r.table.enable()
    t0 = r.drive.clock.now()
    r.table.set_rate(3.0, 6.0)
    time.sleep(0.6)
    r.table.stop(accel_rad_s2=12.0)
    t1 = r.drive.clock.now()
    assert _max_abs_accel(r.drive.shaft, t0, t1) <= 12.0 * (1 + 1e-6)
    # spin-up at 6 rad/s^2 (not the drive's default 100 rev/s^2)
    t_mid = np.linspace(t0, t0 + 0.45, 2000)
    assert np.max(np.abs(r.drive.shaft.state(t_mid)[2])) <= 6.0 * (1 + 1e-6)
    r.table.disable()


def test_host_ramp_keeps_the_mean_acceleration_to_the_limit(rig):
    cap_rev_s2 = 2.0  # the drive's own VEL_RAMP rate (12.6 rad/s^2) caps each host step
    r = rig(drive_kw=dict(vel_ramp_rate_rev_s2=cap_rev_s2))
    r.table.connect()
    r.table.enable()
    t0 = r.drive.clock.now()
    r.table.set_rate(2.0, 4.0)
    shaft = r.drive.shaft
    t_reach = r.wait_drive(lambda s: s.rate_rad_s >= 2.0 * (1 - 1e-6), 2.0, "2 rad/s").t
    # the ramp cannot be shorter than 2 rad/s / 4 rad/s^2, and no instant exceeds the drive's cap
    assert t_reach - t0 >= 0.5 - 1e-3
    assert _max_abs_accel(shaft, t0, t_reach) <= cap_rev_s2 * 2 * math.pi * (1 + 1e-6)
    # host steps add up to accel * elapsed time, none covers more than 2 feed periods p: over a window w the
    # mean acceleration is at most accel * (w + 2 p) / w
    p = r.table.feed_period_s
    w = 4 * p
    t = np.arange(t0, t_reach - w, 0.002)
    mean_accel = (shaft.state(t + w)[1] - shaft.state(t)[1]) / w
    assert np.max(np.abs(mean_accel)) <= 4.0 * (w + 2 * p) / w * (1 + 1e-6)


def test_watchdog_stops_the_drive_when_the_host_goes_silent(rig):
    r = rig(drive_kw=dict(watchdog_timeout_s=0.3, coast_decel_rad_s2=5.0, vel_ramp_rate_rev_s2=10.0))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait_drive(lambda s: s.rate_rad_s > 0.99, 1.0, "spinning")
    r.table.close()  # the host dies without a word: no stop, no idle, no more feeds
    snap = r.wait_drive(lambda s: s.idle, 1.0, "watchdog disarm")
    assert snap.axis_error & ERR_WATCHDOG_TIMER_EXPIRED
    assert 0.3 <= snap.silence_at_disarm_s <= 0.3 + 0.1  # not before its timeout, and promptly after
    r.wait_drive(lambda s: s.rate_rad_s == 0.0, 1.0 / 5.0 + 0.2, "coast to rest")


def test_axis_error_in_heartbeat_raises_table_fault_and_stops(rig):
    r = rig(drive_kw=dict(heartbeat_period_s=0.05, vel_ramp_rate_rev_s2=10.0))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait_drive(lambda s: s.rate_rad_s > 0.99, 1.0, "spinning")
    r.drive.inject_fault("over_current")
    with pytest.raises(TableFault, match="CURRENT_LIMIT_VIOLATION"):
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            r.table.state()
            time.sleep(0.01)
    with pytest.raises(TableFault):
        r.table.set_rate(1.0, 10.0)
    # the driver stopped feeding: no Set_Input_Vel after the fault was latched
    time.sleep(0.05)
    while r.sniffer.recv(0.0) is not None:
        pass
    time.sleep(0.2)
    feeds = [m for m in iter(lambda: r.sniffer.recv(0.0), None) if m.arbitration_id == 0x00D and m.data[:4] != bytes(4)]
    assert feeds == []
    snap = r.drive.snapshot()
    assert snap.idle and snap.axis_error & ERR_CURRENT_LIMIT_VIOLATION


def test_lost_bus_is_a_fault_and_the_drive_stops_itself(rig):
    r = rig(drive_kw=dict(watchdog_timeout_s=0.3, vel_ramp_rate_rev_s2=10.0, coast_decel_rad_s2=10.0),
            driver_kw=dict(heartbeat_timeout_s=0.25))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait_drive(lambda s: s.rate_rad_s > 0.99, 1.0, "spinning")
    r.drive.inject_fault("lost_bus")
    time.sleep(0.35)
    with pytest.raises(TableFault, match="no heartbeat"):
        r.table.state()
    snap = r.wait_drive(lambda s: s.idle, 0.5, "watchdog disarm")
    assert snap.axis_error & ERR_WATCHDOG_TIMER_EXPIRED


def test_safe_state_stops_and_idles_after_an_exception(rig):
    r = rig(drive_kw=dict(vel_ramp_rate_rev_s2=10.0))
    r.table.connect()
    r.table.enable()
    with pytest.raises(RuntimeError, match="IMU lost"):
        with table_safe_state(r.table):
            r.table.set_rate(2.0, 10.0)
            r.wait_drive(lambda s: s.rate_rad_s > 1.99, 1.0, "spinning")
            raise RuntimeError("IMU lost")
    snap = r.drive.snapshot()
    assert snap.idle and snap.rate_rad_s == 0.0 and snap.axis_error == 0  # controlled, not an estop


def test_safe_state_falls_back_to_estop_on_a_fault(rig):
    r = rig(drive_kw=dict(vel_ramp_rate_rev_s2=10.0))
    r.table.connect()
    r.table.enable()
    warnings = []
    with table_safe_state(r.table, log_fn=warnings.append):
        r.table.set_rate(2.0, 10.0)
        r.wait_drive(lambda s: s.rate_rad_s > 1.99, 1.0, "spinning")
        r.drive.inject_fault("over_current")
        time.sleep(0.25)
    assert warnings and "CURRENT_LIMIT_VIOLATION" in warnings[0]
    snap = r.wait_drive(lambda s: s.axis_error & 0x02000000, 0.5, "estop received")
    assert snap.idle


def test_stop_takes_over_a_drive_left_spinning(rig):
    """`benchctl table stop` from a second process: a fresh driver ramps the running drive down."""
    r = rig(drive_kw=dict(vel_ramp_rate_rev_s2=10.0, watchdog_timeout_s=0.0))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.5, 10.0)
    r.wait_drive(lambda s: s.rate_rad_s > 1.49, 1.0, "spinning")
    r.table.close()
    other = ODriveCanTable(channel=r.channel, stop_accel_rad_s2=5.0)
    try:
        other.connect()
        other.stop()
        other.disable()
    finally:
        other.close()
    snap = r.drive.snapshot()
    assert snap.idle and snap.rate_rad_s == 0.0


def test_virtual_clock_fifty_times_faster():
    clock = VirtualClock(speed=50)
    ch = uuid.uuid4().hex
    dev_bus = can.Bus(interface="virtual", channel=ch)
    drive = EmulatedODrive(dev_bus, clock=clock, heartbeat_period_s=0.5, encoder_period_s=0.1,
                           watchdog_timeout_s=25.0, vel_ramp_rate_rev_s2=1.0).start()
    # timeouts in virtual s: 25 s is 0.5 s of wall time, room for a busy test machine
    table = ODriveCanTable(channel=ch, clock=clock, feed_period_s=0.25, heartbeat_timeout_s=25.0,
                           estimate_max_age_s=0.5, connect_timeout_s=50.0)
    try:
        table.connect()
        table.enable()
        t0 = clock.now()
        table.set_rate(2.0, 0.5)  # 4 virtual s of ramp
        while clock.now() - t0 < 10.0:  # 0.2 s of wall time
            time.sleep(0.01)
        st = table.state()
        assert st.rate_rad_s == pytest.approx(2.0, rel=4 * F32_REL)
        assert drive.snapshot().axis_error == 0  # the watchdog was fed in virtual time
        t_stop = clock.now()
        table.stop()
        # never faster than 2 rad/s at 0.5 rad/s^2 allows (4 virtual s); a busy host may only make it slower
        # (at 50x, each 10 ms stall of the wall clock is half a virtual second)
        assert clock.now() - t_stop >= 4.0 - 2 * table.feed_period_s
        table.disable()
        assert drive.snapshot().idle
        # the ramp obeyed 0.5 rad/s^2 on the virtual time line (host ramp, drive cap 2 pi rad/s^2), on average
        # over windows w of four feed periods p: at most 0.5 * (w + 2 p) / w (see the host-ramp test)
        p = table.feed_period_s
        w = 4 * p
        t = np.arange(t0, t0 + 3.0, 0.01)
        mean = (drive.shaft.state(t + w)[1] - drive.shaft.state(t)[1]) / w
        assert np.max(np.abs(mean)) <= 0.5 * (w + 2 * p) / w * (1 + 1e-6)
    finally:
        table.close()
        drive.close()
        dev_bus.shutdown()


def test_lost_heartbeat_from_a_drive_that_still_hears_is_a_controlled_halt(rig):
    """Broken drive TX: the driver cannot hear the drive but the drive hears it; ramp to zero, not coast."""
    r = rig(drive_kw=dict(watchdog_timeout_s=0.3, vel_ramp_rate_rev_s2=10.0, coast_decel_rad_s2=0.25))
    r.table.connect()
    r.table.enable()
    warnings = []
    with pytest.raises(TableFault, match="no heartbeat"):
        with table_safe_state(r.table, log_fn=warnings.append):
            r.table.set_rate(2.0, 4.0)
            r.wait_drive(lambda s: s.rate_rad_s > 1.99, 1.0, "spinning")
            t_mute = r.drive.clock.now()
            r.drive.inject_fault("mute")
            while True:
                r.table.state()
                time.sleep(0.01)
    # the idle command has gone out (the driver cannot hear the drive confirm it); the drive acts on it at once
    snap = r.wait_drive(lambda s: s.idle and s.rate_rad_s == 0.0, 0.2, "idle after the controlled halt")
    # it was stopped by commands (a coast from 2 rad/s at 0.25 rad/s^2 would take 8 s), never by its watchdog
    assert not snap.axis_error & ERR_WATCHDOG_TIMER_EXPIRED
    assert r.drive.clock.now() - t_mute < r.table.heartbeat_timeout_s + 2.0 / 4.0 + 0.3
    assert warnings and "no heartbeat" in warnings[0]

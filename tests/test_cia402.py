"""Cia402Table against the emulated CiA 402 drive (canopen LocalNode) on a python-can virtual bus."""

import math
import time
import uuid

import can
import numpy as np
import pytest

from drivers.base import DriverTimeout, TableFault, table_safe_state
from drivers.cia402 import Cia402Table, statusword_state
from sim.cia402_device import ERR_HEARTBEAT, ERR_OVER_CURRENT, EmulatedCia402Drive

UNITS = 65536  # user units per motor revolution, driver and drive alike
UNIT_RAD_S = 2 * math.pi / UNITS  # velocity quantum of the drive, rad/s (direct drive)


class Rig:
    def __init__(self, node=1, drive_kw=None, driver_kw=None):
        self.channel = uuid.uuid4().hex
        self.dev_bus = can.Bus(interface="virtual", channel=self.channel)
        self.sniffer = can.Bus(interface="virtual", channel=self.channel)
        self.drive = EmulatedCia402Drive(self.dev_bus, node=node, units_per_rev=UNITS, **(drive_kw or {})).start()
        self.table = Cia402Table(channel=self.channel, node=node, units_per_rev=UNITS, **(driver_kw or {}))

    def close(self):
        self.table.close()
        self.drive.close()
        self.dev_bus.shutdown()
        self.sniffer.shutdown()

    def frames(self):
        return list(iter(lambda: self.sniffer.recv(0.0), None))

    def wait(self, predicate, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.005)
        raise AssertionError(f"{what} not within {timeout_s} s (drive {self.drive.state}, "
                             f"rate {self.drive.rate_rad_s()} rad/s)")


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        made.append(Rig(**kw))
        return made[-1]

    yield make
    for r in made:
        r.close()


def test_statusword_names_follow_the_cia402_table():
    assert [statusword_state(w) for w in (0x40, 0x21, 0x23, 0x27, 0x07, 0x08, 0x0F)] == [
        "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE",
        "FAULT", "FAULT REACTION ACTIVE"]


def test_connect_without_a_drive_names_the_bus():
    table = Cia402Table(channel=uuid.uuid4().hex, node=4, connect_timeout_s=0.2)
    try:
        with pytest.raises(DriverTimeout, match="CiA 402 node 4 on virtual:.*no heartbeat"):
            table.connect()
    finally:
        table.close()


def test_enable_and_target_velocity_match_the_golden_sdo_frames(rig):
    r = rig(node=5)
    r.table.connect()
    r.frames()
    r.table.enable()
    r.table.set_rate(-1000 * UNIT_RAD_S, 1.0)  # -1000 user units/s
    sent = [(m.arbitration_id, bytes(m.data)) for m in r.frames()]
    requests = [d for i, d in sent if i == 0x605]
    replies = [d for i, d in sent if i == 0x585]
    assert bytes.fromhex("2f60600003000000") in requests  # 0x6060 = 3
    assert bytes.fromhex("6060600000000000") in replies  # its acknowledgement
    cws = [d for d in requests if d[:4] == bytes.fromhex("2b406000")]
    assert [d[4] for d in cws] == [0x06, 0x07, 0x0F]
    assert cws[-1] == bytes.fromhex("2b4060000f000000")
    assert requests[-1] == bytes.fromhex("23ff600018fcffff")  # 0x60FF = -1000
    statuswords = {int.from_bytes(d[4:6], "little") for d in replies if d[:4] == bytes.fromhex("4b416000")}
    assert {0x21, 0x23, 0x27} <= statuswords  # READY TO SWITCH ON, SWITCHED ON, OPERATION ENABLED
    assert r.drive.state == "OPERATION ENABLED"
    assert (0x700 + 127, bytes([0x05])) in sent  # the host heartbeat the drive consumes


@pytest.mark.parametrize("gear_ratio,rate", [(1.0, 2.0), (10.0, -0.75)])
def test_achieved_rate_and_acceleration_limit(rig, gear_ratio, rate):
    r = rig(drive_kw=dict(gear_ratio=gear_ratio), driver_kw=dict(gear_ratio=gear_ratio))
    r.table.connect()
    r.table.enable()
    accel = 5.0
    t0 = r.drive.clock.now()
    r.table.set_rate(rate, accel)
    time.sleep(abs(rate) / accel + 0.1)
    st = r.table.state()
    quantum = UNIT_RAD_S / gear_ratio
    assert st.enabled and st.rate_rad_s == pytest.approx(rate, abs=quantum)
    r.table.stop(accel_rad_s2=2 * accel)
    t1 = r.drive.clock.now()
    assert abs(r.table.state().rate_rad_s) <= r.table.rest_rate_rad_s
    t = np.linspace(t0, t1, 4000)
    a = np.abs(r.drive.shaft.state(t)[2])
    assert np.max(a) <= 2 * accel * (1 + 1e-9)  # the drive never ramps faster than asked (units rounded down)
    assert np.max(a[t < t0 + abs(rate) / accel]) <= accel * (1 + 1e-9)
    r.table.disable()
    assert r.drive.state == "SWITCH ON DISABLED"


def test_silent_host_trips_the_drive_heartbeat_consumer(rig):
    r = rig(driver_kw=dict(drive_consumer_timeout_s=0.3))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait(lambda: r.drive.rate_rad_s() > 0.99, 1.0, "spinning")
    r.table.close()  # the host dies: no stop, no more heartbeats
    r.wait(lambda: r.drive.state == "FAULT", 0.8, "consumer fault")
    assert r.drive.error_code == ERR_HEARTBEAT
    assert 0.3 <= r.drive.host_silence_at_fault_s <= 0.3 + 0.1  # not before the consumer time, and promptly
    r.wait(lambda: r.drive.rate_rad_s() == 0.0, 0.3, "braked to rest at the quick stop deceleration")


def test_drive_fault_raises_table_fault_and_stops(rig):
    r = rig()
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait(lambda: r.drive.rate_rad_s() > 0.99, 1.0, "spinning")
    r.drive.inject_fault("over_current")
    with pytest.raises(TableFault, match="2310"):
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            r.table.state()
            time.sleep(0.01)
    with pytest.raises(TableFault):
        r.table.set_rate(1.0, 10.0)
    assert r.drive.error_code == ERR_OVER_CURRENT
    r.wait(lambda: r.drive.rate_rad_s() == 0.0, 0.5, "braked to rest")
    # enable() resets the fault (rising edge of bit 7) and brings the drive back
    r.table.enable()
    assert r.drive.state == "OPERATION ENABLED" and r.table.fault is None


def test_lost_bus_is_a_fault_on_both_sides(rig):
    r = rig(driver_kw=dict(drive_consumer_timeout_s=0.3, heartbeat_timeout_s=0.35))
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait(lambda: r.drive.rate_rad_s() > 0.99, 1.0, "spinning")
    r.drive.inject_fault("lost_bus")
    r.wait(lambda: r.drive.state == "FAULT", 0.8, "drive-side consumer fault")
    time.sleep(0.3)
    with pytest.raises(TableFault, match="no heartbeat"):
        r.table.state()


def test_safe_state_leaves_the_drive_at_rest_and_disabled(rig):
    r = rig()
    r.table.connect()
    r.table.enable()
    with pytest.raises(KeyboardInterrupt):
        with table_safe_state(r.table):
            r.table.set_rate(2.0, 10.0)
            r.wait(lambda: r.drive.rate_rad_s() > 1.99, 1.0, "spinning")
            raise KeyboardInterrupt
    assert r.drive.state == "SWITCH ON DISABLED" and r.drive.rate_rad_s() == 0.0 and r.drive.error_code == 0


def test_virtual_clock_fifty_times_faster():
    """The drive and the driver on one virtual clock at 50x: the ramp takes its virtual time (never less), the
    heartbeats on both sides run in virtual time without tripping, and the drive ends disabled."""
    from benchctl.clock import VirtualClock

    clock = VirtualClock(speed=50)
    ch = uuid.uuid4().hex
    dev_bus = can.Bus(interface="virtual", channel=ch)
    drive = EmulatedCia402Drive(dev_bus, clock=clock, units_per_rev=UNITS).start()
    # timeouts in virtual s: 25 s is 0.5 s of wall time, room for a busy test machine; SDO answers are waited
    # for on the wall clock by canopen
    table = Cia402Table(channel=ch, clock=clock, units_per_rev=UNITS, host_heartbeat_period_s=0.5,
                        drive_consumer_timeout_s=25.0, heartbeat_timeout_s=25.0, poll_period_s=0.25,
                        connect_timeout_s=50.0)
    try:
        table.connect()
        table.enable()
        t0 = clock.now()
        table.set_rate(2.0, 0.5)  # 4 virtual s of ramp
        while clock.now() - t0 < 10.0:  # 0.2 s of wall time
            time.sleep(0.01)
        st = table.state()
        assert st.enabled and st.fault is None
        assert st.rate_rad_s == pytest.approx(2.0, abs=UNIT_RAD_S)
        t_stop = clock.now()
        table.stop()
        assert clock.now() - t_stop >= 4.0 - 2 * table.poll_period_s  # 2 rad/s at 0.5 rad/s^2, never faster
        assert abs(table.state().rate_rad_s) <= table.rest_rate_rad_s
        table.disable()
        assert drive.state == "SWITCH ON DISABLED" and drive.error_code == 0
        t = np.arange(t0, t0 + 3.0, 0.01)
        assert np.max(np.abs(drive.shaft.state(t)[2])) <= 0.5 * (1 + 1e-9)  # the drive's profile, virtual time
    finally:
        table.close()
        drive.close()
        dev_bus.shutdown()

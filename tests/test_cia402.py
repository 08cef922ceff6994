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


def test_pdo_configuration_enable_and_target_velocity_match_the_golden_frames(rig):
    """CiA 301 SDO frames for the PDO configuration (what canopen's PdoMap.save writes), CiA 402 controlwords by
    RPDO1, the target by RPDO2, feedback by TPDO1/TPDO2 after SYNC (protocols.md 6; node 5)."""
    r = rig(node=5)
    r.table.connect()
    sent = [(m.arbitration_id, bytes(m.data)) for m in r.frames()]
    requests = [d for i, d in sent if i == 0x605]
    golden_config = [
        "2300180185010080",  # 0x1800:1 = 0x80000185: TPDO1 invalid while it is mapped
        "2f00180201000000",  # 0x1800:2 = 1: sent at every SYNC
        "2f001a0000000000",  # 0x1A00:0 = 0
        "23001a0110004160",  # 0x1A00:1 = 0x60410010 statusword, 16 bit
        "23001a0210003f60",  # 0x1A00:2 = 0x603F0010 error code
        "23001a0308006160",  # 0x1A00:3 = 0x60610008 mode display
        "2f001a0003000000",  # 0x1A00:0 = 3
        "2300180185010000",  # 0x1800:1 = 0x185: valid
        "23011a012000 6c60".replace(" ", ""),  # 0x1A01:1 = 0x606C0020 velocity actual
        "23011a0220006460",  # 0x1A01:2 = 0x60640020 position actual
        "2300160110004060",  # 0x1600:1 = 0x60400010 controlword
        "2f001402ff000000",  # 0x1400:2 = 255: acted on at arrival
        "230116012000ff60",  # 0x1601:1 = 0x60FF0020 target velocity
        "2301140105030000",  # 0x1401:1 = 0x305
    ]
    for frame in golden_config:
        assert bytes.fromhex(frame) in requests, frame
    assert (0x000, bytes.fromhex("0105")) in sent  # NMT start node 5: PDOs flow
    assert (0x080, b"") in sent  # SYNC, DLC 0
    assert any(i == 0x185 and len(d) == 5 for i, d in sent) and any(i == 0x285 and len(d) == 8 for i, d in sent)
    r.table.enable()
    r.table.set_rate(-1000 * UNIT_RAD_S, 1.0)  # -1000 user units/s
    r.wait(lambda: r.drive.rate_rad_s() < -999 * UNIT_RAD_S, 1.0, "drive at the target")
    sent = [(m.arbitration_id, bytes(m.data)) for m in r.frames()]
    requests = [d for i, d in sent if i == 0x605]
    replies = [d for i, d in sent if i == 0x585]
    assert bytes.fromhex("2f60600003000000") in requests  # 0x6060 = 3
    assert bytes.fromhex("6060600000000000") in replies  # its acknowledgement
    assert bytes.fromhex("231610 01f4017f00".replace(" ", "")) in requests  # 0x1016:1 = 127 << 16 | 500 ms
    cws = [d for i, d in sent if i == 0x205]
    assert cws == [bytes.fromhex("0600"), bytes.fromhex("0700"), bytes.fromhex("0f00")]
    assert not any(d[:4] == bytes.fromhex("2b406000") for d in requests)  # no controlword by SDO
    targets = [d for i, d in sent if i == 0x305]
    assert targets[-1] == bytes.fromhex("18fcffff")  # 0x60FF = -1000, re-sent every SYNC period
    statuswords = {int.from_bytes(d[:2], "little") for i, d in sent if i == 0x185}
    assert {0x21, 0x23, 0x27} <= statuswords  # READY TO SWITCH ON, SWITCHED ON, OPERATION ENABLED
    assert (0x185, bytes.fromhex("2700000003")) in sent  # OPERATION ENABLED, no error, mode 3
    assert r.drive.state == "OPERATION ENABLED"
    assert (0x700 + 127, bytes([0x05])) in sent  # the host heartbeat the drive consumes


def test_consumer_heartbeat_time_is_bounds_checked():
    from drivers.cia402 import consumer_heartbeat_value

    assert consumer_heartbeat_value(127, 0.5) == 0x007F01F4
    assert consumer_heartbeat_value(1, 65.535) == 0x0001FFFF
    for bad in (65.536, 70.0, 0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"drive_consumer_timeout_s .*65.535 s|finite"):
            consumer_heartbeat_value(127, bad)
    with pytest.raises(ValueError, match="65.535 s"):
        Cia402Table(channel="unused", drive_consumer_timeout_s=100.0)  # refused before any frame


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
                        drive_consumer_timeout_s=25.0, heartbeat_timeout_s=25.0, sync_period_s=0.25,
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
        assert clock.now() - t_stop >= 4.0 - 2 * table.sync_period_s  # 2 rad/s at 0.5 rad/s^2, never faster
        assert abs(table.state().rate_rad_s) <= table.rest_rate_rad_s
        table.disable()
        assert drive.state == "SWITCH ON DISABLED" and drive.error_code == 0
        t = np.arange(t0, t0 + 3.0, 0.01)
        assert np.max(np.abs(drive.shaft.state(t)[2])) <= 0.5 * (1 + 1e-9)  # the drive's profile, virtual time
    finally:
        table.close()
        drive.close()
        dev_bus.shutdown()


QS_STAY = 6  # 0x605A quick stop option code: ramp at 0x6085, then stay in QUICK STOP ACTIVE
# state the drive is put in -> the path enable() must take (CiA 402 transitions; no power-stage drop where the
# drive has power: SWITCHED ON, OPERATION ENABLED and QUICK STOP ACTIVE go straight on)
PATHS = {
    "NOT READY TO SWITCH ON": ["NOT READY TO SWITCH ON", "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON",
                               "OPERATION ENABLED"],
    "SWITCH ON DISABLED": ["SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"],
    "READY TO SWITCH ON": ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"],
    "SWITCHED ON": ["SWITCHED ON", "OPERATION ENABLED"],
    "OPERATION ENABLED": ["OPERATION ENABLED"],
    "QUICK STOP ACTIVE": ["QUICK STOP ACTIVE", "OPERATION ENABLED"],
    "FAULT": ["FAULT", "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"],
    "FAULT REACTION ACTIVE": ["FAULT REACTION ACTIVE", "FAULT", "SWITCH ON DISABLED", "READY TO SWITCH ON",
                              "SWITCHED ON", "OPERATION ENABLED"],
}


def _put_drive_in(r, state):
    """Bring the emulated drive into ``state`` by its own means (controlwords from elsewhere, a fault)."""
    d = r.drive
    if state == "NOT READY TO SWITCH ON":
        return  # the rig started it with a self test still running
    if state in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE",
                 "FAULT REACTION ACTIVE"):
        d.set_object(0x605A, QS_STAY)
        d.command(0x06)
    if state in ("SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"):
        d.command(0x07)
    if state in ("OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"):
        d.command(0x0F)
    if state == "QUICK STOP ACTIVE":
        d.command(0x02)
    if state == "FAULT":
        d.inject_fault("over_current")
    if state == "FAULT REACTION ACTIVE":  # spinning, then a fault: braked at 0x6085 = 2 rad/s^2 for 0.5 s
        d.set_object(0x6060, 3)
        d.set_object(0x6083, 100 * UNITS)
        d.set_object(0x6085, round(2.0 / (2 * math.pi) * UNITS))
        d.set_object(0x60FF, round(1.0 / (2 * math.pi) * UNITS))
        r.wait(lambda: d.rate_rad_s() > 0.99, 1.0, "spinning")
        d.inject_fault("over_current")


@pytest.mark.parametrize("state", list(PATHS))
def test_enable_reaches_operation_enabled_from_each_of_the_eight_states(rig, state):
    r = rig(drive_kw=dict(self_test_s=0.6 if state == "NOT READY TO SWITCH ON" else 0.0))
    r.table.connect()
    _put_drive_in(r, state)
    r.wait(lambda: statusword_state(r.table.statusword) == state, 1.0, f"driver sees {state}")
    n = len(r.drive.history)
    r.frames()
    r.table.enable()
    assert r.drive.state == "OPERATION ENABLED" and r.table.fault is None
    path = [state] + [s for _, s in r.drive.history[n:]]
    assert path == PATHS[state]
    controlwords = [int.from_bytes(d, "little") for i, d in ((m.arbitration_id, bytes(m.data)) for m in r.frames())
                    if i == 0x201]
    if state in ("OPERATION ENABLED", "QUICK STOP ACTIVE", "SWITCHED ON"):
        # the power stage stays on: never shutdown (0x06), disable voltage (0x00) or quick stop (0x02)
        assert not {0x00, 0x02, 0x06} & set(controlwords)
        assert controlwords == ([] if state == "OPERATION ENABLED" else [0x0F])
    r.table.set_rate(0.5, 5.0)  # and it drives
    r.wait(lambda: abs(r.drive.rate_rad_s() - 0.5) < 1e-3, 1.0, "at 0.5 rad/s")
    r.table.stop()
    r.table.disable()
    r.wait(lambda: r.drive.state == "SWITCH ON DISABLED" and r.drive.rate_rad_s() == 0.0, 0.5, "disabled at rest")


def test_lost_heartbeat_from_a_drive_that_still_hears_is_a_controlled_halt_to_disabled(rig):
    """Broken drive TX: the driver hears nothing (no heartbeat, no TPDO) but the drive hears the RPDOs and the
    host heartbeat: target zero, ramp at the commanded deceleration, then quick stop; not a coast, not a
    consumer fault."""
    r = rig(drive_kw=dict(coast_decel_rad_s2=0.1), driver_kw=dict(heartbeat_timeout_s=0.3))
    r.table.connect()
    r.table.enable()
    with pytest.raises(TableFault, match="no heartbeat"):
        with table_safe_state(r.table, log_fn=lambda text: None):
            r.table.set_rate(2.0, 4.0)
            r.wait(lambda: r.drive.rate_rad_s() > 1.99, 1.0, "spinning")
            t_mute = r.drive.clock.now()
            r.drive.inject_fault("mute")
            while True:
                r.table.state()
                time.sleep(0.01)
    r.wait(lambda: r.drive.state == "SWITCH ON DISABLED" and r.drive.rate_rad_s() == 0.0, 1.0, "disabled at rest")
    # stopped by commands within the heartbeat timeout plus the 0.5 s ramp (a coast would take 20 s)
    assert r.drive.clock.now() - t_mute < 0.3 + 2.0 / 4.0 + 0.5
    assert r.drive.error_code == 0
    assert "QUICK STOP ACTIVE" in [s for _, s in r.drive.history]


def test_pdo_feedback_at_100_hz_with_sync(rig):
    r = rig(node=3)
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.0, 10.0)
    r.wait(lambda: abs(r.drive.rate_rad_s() - 1.0) <= UNIT_RAD_S, 1.0, "at 1 rad/s")
    r.frames()
    time.sleep(1.0)
    first = r.frames()
    time.sleep(0.2)  # the answers to the last SYNCs may still be on their way
    later = r.frames()
    syncs = [m.timestamp for m in first if m.arbitration_id == 0x080]
    n_later = sum(1 for m in later if m.arbitration_id == 0x080)
    tpdo2 = [m for m in first + later if m.arbitration_id == 0x283]
    assert len(syncs) >= 50
    # every SYNC answered by TPDO2 (and TPDO1); one answer may be to a SYNC from before the window
    assert len(syncs) <= len(tpdo2) <= len(syncs) + n_later + 1
    # 100 Hz: the median period (a loaded host stalls a thread now and then; the schedule does not catch up)
    assert np.median(np.diff(syncs)) == pytest.approx(0.01, rel=0.2)
    st = r.table.state()
    assert st.rate_rad_s == pytest.approx(1.0, abs=UNIT_RAD_S)
    # the feedback is the drive's own velocity actual from TPDO2
    vel = int.from_bytes(bytes(tpdo2[-1].data[:4]), "little", signed=True)
    assert vel == round(1.0 / UNIT_RAD_S)


def test_emergency_stop_ends_disabled_on_a_drive_that_stays_in_quick_stop(rig):
    """Quick stop option code 6 keeps QUICK STOP ACTIVE (powered, holding zero): the driver disables it at rest."""
    r = rig()
    r.drive.set_object(0x605A, QS_STAY)
    r.table.connect()
    r.table.enable()
    r.table.set_rate(1.5, 10.0)
    r.wait(lambda: r.drive.rate_rad_s() > 1.49, 1.0, "spinning")
    r.frames()
    r.table.emergency_stop()
    r.wait(lambda: r.drive.state == "SWITCH ON DISABLED", 1.0, "disabled after the quick stop")
    states = [s for _, s in r.drive.history]
    assert states[-2:] == ["QUICK STOP ACTIVE", "SWITCH ON DISABLED"] and r.drive.rate_rad_s() == 0.0
    sent = [(m.arbitration_id, bytes(m.data)) for m in r.frames()]
    controlwords = [d for i, d in sent if i == 0x201]
    assert controlwords == [bytes.fromhex("0200"), bytes.fromhex("0000")]  # RPDO1: quick stop, disable voltage
    assert (0x301, bytes(4)) in sent  # RPDO2: target velocity 0

"""The shared supervised table base (drivers.table_base): limits, duration watchdogs, blind halt, inherited by a
third party's driver written here against an in-memory drive (no bus), on a virtual clock."""

import math
import threading
import time

import pytest

from benchctl.clock import VirtualClock
from drivers.base import LimitExceeded, TableFault, TableLimits, TableState, table_safe_state
from drivers.table_base import GYRO_RANGE_MARGIN, SupervisedTable, limits_within_gyro_range
from sim.physics import ShaftTrajectory


class MemoryDrive:
    """A drive in memory: follows each setpoint at ``accel_rad_s2``; unpowered it coasts; can fall silent."""

    def __init__(self, clock, accel_rad_s2=50.0, coast_rad_s2=0.5):
        self.clock, self.accel, self.coast = clock, accel_rad_s2, coast_rad_s2
        self.shaft = ShaftTrajectory(t0_s=clock.now())
        self.enabled = False
        self.silent = False
        self.setpoints = []
        self.halts = 0
        self._t = clock.now()
        self._lock = threading.Lock()

    def command(self, rate, accel=None):
        with self._lock:
            self._t = max(self._t, self.clock.now())
            self.shaft.command_rate(self._t, rate, accel or self.accel)

    def rate(self):
        return float(self.shaft.state(self.clock.now())[1])


class MemoryTable(SupervisedTable):
    """A third party's driver: only the wire protocol is written here, everything else is inherited."""

    def __init__(self, drive, **kw):
        super().__init__(clock=drive.clock, **kw)
        self.drive = drive

    where = "memory drive"

    def connect(self):
        self._heard(self._clock.now())
        self._start_supervision()

    def enable(self):
        self._clear_fault()
        self.drive.enabled = True
        self._begin_feeding()

    def disable(self):
        self._end_feeding()
        self.drive.enabled = False
        self.drive.command(0.0, self.drive.coast)

    def state(self):
        self._check_alive()
        now = self._clock.now()
        return TableState(t=now, angle_rad=0.0, rate_rad_s=self.drive.rate(), enabled=self.drive.enabled)

    def _cycle(self, now):
        if not self.drive.silent:
            self._heard(now)

    def _send_setpoint(self, rate):
        self.drive.setpoints.append(rate)
        if self.drive.enabled:
            self.drive.command(rate)

    def _halt_now(self):
        self.drive.halts += 1
        self.drive.enabled = False
        self.drive.command(0.0, self.drive.coast)

    def _estop_now(self):
        self._halt_now()

    def _feedback(self):
        return self._clock.now(), self.drive.rate()

    def _drive_running(self):
        return self.drive.enabled


@pytest.fixture
def made():
    tables = []
    yield tables
    for t in tables:
        t.close()


def table_on(made, speed=20.0, **kw):
    clock = VirtualClock(speed=speed)
    drive = MemoryDrive(clock)
    table = MemoryTable(drive, cycle_period_s=0.05, heartbeat_timeout_s=kw.pop("heartbeat_timeout_s", 5.0), **kw)
    made.append(table)
    table.connect()
    table.enable()
    return table, drive, clock


def wait_until(predicate, wall_s, what):
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.005)
    raise AssertionError(f"{what} not within {wall_s} s of wall time")


@pytest.mark.parametrize("rate,accel,match", [
    (1e9, 1.0, r"table rate 1000000000.0 rad/s is beyond the limit max_rate 20 rad/s"),
    (-20.5, 1.0, r"table rate -20.5 rad/s is beyond the limit max_rate 20 rad/s"),
    (math.nan, 1.0, r"table rate must be a finite number \(rad/s\), got nan"),
    (math.inf, 1.0, r"table rate must be a finite number \(rad/s\), got inf"),
    (1.0, 1e3, r"table acceleration 1000.0 rad/s\^2 is beyond the limit max_accel 20 rad/s\^2"),
    (1.0, 1e-9, r"table acceleration 1e-09 rad/s\^2 is below the limit min_accel 0.001 rad/s\^2"),
    (1.0, -2.0, r"table acceleration -2.0 rad/s\^2 must be > 0"),
    (1.0, math.nan, r"table acceleration must be a finite number"),
])
def test_commands_beyond_the_limits_are_refused_before_anything_moves(made, rate, accel, match):
    table, drive, _ = table_on(made)
    sent = len(drive.setpoints)
    with pytest.raises(LimitExceeded, match=match):
        table.set_rate(rate, accel)
    assert all(x == 0.0 for x in drive.setpoints[sent:]) and drive.rate() == 0.0
    assert table.fault is None  # a refused command is not a drive fault: the table stays usable
    table.set_rate(1.0, 10.0)


def test_durations_and_the_limits_themselves_are_checked():
    lim = TableLimits(max_segment_s=100.0, max_run_s=1000.0)
    assert lim.check_segment(100.0) == 100.0 and lim.check_run(0.0) == 0.0
    for bad, match in [(1e9, r"segment duration 1000000000.0 s is beyond the limit max_segment 100 s"),
                       (-1.0, r"segment duration -1.0 s must be >= 0"), (math.nan, "finite"), (math.inf, "finite")]:
        with pytest.raises(LimitExceeded, match=match):
            lim.check_segment(bad)
    with pytest.raises(LimitExceeded, match=r"run duration 1001 s is beyond the limit max_run 1000 s"):
        lim.check_run(1001)
    with pytest.raises(LimitExceeded, match=r"table limit max_rate_rad_s must be a finite number .*nan"):
        TableLimits(max_rate_rad_s=math.nan)
    with pytest.raises(LimitExceeded, match=r"table limit max_segment_s must be > 0, got -5"):
        TableLimits(max_segment_s=-5)
    with pytest.raises(LimitExceeded, match=r"min_accel_rad_s2 30.0 rad/s\^2 is above max_accel_rad_s2 20.0"):
        TableLimits(min_accel_rad_s2=30.0)
    assert TableLimits.coerce({"max_rate_rad_s": 3}) == TableLimits(max_rate_rad_s=3.0)
    with pytest.raises(LimitExceeded, match=r"unknown table limit\(s\) \['max_rpm'\]"):
        TableLimits.coerce({"max_rpm": 3})
    # a stop is never refused: its acceleration is clamped into the limits
    assert lim.clamp_accel(1e9, 1.0) == 20.0 and lim.clamp_accel(math.nan, 2.0) == 2.0
    assert lim.clamp_accel(1e-9, 1.0) == 1e-3


def test_the_station_limits_replace_the_defaults_and_follow_a_gyro_range(made):
    table, _, _ = table_on(made, limits={"max_rate_rad_s": 2.0})
    with pytest.raises(LimitExceeded, match="max_rate 2 rad/s"):
        table.set_rate(2.5, 1.0)
    gyro = math.radians(2000.0)
    assert limits_within_gyro_range(gyro).max_rate_rad_s == pytest.approx(GYRO_RANGE_MARGIN * gyro)
    assert limits_within_gyro_range(1000.0, base=TableLimits()).max_rate_rad_s == TableLimits().max_rate_rad_s


def test_a_rate_held_past_max_segment_is_stopped_by_the_driver(made):
    """A caller that hangs (or a 1e9 s segment that got past `check`): the driver ends the motion itself."""
    table, drive, clock = table_on(made, limits=TableLimits(max_segment_s=2.0))
    table.set_rate(2.0, 10.0)  # 0.2 s ramp, then nothing more from the caller
    t0 = clock.now()
    wait_until(lambda: table.fault is not None and drive.halts and drive.rate() == 0.0, 1.5, "segment watchdog")
    assert "held" in table.fault and "max_segment 2 s" in table.fault
    # a controlled ramp to zero at the commanded 10 rad/s^2, then the halt: not before the limit
    assert clock.now() - t0 >= 0.2 + 2.0
    assert drive.rate() == 0.0 and not drive.enabled
    assert drive.setpoints[-1] == 0.0
    with pytest.raises(TableFault, match="max_segment"):
        table.set_rate(1.0, 10.0)


def test_motion_past_max_run_is_stopped_and_refused(made):
    table, drive, clock = table_on(made, limits=TableLimits(max_run_s=3.0))
    t0 = clock.now()
    while table.fault is None and clock.now() - t0 < 10.0:
        table.set_rate(1.0 if table.motion_s < 1.5 else -1.0, 10.0)  # fresh commands: no segment is too long
        clock.sleep(0.5)
    assert table.fault is not None and "max_run 3 s" in table.fault
    wait_until(lambda: drive.halts and drive.rate() == 0.0, 1.0, "halt after max_run")
    table.enable()  # the fault is cleared, the limit is spent
    with pytest.raises(LimitExceeded, match="max_run 3 s is spent"):
        table.set_rate(0.5, 10.0)
    table.set_rate(0.0, 10.0)  # rest is always allowed


def test_a_lost_heartbeat_is_a_controlled_halt_in_an_inherited_driver(made):
    table, drive, clock = table_on(made, speed=5.0, heartbeat_timeout_s=0.5)  # 1 virtual s: 0.2 s of wall time
    with pytest.raises(TableFault, match="no heartbeat"):
        with table_safe_state(table, log_fn=lambda text: None):
            table.set_rate(3.0, 6.0)
            wait_until(lambda: drive.rate() == 3.0, 1.0, "at rate")
            drive.silent = True
            t_mute, n_mute = clock.now(), len(drive.setpoints)
            while True:
                table.state()
                clock.sleep(0.05)
    # ramped down at the commanded 6 rad/s^2 by setpoints (not a coast at 0.5 rad/s^2), then halted
    assert drive.halts >= 1 and drive.rate() == 0.0 and not drive.enabled
    assert clock.now() - t_mute < 0.5 + 3.0 / 6.0 + 3.0  # a coast from 3 rad/s at 0.5 rad/s^2 would take 6 s
    after = drive.setpoints[n_mute:]
    ramp = [x for x in after if 0.0 < x < 3.0]
    assert after[-1] == 0.0 and len(ramp) >= 5 and ramp == sorted(ramp, reverse=True)


def test_stop_clamps_its_acceleration_into_the_limits(made):
    table, drive, clock = table_on(made, limits=TableLimits(max_accel_rad_s2=4.0))
    table.set_rate(2.0, 4.0)
    wait_until(lambda: drive.rate() == 2.0, 1.0, "at rate")
    t0 = clock.now()
    table.stop(accel_rad_s2=1e9)  # not refused, not obeyed: ramps at max_accel
    assert clock.now() - t0 >= 2.0 / 4.0 - 2 * table.cycle_period_s
    with pytest.raises(LimitExceeded, match=r"stop timeout must be a finite number \(s\), got nan"):
        table.stop(timeout_s=math.nan)
    table.disable()
    assert not drive.enabled and drive.rate() == 0.0

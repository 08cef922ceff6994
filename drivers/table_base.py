"""The supervision every turntable driver shares, and the motion limits it enforces (issues 6 and 12).

A drive family's driver subclasses :class:`SupervisedTable` and writes only its wire protocol (how a setpoint,
a halt, an emergency stop and the feedback look on its bus); what makes a table safe is written once, here:

* **limits**: every command is checked against :class:`drivers.base.TableLimits` (the station's ``limits``, or
  the driver's ``default_limits``): a rate, an acceleration, NaN, inf or a negative value beyond them is refused
  with :class:`drivers.base.LimitExceeded` before anything moves. A stop is never refused: its acceleration is
  clamped into the limits. The supervisor also ends motion that outlives them: a nonzero rate held for more
  than ``max_segment_s`` after its ramp without a new command, or more than ``max_run_s`` of motion since
  ``connect()``, is ramped to zero and latched as a fault (a caller that hangs cannot spin the table forever).
* **the command thread**: one supervisor per driver re-sends the (ramped) setpoint every ``cycle_period_s`` (the
  drive's own watchdog, where it has one, stops the motor when benchctl dies) and runs the family's periodic
  work (:meth:`_cycle`: a CANopen SYNC and host heartbeat, say);
* **the fault latch**: the first fault is kept, the motor is stopped, and every later call raises
  :class:`drivers.base.TableFault` until ``enable()`` clears it;
* **the heartbeat watch**: no drive heartbeat for ``heartbeat_timeout_s`` is a fault;
* **the blind halt**: a drive that cannot be heard may still hear us, so after a lost heartbeat the supervisor
  keeps commanding a ramp to zero at the last acceleration and then the family's halt (:meth:`_halt_now`): a
  controlled stop instead of a coast; if the drive hears nothing either, its own watchdog or heartbeat consumer
  stops it. ``stop()`` waits for that halt before it raises;
* **close**: the threads stopped and the bus released, safe to call twice.

Setpoints: with ``drive_ramps`` the drive ramps to the target by itself at the commanded acceleration (which
:meth:`_apply_accel` sends), and the setpoint is the target. Otherwise the host ramps: the setpoint advances by
``accel * dt`` each cycle (dt capped at two cycle periods, so a stalled host slows a ramp instead of steepening
it), which keeps the mean acceleration over any window w within accel * (w + 2 p) / w (p: cycle period).
"""

from __future__ import annotations

import math
import threading
from abc import abstractmethod
from typing import ClassVar

from drivers.base import (DriverError, DriverTimeout, LimitExceeded, TableFault, TableLimits, TurntableDriver,
                          WallClock)

# Margin between a gyro's full scale and the fastest table rate commanded under it: the gyro's own scale-factor
# and misalignment errors, its bias and the Earth rate must still read unclipped at the table's top rate.
GYRO_RANGE_MARGIN = 0.8


def limits_within_gyro_range(gyro_range_rad_s: float, base: TableLimits | None = None,
                             margin: float = GYRO_RANGE_MARGIN) -> TableLimits:
    """Limits whose max_rate is ``margin`` of the gyro's full scale (rad/s), or ``base``'s when that is lower;
    the other limits are ``base``'s (default: TableLimits())."""
    if not math.isfinite(gyro_range_rad_s) or gyro_range_rad_s <= 0:
        raise LimitExceeded(f"gyro range must be a finite number > 0 rad/s, got {gyro_range_rad_s!r}")
    rate = margin * gyro_range_rad_s
    if base is not None:
        rate = min(rate, base.max_rate_rad_s)
    base = base or TableLimits()
    return TableLimits(max_rate_rad_s=rate,
                       max_accel_rad_s2=base.max_accel_rad_s2, min_accel_rad_s2=base.min_accel_rad_s2,
                       max_segment_s=base.max_segment_s, max_run_s=base.max_run_s)


class SupervisedTable(TurntableDriver):
    """A rate-controlled turntable whose supervision, limits and safe stops are shared (see the module doc).

    clock: ``now()``/``sleep()`` in s (a virtual clock makes every period and timeout virtual seconds). limits:
    TableLimits (or a mapping of its fields) from the station; None: ``default_limits``. heartbeat_timeout_s:
    longest drive silence accepted. cycle_period_s: supervisor period (setpoint re-send). connect_timeout_s:
    waits for the drive's answers. rest_rate_rad_s: |rate| under which the table counts as at rest.
    stop_accel_rad_s2: deceleration of a stop when no acceleration was ever commanded (clamped into the
    limits). drive_ramps: the drive ramps by itself (see the module doc).

    Subclasses implement the wire protocol: ``where``, ``connect`` (ending with :meth:`_start_supervision`),
    ``enable`` (ending with :meth:`_begin_feeding`), ``disable`` (starting with :meth:`_end_feeding`),
    ``state``, and the hooks :meth:`_send_setpoint`, :meth:`_halt_now`, :meth:`_estop_now`, :meth:`_feedback`,
    :meth:`_drive_running`, optionally :meth:`_apply_accel`, :meth:`_cycle`, :meth:`_on_take_over`,
    :meth:`_release`.
    """

    default_limits: ClassVar[TableLimits] = TableLimits()

    def __init__(self, *, clock=None, limits: TableLimits | dict | None = None, heartbeat_timeout_s: float = 1.0,
                 cycle_period_s: float = 0.05, connect_timeout_s: float = 2.0, rest_rate_rad_s: float = 0.01,
                 stop_accel_rad_s2: float = 1.0, drive_ramps: bool = False):
        for name, value in (("heartbeat_timeout_s", heartbeat_timeout_s), ("cycle_period_s", cycle_period_s),
                            ("connect_timeout_s", connect_timeout_s), ("rest_rate_rad_s", rest_rate_rad_s),
                            ("stop_accel_rad_s2", stop_accel_rad_s2)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        self.limits = TableLimits.coerce(limits) if limits is not None else self.default_limits
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.cycle_period_s = float(cycle_period_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.rest_rate_rad_s = float(rest_rate_rad_s)
        self.stop_accel_rad_s2 = self.limits.clamp_accel(stop_accel_rad_s2, self.limits.min_accel_rad_s2)
        self.drive_ramps = bool(drive_ramps)
        self._clock = clock or WallClock()
        self._lock = threading.RLock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._heartbeat_t: float | None = None
        self._fault: str | None = None
        self._closed = False
        # command state (table frame, rad/s)
        self._feeding = False  # we command the drive (it is enabled by us, or taken over)
        self._halting = False  # ramping to zero on our own (lost heartbeat, a limit outlived), then _halt_now
        self._halt_end_t = 0.0
        self._target_rad_s = 0.0
        self._setpoint_rad_s = 0.0
        self._setpoint_t = 0.0
        self._accel_rad_s2: float | None = None
        self._applied_accel: float | None = None
        self._command_t = 0.0  # when the current target was commanded
        self._ramp_end_t = 0.0  # when its ramp ends at the commanded acceleration
        self._motion_s = 0.0  # time in motion since connect(), s
        self._motion_t: float | None = None

    # ------------------------------------------------------------------ the wire protocol (subclasses)
    @property
    @abstractmethod
    def where(self) -> str:
        """The drive and bus in words, for every message ("ODrive node 0 on socketcan:can0")."""

    @abstractmethod
    def _send_setpoint(self, rate_rad_s: float) -> None:
        """Send one velocity setpoint (table rad/s). Raises DriverError when it cannot be sent."""

    @abstractmethod
    def _halt_now(self) -> None:
        """Zero and disarm (the drive stops under its own control or coasts); never raises, never blocks on an
        answer (it may run in the bus's receive thread)."""

    @abstractmethod
    def _estop_now(self) -> None:
        """The fastest stop the drive has; never raises."""

    @abstractmethod
    def _feedback(self) -> tuple[float, float] | None:
        """(clock time s, table rate rad/s) of the latest rate feedback, or None. Called under the lock."""

    @abstractmethod
    def _drive_running(self) -> bool:
        """The drive reports it is powered in closed loop (someone may have left it running)."""

    def _apply_accel(self, accel_rad_s2: float) -> None:
        """Give the drive the ramp acceleration (only when ``drive_ramps``); called when it changes."""

    def _cycle(self, now: float) -> None:
        """Periodic protocol work at every supervisor cycle (SYNC, host heartbeat); must not block."""

    def _on_take_over(self) -> None:
        """Called (under the lock) when stop() takes over a drive that another process left running."""

    def _release(self) -> None:
        """Release the bus (after the supervisor stopped)."""

    # ------------------------------------------------------------------ shared plumbing
    def _heard(self, now: float) -> None:
        """The drive's heartbeat arrived (call from the receive path)."""
        with self._lock:
            self._heartbeat_t = now

    def _wait_for(self, predicate, timeout_s: float, what: str):
        deadline = self._clock.now() + timeout_s
        poll = min(self.cycle_period_s / 4, timeout_s / 10)
        while True:
            with self._lock:
                value = predicate()
            if value:
                return value
            if self._clock.now() >= deadline:
                raise DriverTimeout(f"{self.where}: {what} within {timeout_s} s")
            self._clock.sleep(poll)

    def _raise_if_fault(self) -> None:
        with self._lock:
            fault = self._fault
        if fault:
            raise TableFault(fault)

    def _latch_fault(self, text: str, controlled: bool = False) -> None:
        """Record the first fault and stop the motor.

        A drive that disarmed itself (its error) gets :meth:`_halt_now` at once. ``controlled`` (a lost
        heartbeat: the drive may still hear us; a limit outlived: it does hear us) starts the supervisor's ramp
        to zero at the last acceleration instead, ended by :meth:`_halt_now`.
        """
        with self._lock:
            if self._fault is None:
                self._fault = text
            if controlled and self._feeding:
                if not self._halting:
                    self._halting = True
                    self._target_rad_s = 0.0
                    accel = self._accel_rad_s2 = self._accel_rad_s2 or self.stop_accel_rad_s2
                    fb = self._feedback()
                    seen = abs(fb[1]) if fb else 0.0
                    self._halt_end_t = (self._clock.now() + max(abs(self._setpoint_rad_s), seen) / accel
                                        + self.cycle_period_s)
                return
            was_feeding, self._feeding, self._halting = self._feeding, False, False
        if was_feeding:
            self._halt_now()

    def _heartbeat_stale(self, now: float) -> float | None:
        """Seconds of silence when beyond heartbeat_timeout_s (None: fresh or never heard)."""
        with self._lock:
            if self._heartbeat_t is not None and now - self._heartbeat_t > self.heartbeat_timeout_s:
                return now - self._heartbeat_t
        return None

    def _check_alive(self) -> None:
        """Raise TableFault (and start the blind halt) when the drive's heartbeat is missing."""
        self._raise_if_fault()
        now = self._clock.now()
        with self._lock:
            hb_t = self._heartbeat_t
        if hb_t is None or now - hb_t > self.heartbeat_timeout_s:
            silent = "ever" if hb_t is None else f"{now - hb_t:.3f} s"
            self._latch_fault(f"{self.where}: no heartbeat for {silent} (limit {self.heartbeat_timeout_s} s)",
                              controlled=True)
            self._raise_if_fault()

    def _start_supervision(self) -> None:
        with self._lock:
            self._motion_t = self._clock.now()
        self._thread = threading.Thread(target=self._supervise, name=f"{type(self).__name__}-supervisor",
                                        daemon=True)
        self._thread.start()

    def _begin_feeding(self) -> None:
        """After the drive entered closed loop at zero rate: start commanding it (called by enable())."""
        with self._lock:
            self._target_rad_s = self._setpoint_rad_s = 0.0
            self._setpoint_t = self._command_t = self._ramp_end_t = self._clock.now()
            self._accel_rad_s2 = None
            self._halting = False
            self._motion_t = self._clock.now()  # motion is counted from here (idle time is not motion)
            self._feeding = True

    def _end_feeding(self) -> None:
        with self._lock:
            self._feeding = self._halting = False

    def _clear_fault(self) -> None:
        """Faults latched before the drive's errors were cleared are history (called by enable())."""
        with self._lock:
            self._fault = None
            self._applied_accel = None

    # ------------------------------------------------------------------ the supervisor
    def _supervise(self) -> None:
        """Re-send the (ramped) setpoint, watch the heartbeat and the limits, run the protocol's cycle."""
        next_cycle = self._clock.now()
        while not self._stop_event.is_set():
            now = self._clock.now()
            silent = self._heartbeat_stale(now)
            with self._lock:
                fault = None
                if silent is not None and self._fault is None:
                    fault = f"{self.where}: no heartbeat for {silent:.3f} s (limit {self.heartbeat_timeout_s} s)"
                feeding = self._feeding
                setpoint = 0.0
                if feeding:
                    setpoint = self._advance_setpoint(now)
                    if fault is None and self._fault is None:
                        fault = self._outlived_limit(now)
                    if self._halting and setpoint == 0.0 and self._halt_done(now):
                        # ramp done: the halt goes out before stop(), waiting on the flag, returns
                        self._feeding = self._halting = feeding = False
                        self._halt_now()
            if fault:
                self._latch_fault(fault, controlled=True)
            elif feeding:
                try:
                    self._send_setpoint(setpoint)
                except DriverError as exc:
                    self._latch_fault(str(exc))
            try:
                self._cycle(now)
            except DriverError as exc:
                self._latch_fault(str(exc))
            # on a schedule, so that sleep overheads do not add up and stretch the ramps
            next_cycle += self.cycle_period_s
            if next_cycle <= self._clock.now():
                next_cycle = self._clock.now() + self.cycle_period_s
            self._clock.sleep(next_cycle - self._clock.now())

    def _halt_done(self, now: float) -> bool:
        """The controlled halt's ramp has had its time; when the drive is heard, also its feedback is at rest
        (a busy host may have sent the ramp late), though never longer than one heartbeat timeout more."""
        if now < self._halt_end_t:
            return False
        fb = self._feedback()
        heard = fb is not None and now - fb[0] <= self.heartbeat_timeout_s
        return not heard or abs(fb[1]) <= self.rest_rate_rad_s or now >= self._halt_end_t + self.heartbeat_timeout_s

    def _outlived_limit(self, now: float) -> str | None:
        """A duration limit passed in motion (called under the lock while feeding)."""
        if self._motion_t is not None:
            if self._target_rad_s != 0.0 or self._setpoint_rad_s != 0.0:
                self._motion_s += max(0.0, now - self._motion_t)
            self._motion_t = now
        lim = self.limits
        if self._target_rad_s != 0.0 and now - self._ramp_end_t > lim.max_segment_s:
            return (f"{self.where}: rate {self._target_rad_s:g} rad/s held {now - self._ramp_end_t:.1f} s without "
                    f"a new command, beyond the limit max_segment {lim.max_segment_s:g} s; table stopped")
        if self._motion_s > lim.max_run_s:
            return (f"{self.where}: {self._motion_s:.1f} s in motion since connect, beyond the limit max_run "
                    f"{lim.max_run_s:g} s; table stopped")
        return None

    def _advance_setpoint(self, now: float) -> float:
        """Host-side ramp toward the target (the whole step when the drive ramps by itself)."""
        if self.drive_ramps or self._accel_rad_s2 is None:
            self._setpoint_rad_s = self._target_rad_s
        else:
            # a feed after a stall (busy host) must not make a big step: beyond two cycle periods the ramp
            # takes longer instead
            step = self._accel_rad_s2 * min(max(0.0, now - self._setpoint_t), 2 * self.cycle_period_s)
            delta = self._target_rad_s - self._setpoint_rad_s
            self._setpoint_rad_s += max(-step, min(step, delta))
        self._setpoint_t = now
        return self._setpoint_rad_s

    # ------------------------------------------------------------------ TurntableDriver
    def set_rate(self, rate_rad_s: float, accel_rad_s2: float) -> None:
        """Command ``rate_rad_s`` reached at ``accel_rad_s2``; refused (LimitExceeded) beyond the limits."""
        rate = self.limits.check_rate(rate_rad_s)
        accel = self.limits.check_accel(accel_rad_s2)
        with self._lock:
            spent = self._motion_s
        if rate != 0.0 and spent >= self.limits.max_run_s:
            raise LimitExceeded(f"{self.where}: {spent:.1f} s in motion since connect, the limit max_run "
                                f"{self.limits.max_run_s:g} s is spent")
        self._raise_if_fault()
        self._command(rate, accel)

    def _command(self, rate: float, accel: float) -> None:
        with self._lock:
            if not self._feeding:
                raise DriverError(f"{self.where}: set_rate() needs enable() first")
        if self.drive_ramps and accel != self._applied_accel:
            self._apply_accel(accel)
            self._applied_accel = accel
        with self._lock:
            now = self._clock.now()
            self._advance_setpoint(now)  # settle the ramp so far under the old limit
            self._target_rad_s, self._accel_rad_s2 = rate, accel
            setpoint = self._advance_setpoint(now)
            fb = self._feedback()
            start = fb[1] if fb else self._setpoint_rad_s
            self._command_t = now
            self._ramp_end_t = now + abs(rate - start) / accel
        self._send_setpoint(setpoint)

    def stop(self, accel_rad_s2: float | None = None, timeout_s: float = 30.0) -> None:
        """Ramp to zero (acceleration clamped into the limits, never refused) and wait until at rest."""
        timeout_s = self.limits.check_timeout(timeout_s, "stop timeout")
        with self._lock:
            halting = self._halting
        if halting:  # let the controlled halt finish (if the drive hears us), then report the fault
            self._wait_for(lambda: not self._halting, timeout_s, "halt after the fault did not end")
        self._raise_if_fault()
        with self._lock:
            feeding = self._feeding
        if not feeding:
            if self._drive_running():
                self._take_over()  # another process left it running (or its watchdog is about to stop it)
            else:
                return  # not powered: nothing drives the table
        accel = self.limits.clamp_accel(accel_rad_s2 or self._accel_rad_s2, self.stop_accel_rad_s2)
        self._command(0.0, accel)
        t_cmd = self._clock.now()

        def at_rest():
            if self._fault:
                return True
            fb = self._feedback()
            return (self._setpoint_rad_s == 0.0 and fb is not None and fb[0] > t_cmd
                    and abs(fb[1]) <= self.rest_rate_rad_s)

        self._wait_for(at_rest, timeout_s, f"table not at rest (|rate| <= {self.rest_rate_rad_s} rad/s)")
        with self._lock:
            halting = self._halting
        if halting:  # the heartbeat went during the stop: finish the ramp blind, then report
            self._wait_for(lambda: not self._halting, timeout_s, "halt after the lost heartbeat did not end")
        self._raise_if_fault()

    def _take_over(self) -> None:
        """Start commanding from the measured rate so that the ramp to zero starts where the table is."""
        with self._lock:
            fb = self._feedback()
            rate = fb[1] if fb else 0.0
            self._target_rad_s = self._setpoint_rad_s = rate
            self._setpoint_t = self._command_t = self._ramp_end_t = self._motion_t = self._clock.now()
            self._on_take_over()
            self._feeding = True

    def emergency_stop(self) -> None:
        self._end_feeding()
        try:
            self._estop_now()
        except Exception:  # noqa: BLE001 - never raises; the drive's watchdog is the last line
            pass

    @property
    def fault(self) -> str | None:
        """The latched fault in words, or None."""
        with self._lock:
            return self._fault

    @property
    def motion_s(self) -> float:
        """Time in motion since connect(), s (what max_run_s bounds)."""
        with self._lock:
            return self._motion_s

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._release()

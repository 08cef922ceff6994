"""Emulated ODrive axis (firmware 0.6.x, or 0.5.x with ``firmware="0.5.6"``) speaking CAN Simple on a python-can bus, moving the simulated shaft.

Independent of ``drivers.odrive_can`` on purpose (its own frame packing, written from protocols.md section 5), so
that a codec mistake in the driver is not mirrored here. What it models:

* axis state machine: IDLE <-> CLOSED_LOOP_CONTROL; an axis error disarms to IDLE and refuses closed loop until
  Clear_Errors; Estop latches ESTOP_REQUESTED;
* velocity control: VEL_RAMP ramps to Input_Vel at ``vel_ramp_rate`` (rev/s^2, settable by RxSdo when
  ``vel_ramp_rate_endpoint`` is given), PASSTHROUGH at the motor's ``max_accel_rad_s2``; the controller is taken
  as tracking perfectly, so the shaft follows the ramp exactly; unpowered (IDLE) the table coasts to rest at
  ``coast_decel_rad_s2`` (bearing friction);
* watchdog: in closed loop, no Set_Input_* (or Set_Axis_State) for ``watchdog_timeout_s`` -> WATCHDOG_TIMER_EXPIRED;
* cyclic Heartbeat and Get_Encoder_Estimates, and answers to RTRs (heartbeat, estimates, version, error);
* firmware: ``firmware="0.6.11"`` (default) answers Get_Version (0x00, protocol 2, hw 4.4.58); ``"0.5.6"`` speaks
  the 0.5 protocol (can-protocol.csv of fw 0.5): 0x00 is CANopen NMT (no Get_Version answer), 0x03/0x04 are
  Get_Motor_Error (u64) / Get_Encoder_Error (u32), no RxSdo; the heartbeat carries the 0.5 axis error (e.g.
  WATCHDOG_TIMER_EXPIRED 0x800, ESTOP_REQUESTED 0x4000, MOTOR_FAILED 0x40), the state, the motor / encoder /
  controller error flags in bytes 5..7 and Trajectory_Done in bit 63;
* faults on request: ``inject_fault("over_current")`` (CURRENT_LIMIT_VIOLATION), ``inject_fault("lost_bus")``
  (the node goes deaf and mute until ``restore_bus()``, as with a pulled cable; its watchdog then expires),
  ``inject_fault("mute")`` (it stops sending but still obeys).

Times (periods, timeouts) are seconds of the duck-typed ``clock`` (``now()``/``sleep()``), so a virtual clock
that runs 50x faster makes them virtual seconds. The shaft (``sim.physics.ShaftTrajectory``) is commanded on the
same time line, so an emulated IMU sampling it sees the motion the driver commanded.
"""

from __future__ import annotations

from drivers.base import WallClock
import math
import struct
import threading
from dataclasses import dataclass

import can

from sim.physics import ShaftTrajectory

TWO_PI = 2.0 * math.pi

# CAN Simple command ids (protocols.md 5)
GET_VERSION, HEARTBEAT, ESTOP, GET_ERROR, RX_SDO = 0x00, 0x01, 0x02, 0x03, 0x04
SET_AXIS_STATE, GET_ENCODER_ESTIMATES, SET_CONTROLLER_MODE = 0x07, 0x09, 0x0B
SET_INPUT_POS, SET_INPUT_VEL, SET_INPUT_TORQUE, CLEAR_ERRORS = 0x0C, 0x0D, 0x0E, 0x18
IDLE, CLOSED_LOOP = 1, 8
CALIBRATION_STATES = {2, 3, 4, 6, 7, 10, 12, 13}
VELOCITY_CONTROL = 2
PASSTHROUGH, VEL_RAMP = 1, 2
PROCEDURE_SUCCESS, PROCEDURE_DISARMED = 0, 3
ERR_CURRENT_LIMIT_VIOLATION = 0x1000
ERR_WATCHDOG_TIMER_EXPIRED = 0x01000000
ERR_ESTOP_REQUESTED = 0x02000000
DISARM_REASONS = {"over_current": ERR_CURRENT_LIMIT_VIOLATION}
# firmware 0.5.x (fw-v0.5.x axis.hpp / motor.hpp): the same events, other bits, and the motor's own error
ERR05_MOTOR_FAILED, ERR05_WATCHDOG_TIMER_EXPIRED, ERR05_ESTOP_REQUESTED = 0x40, 0x800, 0x4000
MOTOR_ERR05_CURRENT_LIMIT_VIOLATION = 0x1000
FIRMWARE_05 = {ERR_CURRENT_LIMIT_VIOLATION: (ERR05_MOTOR_FAILED, MOTOR_ERR05_CURRENT_LIMIT_VIOLATION),
               ERR_WATCHDOG_TIMER_EXPIRED: (ERR05_WATCHDOG_TIMER_EXPIRED, 0),
               ERR_ESTOP_REQUESTED: (ERR05_ESTOP_REQUESTED, 0)}
# endpoint id of axis0.controller.config.vel_ramp_rate in the emulated firmware's flat_endpoints.json (a real
# firmware has its own; the driver takes it as `vel_ramp_rate_endpoint`)
VEL_RAMP_RATE_ENDPOINT = 401


@dataclass(frozen=True)
class DriveSnapshot:
    """What the emulated axis is doing (for tests and the simulated station). Rates in table rad/s."""

    t: float
    axis_state: int
    axis_error: int
    control_mode: int
    input_mode: int
    input_vel_rev_s: float
    rate_rad_s: float
    angle_rad: float
    bus_lost: bool
    disarm_t: float | None = None  # time of the last disarm by an error (clock s)
    silence_at_disarm_s: float | None = None  # time since the last Set_Input_* / Set_Axis_State at that disarm

    @property
    def idle(self) -> bool:
        return self.axis_state == IDLE




class EmulatedODrive:
    """One ODrive axis on ``bus``. ``start()`` begins serving; ``close()`` stops (the bus stays the caller's).

    gear_ratio: motor turns per table turn (the mechanical truth). vel_ramp_rate_rev_s2: the drive's
    ``controller.config.vel_ramp_rate`` (ODrive default 1 rev/s^2). watchdog_timeout_s: 0 disables it.
    heartbeat_period_s / encoder_period_s: cyclic message periods (ODrive defaults 0.1 s / 0.01 s; 0 disables).
    vel_ramp_rate_endpoint: RxSdo endpoint id that sets vel_ramp_rate (None: not settable over CAN).
    """

    def __init__(self, bus: can.BusABC, node: int = 0, clock=None, shaft: ShaftTrajectory | None = None,
                 gear_ratio: float = 1.0, vel_ramp_rate_rev_s2: float = 1.0, watchdog_timeout_s: float = 0.5,
                 heartbeat_period_s: float = 0.1, encoder_period_s: float = 0.01,
                 coast_decel_rad_s2: float = 0.5, max_accel_rad_s2: float = 100.0,
                 vel_ramp_rate_endpoint: int | None = VEL_RAMP_RATE_ENDPOINT, firmware: str = "0.6.11",
                 hardware: tuple[int, int, int] = (4, 4, 58), protocol_version: int = 2):
        self.bus = bus
        self.node = node
        self.clock = clock or WallClock()
        self.shaft = shaft if shaft is not None else ShaftTrajectory(t0_s=self.clock.now())
        self.gear_ratio = float(gear_ratio)
        self.vel_ramp_rate_rev_s2 = float(vel_ramp_rate_rev_s2)
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.encoder_period_s = float(encoder_period_s)
        self.coast_decel_rad_s2 = float(coast_decel_rad_s2)
        self.max_accel_rad_s2 = float(max_accel_rad_s2)
        try:
            self.firmware = tuple(int(x) for x in firmware.split("."))
            assert len(self.firmware) == 3
        except (ValueError, AssertionError):
            raise ValueError(f"firmware must be 'major.minor.revision', got {firmware!r}") from None
        self.fw05 = self.firmware[:2] == (0, 5)
        self.hardware, self.protocol_version = tuple(hardware), int(protocol_version)
        self.vel_ramp_rate_endpoint = None if self.fw05 else vel_ramp_rate_endpoint  # 0.5 has no RxSdo
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._axis_state = IDLE
        self._axis_error = 0
        self._disarm_reason = 0
        self._procedure_result = PROCEDURE_SUCCESS
        self._control_mode = VELOCITY_CONTROL
        self._input_mode = VEL_RAMP
        self._input_vel = 0.0  # rev/s (motor)
        self._last_feed = self.clock.now()
        self._commanded: tuple[float, float] | None = None  # (table rad/s, rad/s^2) last sent to the shaft
        self._shaft_t = self.clock.now()  # time of the last shaft command
        self._bus_lost = False
        self._mute = False
        self._disarm: tuple[float | None, float | None] = (None, None)
        self.frames_received = 0
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "EmulatedODrive":
        self._thread = threading.Thread(target=self._run, name=f"emulated-odrive-{self.node}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ faults on request
    def inject_fault(self, kind: str) -> None:
        """``over_current``: CURRENT_LIMIT_VIOLATION, disarm. ``lost_bus``: stop hearing and sending frames.
        ``mute``: stop sending but keep hearing (a broken TX line: the host loses the heartbeat, the drive obeys)."""
        with self._lock:
            if kind == "lost_bus":
                self._bus_lost = True
            elif kind == "mute":
                self._mute = True
            elif kind in DISARM_REASONS:
                self._error(DISARM_REASONS[kind], self.clock.now())
            else:
                raise ValueError(f"unknown fault {kind!r}; expected 'lost_bus', 'mute' or one of "
                                 f"{sorted(DISARM_REASONS)}")

    def restore_bus(self) -> None:
        with self._lock:
            self._bus_lost = self._mute = False

    def snapshot(self) -> DriveSnapshot:
        with self._lock:
            t = self.clock.now()
            theta, rate, _ = self.shaft.state(t)
            return DriveSnapshot(t, self._axis_state, self._axis_error, self._control_mode, self._input_mode,
                                 self._input_vel, rate, theta, self._bus_lost, *self._disarm)

    # ------------------------------------------------------------------ motion
    def _table_rad_s(self, rev_s: float) -> float:
        return rev_s * TWO_PI / self.gear_ratio

    def _command_shaft(self, t: float) -> None:
        """Bring the shaft command in line with the axis state (called under the lock on every change)."""
        if self._axis_state == CLOSED_LOOP and self._control_mode == VELOCITY_CONTROL:
            rate = self._table_rad_s(self._input_vel)
            if self._input_mode == VEL_RAMP:
                accel = abs(self._table_rad_s(self.vel_ramp_rate_rev_s2))
            else:
                accel = self.max_accel_rad_s2
        else:  # unpowered: coasts to rest
            rate, accel = 0.0, self.coast_decel_rad_s2
        if self._commanded != (rate, accel):
            self._shaft_t = max(t, self._shaft_t)  # the shaft takes commands in time order only
            self.shaft.command_rate(self._shaft_t, rate, accel)
            self._commanded = (rate, accel)

    def _error(self, bit: int, t: float) -> None:
        self._axis_error |= bit
        self._disarm_reason = bit
        self._disarm = (t, t - self._last_feed)
        if self._axis_state == CLOSED_LOOP:
            self._procedure_result = PROCEDURE_DISARMED
        self._axis_state = IDLE
        self._command_shaft(t)

    def _check_watchdog(self, t: float) -> None:
        if (self.watchdog_timeout_s > 0 and self._axis_state == CLOSED_LOOP
                and t - self._last_feed > self.watchdog_timeout_s):
            # at detection time, not at the deadline: an emulated IMU may have sampled the shaft up to now
            self._error(ERR_WATCHDOG_TIMER_EXPIRED, t)

    # ------------------------------------------------------------------ frames
    def _frame(self, cmd: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=self.node << 5 | cmd, is_extended_id=False, data=data)

    def _errors_05(self) -> tuple[int, int]:
        """(0.5 axis error, 0.5 motor error) for the 0.6 error bits set."""
        axis = motor = 0
        for bit, (axis_bit, motor_bit) in FIRMWARE_05.items():
            if self._axis_error & bit:
                axis, motor = axis | axis_bit, motor | motor_bit
        return axis, motor

    def _heartbeat(self) -> can.Message:
        if self.fw05:  # axis error u32, state u8, motor/encoder/controller flags, Trajectory_Done bit 63
            axis, motor = self._errors_05()
            return self._frame(HEARTBEAT, struct.pack("<IBBBB", axis, self._axis_state, 1 if motor else 0, 0,
                                                      0x80))  # no trajectory running: done
        return self._frame(HEARTBEAT, struct.pack("<IBBBB", self._axis_error, self._axis_state,
                                                  self._procedure_result, 0, 0))  # no trajectory

    def _estimates(self, t: float) -> can.Message:
        theta, rate, _ = self.shaft.state(t)
        pos_rev = theta / TWO_PI * self.gear_ratio
        vel_rev_s = rate / TWO_PI * self.gear_ratio
        return self._frame(GET_ENCODER_ESTIMATES, struct.pack("<ff", pos_rev, vel_rev_s))

    def _send(self, frames: list[can.Message]) -> None:
        if self._mute:
            return
        for frame in frames:
            try:
                self.bus.send(frame)
            except can.CanError:
                pass  # a real drive does not stop for a full TX queue

    def _on_frame(self, msg: can.Message) -> None:
        """Handle one received frame (called by the serving thread, in arrival order)."""
        if msg.is_extended_id or msg.is_error_frame or msg.arbitration_id >> 5 != self.node:
            return
        cmd, data = msg.arbitration_id & 0x1F, bytes(msg.data)
        replies: list[can.Message] = []
        with self._lock:
            if self._bus_lost:
                return
            self.frames_received += 1
            t = self.clock.now()
            if msg.is_remote_frame:
                replies = self._answer_rtr(cmd, t)
            else:
                self._handle(cmd, data, t)
        self._send(replies)

    def _answer_rtr(self, cmd: int, t: float) -> list[can.Message]:
        if cmd == HEARTBEAT:
            return [self._heartbeat()]
        if cmd == GET_ENCODER_ESTIMATES:
            return [self._estimates(t)]
        if self.fw05:
            if cmd == GET_ERROR:  # 0.5: Get_Motor_Error, u64
                return [self._frame(GET_ERROR, struct.pack("<Q", self._errors_05()[1]))]
            if cmd == RX_SDO:  # 0.5: Get_Encoder_Error, u32
                return [self._frame(RX_SDO, struct.pack("<I", 0))]
            return []  # 0x00 is CANopen NMT in 0.5: no Get_Version
        if cmd == GET_VERSION:  # protocol, hw major/minor/variant, fw major/minor/revision, unreleased
            return [self._frame(GET_VERSION, bytes([self.protocol_version, *self.hardware, *self.firmware, 0]))]
        if cmd == GET_ERROR:
            return [self._frame(GET_ERROR, struct.pack("<II", self._axis_error, self._disarm_reason))]
        return []

    def _handle(self, cmd: int, data: bytes, t: float) -> None:
        if cmd == SET_INPUT_VEL and len(data) >= 4:
            self._last_feed = t
            (vel,) = struct.unpack_from("<f", data)
            if math.isfinite(vel):
                self._input_vel = vel
        elif cmd in (SET_INPUT_POS, SET_INPUT_TORQUE):
            self._last_feed = t  # fed, though this velocity-only emulator ignores the value
        elif cmd == SET_AXIS_STATE and len(data) >= 4:
            self._last_feed = t
            (requested,) = struct.unpack_from("<I", data)
            if requested == IDLE:
                self._axis_state = IDLE
            elif requested == CLOSED_LOOP:
                if self._axis_error:
                    self._procedure_result = PROCEDURE_DISARMED
                else:
                    self._axis_state = CLOSED_LOOP
                    self._procedure_result = PROCEDURE_SUCCESS
            elif requested in CALIBRATION_STATES:
                self._axis_state, self._procedure_result = IDLE, PROCEDURE_SUCCESS  # calibrated at once
        elif cmd == SET_CONTROLLER_MODE and len(data) >= 8:
            self._control_mode, self._input_mode = struct.unpack_from("<II", data)
        elif cmd == ESTOP:
            self._error(ERR_ESTOP_REQUESTED, t)
        elif cmd == CLEAR_ERRORS:
            self._axis_error = 0
            self._procedure_result = PROCEDURE_SUCCESS
        elif cmd == RX_SDO and len(data) >= 8 and not self.fw05:
            opcode, endpoint, _reserved, value = struct.unpack_from("<BHBf", data)
            if opcode == 1 and endpoint == self.vel_ramp_rate_endpoint and value > 0:
                self.vel_ramp_rate_rev_s2 = value
        self._command_shaft(t)

    def _run(self) -> None:
        """One thread receives and serves: every frame already queued is handled before the watchdog is judged,
        so a busy host process (ours) cannot pass for a silent driver."""
        speed = float(getattr(self.clock, "speed", 1.0))  # clock s per wall s, to bound bus.recv's wall timeout
        t0 = self.clock.now()
        next_hb = t0 if self.heartbeat_period_s > 0 else math.inf
        next_enc = t0 if self.encoder_period_s > 0 else math.inf
        wake = t0
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=min(max(wake - self.clock.now(), 0.0) / speed, 0.05))
                while msg is not None:
                    self._on_frame(msg)
                    msg = self.bus.recv(timeout=0.0)
            except can.CanError:
                pass  # the bus went away; the watchdog below does what a drive does then
            t = self.clock.now()
            frames: list[can.Message] = []
            with self._lock:
                self._check_watchdog(t)
                if t >= next_hb:
                    frames.append(self._heartbeat())
                    next_hb += self.heartbeat_period_s
                    if next_hb <= t:  # fell behind (slow host): skip, do not burst
                        next_hb = t + self.heartbeat_period_s
                if t >= next_enc:
                    frames.append(self._estimates(t))
                    next_enc += self.encoder_period_s
                    if next_enc <= t:
                        next_enc = t + self.encoder_period_s
                wake = min(next_hb, next_enc)
                if self.watchdog_timeout_s > 0 and self._axis_state == CLOSED_LOOP:
                    wake = min(wake, self._last_feed + self.watchdog_timeout_s)
                lost = self._bus_lost
            if not lost:
                self._send(frames)

"""Turntable motor on an ODrive (firmware 0.6.x) speaking CAN Simple, over python-can.

Wire facts: protocols.md section 5. Every frame has the 11-bit id ``node << 5 | cmd``; payloads are little-endian,
floats f32 in motor turns (rev) and rev/s. The table angle is ``pos_rev * 2 pi / gear_ratio``.

Safety design (issue 6): the drive's own watchdog is configured (over USB, ``axis.config.watchdog_timeout``) to
disarm the axis when Set_Input_* stops arriving. This driver re-sends Set_Input_Vel every ``feed_period_s`` from a
supervision thread, so a dead benchctl (SIGKILL, crash, cable) stops the motor within the drive's timeout. The same
thread supervises the heartbeat: an axis error, an unexpected fall out of closed loop, or no heartbeat for
``heartbeat_timeout_s`` latches a fault and every later call raises :class:`TableFault`. After an axis error the
driver commands zero and idle at once (the drive has disarmed anyway); after a lost heartbeat it keeps feeding a
ramp to zero and then commands idle (the drive may still hear us), and ``stop()`` waits for that before it raises.

The supervision (command thread, fault latch, heartbeat watch, blind halt, limits, close) is the shared
:class:`drivers.table_base.SupervisedTable`; this module is the CAN Simple wire protocol under it.

Acceleration limit: CAN Simple has no message for ``controller.config.vel_ramp_rate``. When the firmware's endpoint
id of that property is given (``vel_ramp_rate_endpoint``, from the firmware's flat_endpoints.json), it is written
with RxSdo and the drive ramps by itself (exact). Otherwise the driver ramps the setpoint on the host, advancing it
by ``accel * dt`` at every feed (dt capped at two feed periods, so a stalled host slows the ramp rather than
steepening it); the drive's VEL_RAMP rate then only caps the steps. The limit holds over the whole ramp and, over
any window w, on average within accel * (w + 2 p) / w (p: feed period).
"""

from __future__ import annotations

import dataclasses
import math
import threading

import can

from drivers.base import Deadline, DriverError, DriverTimeout, TableFault, TableLimits, TableState
from drivers.table_base import SupervisedTable
from drivers.odrive_protocol import (  # noqa: F401 - the codec, re-exported for callers of this module
    AXIS_ERRORS_05, AXIS_STATE_CLOSED_LOOP_CONTROL, AXIS_STATE_IDLE, AXIS_STATE_NAMES, AXIS_STATE_NAMES_05,
    CMD_CLEAR_ERRORS, CMD_ESTOP, CMD_GET_ENCODER_ESTIMATES, CMD_GET_ERROR, CMD_GET_VERSION, CMD_HEARTBEAT,
    CMD_RX_SDO, CMD_SET_AXIS_STATE, CMD_SET_CONTROLLER_MODE, CMD_SET_INPUT_VEL, CONTROL_MODE_VELOCITY,
    INPUT_MODE_VEL_RAMP, ODRIVE_ERRORS, PROCEDURE_RESULTS, SDO_OPCODE_WRITE, Firmware, Heartbeat, arbitration_id,
    decode_encoder_estimates, decode_heartbeat, decode_version, encode_clear_errors, encode_rx_sdo_write_f32,
    encode_set_axis_state, encode_set_controller_mode, encode_set_input_vel, error_names, heartbeat_fits_05,
    split_id)

TWO_PI = 2.0 * math.pi



# ----------------------------------------------------------------------------------------------- driver
class ODriveCanTable(SupervisedTable):
    """Rate-controlled turntable on one ODrive axis (supervision and limits: :class:`SupervisedTable`).

    interface/channel/bitrate: python-can bus (ignored when ``bus`` is given; then the caller owns the bus).
    node: CAN node id of the axis. gear_ratio: motor turns per table turn. clock: ``now()``/``sleep()`` in s
    (a virtual clock makes every period and timeout below virtual seconds). limits: the station's TableLimits
    (None: ``default_limits``, at the motor the firmware's default vel_limit of 2 turn/s). heartbeat_timeout_s:
    longest silence accepted from the drive (its heartbeat comes every 0.1 s by default; the default 1 s leaves
    room for a busy host or serial adapter, the drive's own watchdog covers the other direction). feed_period_s:
    re-send period of Set_Input_Vel; must be well below the drive's watchdog timeout. rest_rate_rad_s: |rate|
    under which the table counts as at rest. max_rate_rad_s: a tighter host limit on |rate| (None: the limits').
    stop_accel_rad_s2: deceleration of a stop when no acceleration was ever commanded (e.g. taking over a
    drive another process left spinning).
    vel_ramp_rate_endpoint: firmware endpoint id of ``axis0.controller.config.vel_ramp_rate`` (see module doc;
    firmware 0.5 has no RxSdo: there the host ramps). bus_kwargs: extra keyword arguments for ``can.Bus`` (e.g.
    ``sleep_after_open`` for slcan). firmware: "auto" identifies it at connect() (Get_Version, else the
    heartbeat layout), "0.5" / "0.6" states it; anything but 0.5.x and 0.6.x is refused by name before a single
    command that moves.
    """

    # ODrive's default controller.config.vel_limit is 2 turn/s at the motor: 4 pi rad/s of a direct drive
    default_limits = TableLimits(max_rate_rad_s=4 * math.pi)

    def __init__(self, interface: str = "virtual", channel: str = "bench", bitrate: int | None = None,
                 node: int = 0, gear_ratio: float = 1.0, bus: can.BusABC | None = None, clock=None,
                 limits: TableLimits | dict | None = None,
                 heartbeat_timeout_s: float = 1.0, feed_period_s: float = 0.05, connect_timeout_s: float = 2.0,
                 estimate_max_age_s: float = 0.1, rest_rate_rad_s: float = 0.01,
                 max_rate_rad_s: float | None = None, stop_accel_rad_s2: float = 1.0,
                 vel_ramp_rate_endpoint: int | None = None, bus_kwargs: dict | None = None,
                 firmware: str = "auto"):
        arbitration_id(node, 0)  # validates the node id
        if firmware not in ("auto", "0.5", "0.6"):
            raise ValueError(f"firmware must be 'auto', '0.5' or '0.6', got {firmware!r}")
        if not gear_ratio or not math.isfinite(gear_ratio):
            raise ValueError(f"gear_ratio must be a finite non-zero number of motor turns per table turn, "
                             f"got {gear_ratio}")
        if limits is None:
            d = self.default_limits
            limits = TableLimits(max_rate_rad_s=d.max_rate_rad_s / abs(gear_ratio), max_accel_rad_s2=d.max_accel_rad_s2,
                                 min_accel_rad_s2=d.min_accel_rad_s2, max_segment_s=d.max_segment_s,
                                 max_run_s=d.max_run_s)
        limits = _tighter_rate(TableLimits.coerce(limits), max_rate_rad_s)
        super().__init__(clock=clock, limits=limits, heartbeat_timeout_s=heartbeat_timeout_s,
                         cycle_period_s=feed_period_s, connect_timeout_s=connect_timeout_s,
                         rest_rate_rad_s=rest_rate_rad_s, stop_accel_rad_s2=stop_accel_rad_s2,
                         drive_ramps=vel_ramp_rate_endpoint is not None)
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.node = node
        self.gear_ratio = float(gear_ratio)
        self.feed_period_s = self.cycle_period_s
        self.estimate_max_age_s = float(estimate_max_age_s)
        self.max_rate_rad_s = self.limits.max_rate_rad_s
        self.vel_ramp_rate_endpoint = vel_ramp_rate_endpoint
        self._bus_kwargs = dict(bus_kwargs or {})
        self._bus = bus
        self._own_bus = bus is None
        self._notifier: can.Notifier | None = None
        self._send_lock = threading.Lock()
        # drive feedback
        self._heartbeat: Heartbeat | None = None
        self._estimate: tuple[float, float] | None = None  # pos rev, vel rev/s
        self._estimate_t: float | None = None
        self._seen_closed_loop = False
        self._firmware_option = firmware
        self._firmware: Firmware | None = None  # known after connect(); heartbeats are judged only then
        self._version_reply: Firmware | None = None

    # ------------------------------------------------------------------ plumbing
    @property
    def where(self) -> str:
        return f"ODrive node {self.node} on {self.interface}:{self.channel}"

    def _send(self, cmd: int, data: bytes = b"", remote: bool = False) -> None:
        msg = can.Message(arbitration_id=arbitration_id(self.node, cmd), is_extended_id=False,
                          data=b"" if remote else data, dlc=8 if remote else len(data), is_remote_frame=remote)
        if self._bus is None:
            raise DriverError(f"{self.where}: not connected")
        with self._send_lock:
            try:
                # a serial adapter may stall under load; longer than the heartbeat timeout is a fault anyway
                self._bus.send(msg, timeout=self.heartbeat_timeout_s)
            except can.CanError as exc:
                raise DriverError(f"{self.where}: sending cmd 0x{cmd:02x} failed: {exc}") from exc

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        node, cmd = split_id(msg.arbitration_id)
        if node != self.node:
            return
        now = self._clock.now()
        try:
            if cmd == CMD_HEARTBEAT:
                with self._lock:
                    fw = self._firmware
                    hb = decode_heartbeat(msg.data, fw05=fw is not None and fw.fw05)
                    self._heartbeat = hb
                    self._heard(now)
                    if fw is not None:
                        self._check_heartbeat(hb)
            elif cmd == CMD_GET_VERSION and len(msg.data) == 8:
                # a 0.5 drive never sends on cmd 0 (CANopen NMT there): a late answer corrects the identification
                reply = decode_version(msg.data)
                with self._lock:
                    self._version_reply = reply
                    late = self._firmware is not None and self._firmware.fw05
                    if late:
                        self._firmware = reply
                if late and not reply.supported:
                    self._latch_fault(f"{self.where}: ODrive firmware {reply} is not supported (its Get_Version "
                                      f"answer came late); benchctl speaks CAN Simple of firmware 0.5.x and 0.6.x")
            elif cmd == CMD_GET_ENCODER_ESTIMATES:
                est = decode_encoder_estimates(msg.data)
                with self._lock:
                    self._estimate, self._estimate_t = est, now
        except ValueError as exc:
            self._latch_fault(f"{self.where}: malformed frame 0x{msg.arbitration_id:03x}: {exc}")

    def _state_name(self, state: int) -> str:
        names = AXIS_STATE_NAMES_05 if self._firmware is not None and self._firmware.fw05 else AXIS_STATE_NAMES
        return names.get(state, f"state {state}")

    def _errors_in_words(self, hb: Heartbeat) -> str | None:
        """The heartbeat's errors in the firmware's own names, or None."""
        fw05 = self._firmware is not None and self._firmware.fw05
        flags = [name for name, on in (("motor", hb.motor_error), ("encoder", hb.encoder_error),
                                       ("controller", hb.controller_error)) if on]
        if not hb.axis_error and not flags:
            return None
        text = f"{error_names(hb.axis_error, AXIS_ERRORS_05 if fw05 else ODRIVE_ERRORS)} (0x{hb.axis_error:08x})"
        if flags:
            text += f", {' and '.join(flags)} error flag{'s' if len(flags) > 1 else ''} set"
        return text

    def _check_heartbeat(self, hb: Heartbeat) -> None:
        errors = self._errors_in_words(hb)
        if errors:
            self._latch_fault(f"{self.where}: axis error {errors}, axis state {self._state_name(hb.axis_state)}")
        elif self._feeding:
            if hb.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL:
                self._seen_closed_loop = True
            elif self._seen_closed_loop:
                self._latch_fault(f"{self.where}: drive left closed loop without an error "
                                  f"(now {self._state_name(hb.axis_state)})")

    def _identify(self) -> Firmware:
        """The drive's firmware: Get_Version (0.6), else a heartbeat of the 0.5 layout; refused otherwise."""
        if self._firmware_option == "0.5":
            return Firmware(None)
        reply = None
        deadline = Deadline(self._clock, min(self.connect_timeout_s, 1.0), min_wall_s=0.5)
        for _ in range(2):  # one retry: an RTR may be lost on a busy serial adapter
            self._send(CMD_GET_VERSION, remote=True)
            retry_at = Deadline(self._clock, min(self.connect_timeout_s, 0.5), min_wall_s=0.25)
            while reply is None and not retry_at.expired() and not deadline.expired():
                self._clock.sleep(self.cycle_period_s / 4)
                with self._lock:
                    reply = self._version_reply
            if reply is not None:
                break
        if reply is not None:
            if not reply.supported:
                raise DriverError(f"{self.where}: ODrive firmware {reply} is not supported; benchctl speaks CAN "
                                  f"Simple of firmware 0.5.x and 0.6.x")
            return reply
        if self._firmware_option == "0.6":
            raise DriverError(f"{self.where}: no Get_Version answer from a drive stated to run firmware 0.6")
        with self._lock:
            hb = self._heartbeat  # the latest, heard during the wait
        if not heartbeat_fits_05(hb.raw):
            raise DriverError(f"{self.where}: no Get_Version answer (not firmware 0.6) and a heartbeat "
                              f"{hb.raw.hex(' ')} that is not of the 0.5 layout either; firmware not supported")
        return Firmware(None)

    def _to_motor(self, rad_s: float) -> float:
        return rad_s / TWO_PI * self.gear_ratio

    def _to_table(self, rev: float) -> float:
        return rev * TWO_PI / self.gear_ratio

    # ------------------------------------------------------------------ SupervisedTable hooks
    def _send_setpoint(self, rate_rad_s: float) -> None:
        self._send(CMD_SET_INPUT_VEL, encode_set_input_vel(self._to_motor(rate_rad_s)))

    def _halt_now(self) -> None:
        for cmd, data in ((CMD_SET_INPUT_VEL, encode_set_input_vel(0.0)),
                          (CMD_SET_AXIS_STATE, encode_set_axis_state(AXIS_STATE_IDLE))):
            try:
                self._send(cmd, data)
            except DriverError:
                pass

    def _estop_now(self) -> None:
        try:
            self._send(CMD_ESTOP)
        except DriverError:
            pass
        self._halt_now()

    def _feedback(self) -> tuple[float, float] | None:
        if self._estimate is None:
            return None
        return self._estimate_t, self._to_table(self._estimate[1])

    def _drive_running(self) -> bool:
        with self._lock:
            hb = self._heartbeat
        return hb is not None and hb.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL

    def _on_take_over(self) -> None:
        self._seen_closed_loop = True

    def _apply_accel(self, accel_rad_s2: float) -> None:
        self._send(CMD_RX_SDO, encode_rx_sdo_write_f32(self.vel_ramp_rate_endpoint, abs(self._to_motor(accel_rad_s2))))

    def _release(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()

    # ------------------------------------------------------------------ TurntableDriver
    def connect(self) -> None:
        if self._bus is None:
            kwargs = dict(self._bus_kwargs)
            if self.bitrate is not None:
                kwargs["bitrate"] = self.bitrate
            try:
                self._bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
            except (can.CanError, OSError, ValueError) as exc:
                raise DriverError(f"cannot open CAN bus {self.interface}:{self.channel}: {exc}") from exc
        self._notifier = can.Notifier(self._bus, [self._on_message], timeout=0.05)
        self._send(CMD_HEARTBEAT, remote=True)
        self._wait_for(lambda: self._heartbeat is not None, self.connect_timeout_s, "no heartbeat")
        fw = self._identify()
        with self._lock:
            self._firmware = fw
            if fw.fw05 and self.drive_ramps:
                self.drive_ramps = False  # 0x04 is Get_Encoder_Error in 0.5, not RxSdo: the host ramps
                self.vel_ramp_rate_endpoint = None
            if self._heartbeat is not None:  # judged with the right tables now
                self._heartbeat = hb = decode_heartbeat(self._heartbeat.raw, fw05=fw.fw05)
                self._check_heartbeat(hb)
        self._send(CMD_GET_ENCODER_ESTIMATES, remote=True)
        self._start_supervision()

    def enable(self) -> None:
        if self._heartbeat is None:
            raise DriverError(f"{self.where}: enable() before connect()")
        if not self._firmware.supported:
            raise DriverError(f"{self.where}: ODrive firmware {self._firmware} is not supported; benchctl speaks CAN "
                              f"Simple of firmware 0.5.x and 0.6.x")
        self._end_feeding()
        t_clear = self._clock.now()
        self._send(CMD_CLEAR_ERRORS, encode_clear_errors())
        self._send(CMD_HEARTBEAT, remote=True)
        try:
            self._wait_for(lambda: self._heartbeat_t > t_clear and self._errors_in_words(self._heartbeat) is None,
                           self.connect_timeout_s, "axis errors did not clear")
        except DriverTimeout:
            raise TableFault(f"{self.where}: Clear_Errors did not clear axis error "
                             f"{self._errors_in_words(self._heartbeat)} within {self.connect_timeout_s} s") from None
        self._clear_fault()
        self._send(CMD_SET_CONTROLLER_MODE, encode_set_controller_mode(CONTROL_MODE_VELOCITY, INPUT_MODE_VEL_RAMP))
        self._send(CMD_SET_INPUT_VEL, encode_set_input_vel(0.0))
        self._send(CMD_SET_AXIS_STATE, encode_set_axis_state(AXIS_STATE_CLOSED_LOOP_CONTROL))
        with self._lock:
            self._seen_closed_loop = False
            enable_t = self._clock.now()
        self._begin_feeding()
        try:
            self._wait_for(lambda: self._fault or (self._heartbeat.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL
                                                    and self._heartbeat_t >= enable_t),
                           self.connect_timeout_s, "drive did not enter CLOSED_LOOP_CONTROL")
        except DriverTimeout:
            self._latch_fault(f"{self.where}: drive did not enter CLOSED_LOOP_CONTROL "
                              f"(state {self._state_name(self._heartbeat.axis_state)})")
        self._raise_if_fault()

    def disable(self) -> None:
        self._end_feeding()
        t_cmd = self._clock.now()
        self._send(CMD_SET_INPUT_VEL, encode_set_input_vel(0.0))
        self._send(CMD_SET_AXIS_STATE, encode_set_axis_state(AXIS_STATE_IDLE))
        self._send(CMD_HEARTBEAT, remote=True)  # ask rather than wait up to a heartbeat period
        self._wait_for(lambda: self._heartbeat_t is not None and self._heartbeat_t > t_cmd
                       and self._heartbeat.axis_state == AXIS_STATE_IDLE,
                       self.heartbeat_timeout_s + self.connect_timeout_s, "drive did not report IDLE")

    def state(self) -> TableState:
        self._check_alive()
        now = self._clock.now()
        with self._lock:
            est_t = self._estimate_t
        if est_t is None or now - est_t > self.estimate_max_age_s:
            self._send(CMD_GET_ENCODER_ESTIMATES, remote=True)
            self._wait_for(lambda: self._fault or (self._estimate_t is not None and self._estimate_t > now),
                           self.heartbeat_timeout_s + self.feed_period_s, "no encoder estimates")
            self._raise_if_fault()  # the drive fell silent altogether (the supervisor saw the heartbeat go)
        with self._lock:
            pos, vel = self._estimate
            hb = self._heartbeat
            t = self._estimate_t
        return TableState(t=t, angle_rad=self._to_table(pos), rate_rad_s=self._to_table(vel),
                          enabled=hb.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL, fault=self._errors_in_words(hb))

    @property
    def firmware(self) -> Firmware | None:
        """The drive's firmware, identified at connect()."""
        with self._lock:
            return self._firmware

    def heartbeat(self) -> Heartbeat | None:
        """The latest heartbeat (None before the first)."""
        with self._lock:
            return self._heartbeat


def _tighter_rate(limits: TableLimits, max_rate_rad_s: float | None) -> TableLimits:
    """``limits`` with max_rate lowered to ``max_rate_rad_s`` (a driver option kept for old station files)."""
    if max_rate_rad_s is None or max_rate_rad_s >= limits.max_rate_rad_s:
        return limits
    return dataclasses.replace(limits, max_rate_rad_s=max_rate_rad_s)

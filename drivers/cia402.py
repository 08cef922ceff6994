"""Turntable motor on a CiA 402 drive over CANopen, in profile velocity mode, with the ``canopen`` library.

Wire facts: protocols.md section 6. The driver uses canopen's Network (SDO client, NMT, EMCY, heartbeat) and its
CiA 402 statusword table (``canopen.profiles.p402.State402``); it walks the controlword state machine itself on
the duck-typed clock so that every wait is bounded and a refusal names the state the drive is stuck in.

Feedback is polled by SDO (statusword 0x6041, velocity actual 0x606C, position actual 0x6064) every
``poll_period_s``: any drive answers that without PDO commissioning. Velocity and position are in drive user
units; ``units_per_rev`` says how many user units make one motor revolution (so velocity units/s per rev/s,
acceleration units/s^2 per rev/s^2). Position actual is an i32 and is unwrapped.

Safety: the driver produces a heartbeat (``0x700 + host_node``) from its supervision thread and, on enable, writes
the drive's heartbeat consumer 0x1016:1 so that the drive faults (and brakes) by itself when benchctl dies. A drive
fault (statusword FAULT, an EMCY), or no drive heartbeat for ``heartbeat_timeout_s``, latches a TableFault.
"""

from __future__ import annotations

import math
import threading

import can
import canopen
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.base import WallClock, DriverError, DriverTimeout, TableFault, TableLimits, TableState, TurntableDriver

TWO_PI = 2.0 * math.pi
CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_DISPLAY, SUPPORTED_MODES = 0x6060, 0x6061, 0x6502
TARGET_VELOCITY, VELOCITY_ACTUAL, POSITION_ACTUAL = 0x60FF, 0x606C, 0x6064
PROFILE_ACCEL, PROFILE_DECEL, QUICK_STOP_DECEL = 0x6083, 0x6084, 0x6085
ERROR_CODE, CONSUMER_HEARTBEAT = 0x603F, 0x1016
PROFILE_VELOCITY_MODE = 3
PV_SUPPORTED_BIT = 1 << 2  # 0x6502 bit 2: pv
CW_FAULT_RESET = 0x0080


def statusword_state(sw: int) -> str:
    """CiA 402 state named by a statusword (canopen's mask table)."""
    for name, (mask, value) in State402.SW_MASK.items():
        if sw & mask == value:
            return name
    return f"UNKNOWN (0x{sw:04x})"


def _od() -> canopen.ObjectDictionary:
    """The objects this driver touches, with their CiA 402 types (no EDS needed)."""
    from canopen.objectdictionary import ODRecord, ODVariable, datatypes as dt

    od = canopen.ObjectDictionary()
    for index, name, kind in [
        (CONTROLWORD, "Controlword", dt.UNSIGNED16), (STATUSWORD, "Statusword", dt.UNSIGNED16),
        (MODES_OF_OPERATION, "Modes of operation", dt.INTEGER8),
        (MODES_DISPLAY, "Modes of operation display", dt.INTEGER8),
        (SUPPORTED_MODES, "Supported drive modes", dt.UNSIGNED32),
        (TARGET_VELOCITY, "Target velocity", dt.INTEGER32), (VELOCITY_ACTUAL, "Velocity actual value", dt.INTEGER32),
        (POSITION_ACTUAL, "Position actual value", dt.INTEGER32),
        (PROFILE_ACCEL, "Profile acceleration", dt.UNSIGNED32), (PROFILE_DECEL, "Profile deceleration", dt.UNSIGNED32),
        (QUICK_STOP_DECEL, "Quick stop deceleration", dt.UNSIGNED32), (ERROR_CODE, "Error code", dt.UNSIGNED16),
    ]:
        var = ODVariable(name, index)
        var.data_type = kind
        var.access_type = "rw"
        od.add_object(var)
    rec = ODRecord("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    for sub, name, kind in [(0, "Number of entries", dt.UNSIGNED8), (1, "Consumer heartbeat time 1", dt.UNSIGNED32)]:
        var = ODVariable(name, CONSUMER_HEARTBEAT, sub)
        var.data_type = kind
        var.access_type = "rw"
        rec.add_member(var)
    od.add_object(rec)
    return od




class Cia402Table(TurntableDriver):
    """Rate-controlled turntable on a CiA 402 drive (profile velocity mode).

    node: the drive's CANopen node id. gear_ratio: motor revolutions per table revolution. units_per_rev: drive
    user units per motor revolution. host_node: node id of the heartbeat this driver produces.
    host_heartbeat_period_s: its period. drive_consumer_timeout_s: written to the drive's 0x1016:1 on enable
    (None: leave the drive's own setting). sdo_timeout_s: wait for each SDO answer (one retry). Other arguments as :class:`drivers.odrive_can.ODriveCanTable`.
    """

    def __init__(self, interface: str = "virtual", channel: str = "bench", bitrate: int | None = None,
                 node: int = 1, gear_ratio: float = 1.0, bus: can.BusABC | None = None, clock=None,
                 units_per_rev: int = 65536, host_node: int = 127, host_heartbeat_period_s: float = 0.05,
                 drive_consumer_timeout_s: float | None = 0.5, heartbeat_timeout_s: float = 1.0,
                 poll_period_s: float = 0.02, connect_timeout_s: float = 2.0, sdo_timeout_s: float = 0.5,
                 rest_rate_rad_s: float = 0.01, max_rate_rad_s: float | None = None,
                 stop_accel_rad_s2: float = 1.0, bus_kwargs: dict | None = None,
                 limits: TableLimits | dict | None = None):
        self.limits = TableLimits.coerce(limits) if limits is not None else TableLimits()
        if not 1 <= node <= 127 or not 1 <= host_node <= 127 or node == host_node:
            raise ValueError(f"CANopen node ids must be 1..127 and differ: drive {node}, host {host_node}")
        if not gear_ratio or not math.isfinite(gear_ratio):
            raise ValueError(f"gear_ratio must be a finite non-zero number, got {gear_ratio}")
        if units_per_rev <= 0:
            raise ValueError(f"units_per_rev must be > 0 user units per motor revolution, got {units_per_rev}")
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.node, self.host_node = node, host_node
        self.gear_ratio = float(gear_ratio)
        self.units_per_rev = int(units_per_rev)
        self.host_heartbeat_period_s = float(host_heartbeat_period_s)
        self.drive_consumer_timeout_s = drive_consumer_timeout_s
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.poll_period_s = float(poll_period_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.sdo_timeout_s = float(sdo_timeout_s)
        self.rest_rate_rad_s = float(rest_rate_rad_s)
        self.max_rate_rad_s = max_rate_rad_s
        self.stop_accel_rad_s2 = float(stop_accel_rad_s2)
        self._bus_kwargs = dict(bus_kwargs or {})
        self._clock = clock or WallClock()
        self._bus = bus
        self._own_bus = bus is None
        self._network: canopen.Network | None = None
        self._drive: canopen.BaseNode402 | None = None
        self._lock = threading.RLock()
        self._sdo_lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._hb_thread: threading.Thread | None = None
        self._heartbeat_t: float | None = None
        self._nmt_state: int | None = None
        self._statusword: int | None = None
        self._velocity: int | None = None
        self._position_raw: int | None = None
        self._position_units = 0  # unwrapped
        self._feedback_t: float | None = None
        self._accel_rad_s2: float | None = None
        self._target_rad_s = 0.0
        self._enabled_by_us = False
        self._halt_pending = False
        self._fault: str | None = None
        self._closed = False

    @property
    def where(self) -> str:
        return f"CiA 402 node {self.node} on {self.interface}:{self.channel}"

    # ------------------------------------------------------------------ units
    def _to_units(self, table_rad: float) -> float:
        return table_rad / TWO_PI * self.gear_ratio * self.units_per_rev

    def _to_table(self, units: float) -> float:
        return units / self.units_per_rev / self.gear_ratio * TWO_PI

    # ------------------------------------------------------------------ plumbing
    def _sdo_read(self, index: int, sub: int | None = None) -> int:
        with self._sdo_lock:
            try:
                obj = self._drive.sdo[index] if sub is None else self._drive.sdo[index][sub]
                return obj.raw
            except (SdoCommunicationError, SdoAbortedError, can.CanError) as exc:
                raise DriverError(f"{self.where}: SDO read 0x{index:04x} failed: {exc}") from exc

    def _sdo_write(self, index: int, value: int, sub: int | None = None) -> None:
        with self._sdo_lock:
            try:
                obj = self._drive.sdo[index] if sub is None else self._drive.sdo[index][sub]
                obj.raw = value
            except (SdoCommunicationError, SdoAbortedError, can.CanError) as exc:
                raise DriverError(f"{self.where}: SDO write 0x{index:04x} = {value} failed: {exc}") from exc

    def _on_heartbeat(self, state: int) -> None:
        with self._lock:
            self._heartbeat_t = self._clock.now()
            self._nmt_state = state

    def _on_emcy(self, emcy) -> None:
        if emcy.code:  # code 0: error reset / no error
            self._latch_fault(f"{self.where}: EMCY 0x{emcy.code:04x} {emcy.get_desc()}")

    def _latch_fault(self, text: str) -> None:
        """Record the first fault; the supervisor then commands zero and quick stop (the drive ramps at 0x6085).

        Deferred to the supervisor because this may run in canopen's receive thread (EMCY), where a blocking SDO
        would wait for an answer that only that very thread could deliver.
        """
        with self._lock:
            if self._fault is None:
                self._fault = text
            if self._enabled_by_us:
                self._enabled_by_us = False
                self._halt_pending = True

    def _halt(self) -> None:
        with self._lock:
            pending, self._halt_pending = self._halt_pending, False
        if pending:
            try:
                self._sdo_write(TARGET_VELOCITY, 0)
                self._sdo_write(CONTROLWORD, State402.CW_QUICK_STOP)
            except DriverError:
                pass

    def _poll(self) -> None:
        sw = self._sdo_read(STATUSWORD)
        vel = self._sdo_read(VELOCITY_ACTUAL)
        pos = self._sdo_read(POSITION_ACTUAL)
        with self._lock:
            if self._position_raw is not None:
                self._position_units += (pos - self._position_raw + 2**31) % 2**32 - 2**31  # i32 wrap
            else:
                self._position_units = pos
            self._position_raw, self._statusword, self._velocity = pos, sw, vel
            self._feedback_t = self._clock.now()
            enabled = self._enabled_by_us
        state = statusword_state(sw)
        if state in ("FAULT", "FAULT REACTION ACTIVE"):
            code = self._sdo_read(ERROR_CODE)
            self._latch_fault(f"{self.where}: drive in {state}, error code 0x{code:04x}")
        elif enabled and state != "OPERATION ENABLED":
            self._latch_fault(f"{self.where}: drive left OPERATION ENABLED without a fault (now {state})")

    def _produce_heartbeat(self) -> None:
        """The host heartbeat the drive consumes; a thread of its own so that a slow SDO never delays it."""
        next_hb = self._clock.now()
        while not self._stop_event.is_set():
            try:
                self._network.send_message(0x700 + self.host_node, [0x05])  # NMT state OPERATIONAL
            except can.CanError:
                pass
            next_hb += self.host_heartbeat_period_s
            if next_hb <= self._clock.now():
                next_hb = self._clock.now() + self.host_heartbeat_period_s
            self._clock.sleep(next_hb - self._clock.now())

    def _supervise(self) -> None:
        next_poll = self._clock.now()
        while not self._stop_event.is_set():
            self._halt()
            now = self._clock.now()
            if now >= next_poll:
                try:
                    self._poll()
                except DriverError as exc:
                    if self._heartbeat_stale(now):
                        self._latch_fault(f"{self.where}: no heartbeat and no SDO answer ({exc})")
                next_poll = max(next_poll + self.poll_period_s, now)
            if self._heartbeat_stale(now):
                self._latch_fault(f"{self.where}: no heartbeat for {now - self._heartbeat_t:.3f} s "
                                  f"(limit {self.heartbeat_timeout_s} s)")
            self._clock.sleep(max(0.0, next_poll - self._clock.now()))

    def _heartbeat_stale(self, now: float) -> bool:
        with self._lock:
            return self._heartbeat_t is not None and now - self._heartbeat_t > self.heartbeat_timeout_s

    def _wait_for(self, predicate, timeout_s: float, what: str):
        deadline = self._clock.now() + timeout_s
        while True:
            with self._lock:
                value = predicate()
            if value:
                return value
            if self._clock.now() >= deadline:
                raise DriverTimeout(f"{self.where}: {what} within {timeout_s} s")
            self._clock.sleep(self.poll_period_s / 2)

    def _raise_if_fault(self) -> None:
        with self._lock:
            fault = self._fault
        if fault:
            raise TableFault(fault)

    def _walk_to(self, cw: int, target: str) -> None:
        """Write one controlword and wait for the statusword of ``target``."""
        t_cmd = self._clock.now()
        self._sdo_write(CONTROLWORD, cw)
        try:
            self._wait_for(lambda: self._feedback_t > t_cmd and statusword_state(self._statusword) == target,
                           self.connect_timeout_s, f"statusword did not reach {target}")
        except DriverTimeout as exc:
            raise DriverError(f"{exc} after controlword 0x{cw:04x} "
                              f"(drive in {statusword_state(self._statusword)})") from None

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
        self._network = canopen.Network(self._bus)
        self._network.NOTIFIER_CYCLE = 0.05  # so that close() does not wait a second for the notifier
        self._network.connect()
        self._drive = canopen.BaseNode402(self.node, _od())
        self._network.add_node(self._drive)
        self._drive.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
        self._drive.sdo.MAX_RETRIES = 2  # one lost frame on a busy serial adapter is not yet a dead drive
        self._drive.nmt.add_heartbeat_callback(self._on_heartbeat)
        self._drive.emcy.add_callback(self._on_emcy)
        self._wait_for(lambda: self._heartbeat_t is not None, self.connect_timeout_s, "no heartbeat (0x700 + node)")
        self._poll()
        self._hb_thread = threading.Thread(target=self._produce_heartbeat, name="cia402-host-heartbeat",
                                           daemon=True)
        self._hb_thread.start()
        self._thread = threading.Thread(target=self._supervise, name=f"cia402-{self.node}-supervisor", daemon=True)
        self._thread.start()

    def enable(self) -> None:
        if self._drive is None:
            raise DriverError(f"{self.where}: enable() before connect()")
        self._drive.nmt.state = "OPERATIONAL"
        supported = self._sdo_read(SUPPORTED_MODES)
        if not supported & PV_SUPPORTED_BIT:
            raise DriverError(f"{self.where}: drive does not support profile velocity mode (0x6502 = 0x{supported:08x})")
        self._sdo_write(MODES_OF_OPERATION, PROFILE_VELOCITY_MODE)
        mode = self._sdo_read(MODES_DISPLAY)
        if mode != PROFILE_VELOCITY_MODE:
            raise DriverError(f"{self.where}: mode display 0x6061 = {mode} after writing 3 (profile velocity)")
        if self.drive_consumer_timeout_s is not None:
            ms = max(1, round(self.drive_consumer_timeout_s * 1000))
            self._sdo_write(CONSUMER_HEARTBEAT, self.host_node << 16 | ms, sub=1)
        self._sdo_write(TARGET_VELOCITY, 0)
        if statusword_state(self._statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
            self._sdo_write(CONTROLWORD, 0)  # fault reset acts on the rising edge of bit 7
            self._walk_to(CW_FAULT_RESET, "SWITCH ON DISABLED")
        with self._lock:
            self._fault = None
            self._halt_pending = False
        for cw, target in ((State402.CW_SHUTDOWN, "READY TO SWITCH ON"), (State402.CW_SWITCH_ON, "SWITCHED ON"),
                           (State402.CW_OPERATION_ENABLED, "OPERATION ENABLED")):
            if statusword_state(self._statusword) != target:
                self._walk_to(cw, target)
        with self._lock:
            self._target_rad_s = 0.0
            self._enabled_by_us = True
        self._raise_if_fault()

    def set_rate(self, rate_rad_s: float, accel_rad_s2: float) -> None:
        self.limits.check_rate(rate_rad_s)
        self.limits.check_accel(accel_rad_s2)
        if not (math.isfinite(rate_rad_s) and math.isfinite(accel_rad_s2)) or accel_rad_s2 <= 0:
            raise ValueError(f"set_rate needs a finite rate (rad/s) and an acceleration limit > 0 rad/s^2, "
                             f"got {rate_rad_s}, {accel_rad_s2}")
        if self.max_rate_rad_s is not None and abs(rate_rad_s) > self.max_rate_rad_s:
            raise ValueError(f"{self.where}: rate {rate_rad_s} rad/s exceeds the limit {self.max_rate_rad_s} rad/s")
        self._raise_if_fault()
        if not self._enabled_by_us:
            raise DriverError(f"{self.where}: set_rate() needs enable() first")
        if accel_rad_s2 != self._accel_rad_s2:
            # floor: the drive never ramps faster than asked
            accel_units = max(1, math.floor(abs(self._to_units(accel_rad_s2))))
            self._sdo_write(PROFILE_ACCEL, accel_units)
            self._sdo_write(PROFILE_DECEL, accel_units)
            self._accel_rad_s2 = accel_rad_s2
        self._sdo_write(TARGET_VELOCITY, round(self._to_units(rate_rad_s)))
        with self._lock:
            self._target_rad_s = float(rate_rad_s)

    def stop(self, accel_rad_s2: float | None = None, timeout_s: float = 30.0) -> None:
        self._raise_if_fault()
        if not self._enabled_by_us:
            if statusword_state(self._statusword) != "OPERATION ENABLED":
                return  # not powered: nothing drives the table
            with self._lock:
                self._enabled_by_us = True  # take over a drive left running by another process
        self.set_rate(0.0, accel_rad_s2 or self._accel_rad_s2 or self.stop_accel_rad_s2)
        t_cmd = self._clock.now()
        self._wait_for(lambda: self._fault or (self._feedback_t > t_cmd
                                               and abs(self._to_table(self._velocity)) <= self.rest_rate_rad_s),
                       timeout_s, f"table not at rest (|rate| <= {self.rest_rate_rad_s} rad/s)")
        self._raise_if_fault()

    def disable(self) -> None:
        with self._lock:
            self._enabled_by_us = False
        self._sdo_write(TARGET_VELOCITY, 0)
        if statusword_state(self._statusword) not in ("SWITCH ON DISABLED", "FAULT"):
            self._walk_to(State402.CW_DISABLE_VOLTAGE, "SWITCH ON DISABLED")

    def emergency_stop(self) -> None:
        with self._lock:
            self._enabled_by_us = False
        try:
            self._sdo_write(CONTROLWORD, State402.CW_QUICK_STOP)
        except Exception:  # noqa: BLE001 - never raises; the drive's heartbeat consumer is the last line
            pass

    def state(self) -> TableState:
        self._raise_if_fault()
        now = self._clock.now()
        if self._heartbeat_t is None or now - self._heartbeat_t > self.heartbeat_timeout_s:
            self._latch_fault(f"{self.where}: no heartbeat (limit {self.heartbeat_timeout_s} s)")
            self._raise_if_fault()
        with self._lock:
            if self._feedback_t is None or now - self._feedback_t > self.heartbeat_timeout_s:
                raise DriverTimeout(f"{self.where}: no SDO feedback for {self.heartbeat_timeout_s} s")
            sw, t = self._statusword, self._feedback_t
            rate, angle = self._to_table(self._velocity), self._to_table(self._position_units)
        st = statusword_state(sw)
        return TableState(t=t, angle_rad=angle, rate_rad_s=rate, enabled=st == "OPERATION ENABLED",
                          fault=st if "FAULT" in st else None)

    @property
    def fault(self) -> str | None:
        with self._lock:
            return self._fault

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop_event.set()
        for thread in (self._thread, self._hb_thread):
            if thread is not None:
                thread.join(timeout=2.0)
        if self._network is not None and self._network.notifier is not None:
            self._network.notifier.stop(timeout=1.0)
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()

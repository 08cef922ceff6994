"""Turntable motor on a CiA 402 drive over CANopen, in profile velocity mode, with the ``canopen`` library.

Wire facts: protocols.md section 6. The supervision (command thread, fault latch, heartbeat watch, blind halt,
limits, close) is the shared :class:`drivers.table_base.SupervisedTable`; this module is the CANopen side:

* **state machine**: canopen's ``BaseNode402`` profile walks the controlword to OPERATION ENABLED from any of
  the eight states by the shortest way its transition table knows (QUICK STOP ACTIVE -> 0x0F directly, SWITCHED
  ON -> 0x0F, READY TO SWITCH ON -> 0x07, 0x0F, FAULT -> rising edge of bit 7 first, NOT READY TO SWITCH ON and
  FAULT REACTION ACTIVE: waits for the drive's own transition); from OPERATION ENABLED it sends nothing, so the
  power stage never drops on the way;
* **PDOs**, configured by SDO at ``connect()`` with canopen's PDO API (``PdoMap.add_variable``/``save``):
  TPDO1 = statusword 0x6041, error code 0x603F, mode display 0x6061; TPDO2 = velocity actual 0x606C, position
  actual 0x6064; both transmission type 1, i.e. sent by the drive at every SYNC, which this driver produces
  every ``sync_period_s`` (100 Hz by default); RPDO1 = controlword 0x6040, RPDO2 = target velocity 0x60FF, both
  type 255 (acted on when they arrive); the target velocity is re-sent every SYNC period while enabled;
* **heartbeats**: the drive's (0x700 + node) is watched; the driver produces its own (0x700 + ``host_node``) and,
  on enable, writes the drive's consumer 0x1016:1 (host node << 16 | ms) so that the drive faults and brakes by
  itself when benchctl dies. The time must fit the 16 bits of milliseconds (1 ms .. 65.535 s): anything else is
  refused at construction rather than spilling into the node-id field.

Velocity and position are in drive user units; ``units_per_rev`` says how many make one motor revolution (so
velocity units/s per rev/s, acceleration units/s^2 per rev/s^2). Position actual is an i32 and is unwrapped.
"""

from __future__ import annotations

import math
import threading

import can
import canopen
from canopen.objectdictionary import ODRecord, ODVariable, datatypes as dt
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.base import DriverError, DriverTimeout, TableLimits, TableState
from drivers.table_base import SupervisedTable

TWO_PI = 2.0 * math.pi
CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_DISPLAY, SUPPORTED_MODES = 0x6060, 0x6061, 0x6502
TARGET_VELOCITY, VELOCITY_ACTUAL, POSITION_ACTUAL = 0x60FF, 0x606C, 0x6064
PROFILE_ACCEL, PROFILE_DECEL, QUICK_STOP_DECEL = 0x6083, 0x6084, 0x6085
ERROR_CODE, CONSUMER_HEARTBEAT = 0x603F, 0x1016
PROFILE_VELOCITY_MODE = 3
PV_SUPPORTED_BIT = 1 << 2  # 0x6502 bit 2: pv
SYNC_EVERY = 1  # PDO transmission type 1..240: sent at every n-th SYNC
ON_ARRIVAL = 255  # transmission type 255: acted on (RPDO) / sent (TPDO) when the event happens
# (PDO number, mapped objects, transmission type)
TPDOS = ((1, (STATUSWORD, ERROR_CODE, MODES_DISPLAY), SYNC_EVERY), (2, (VELOCITY_ACTUAL, POSITION_ACTUAL), SYNC_EVERY))
RPDOS = ((1, (CONTROLWORD,), ON_ARRIVAL), (2, (TARGET_VELOCITY,), ON_ARRIVAL))
MAX_CONSUMER_MS = 0xFFFF  # 0x1016:n bits 0..15 (ms); bits 16..23 are the producer's node id


def statusword_state(sw: int) -> str:
    """CiA 402 state named by a statusword (canopen's mask table)."""
    for name, (mask, value) in State402.SW_MASK.items():
        if sw & mask == value:
            return name
    return f"UNKNOWN (0x{sw:04x})"


def consumer_heartbeat_value(host_node: int, timeout_s: float) -> int:
    """0x1016:n entry: ``host_node << 16 | ms``, refused (ValueError naming the bound) beyond its fields."""
    if not 1 <= host_node <= 127:
        raise ValueError(f"heartbeat producer node id must be 1..127, got {host_node}")
    if not isinstance(timeout_s, (int, float)) or not math.isfinite(timeout_s):
        raise ValueError(f"drive_consumer_timeout_s must be a finite number of s, got {timeout_s!r}")
    ms = round(timeout_s * 1000)
    if not 1 <= ms <= MAX_CONSUMER_MS:
        raise ValueError(f"drive_consumer_timeout_s {timeout_s!r} s is outside 0.001 .. 65.535 s, the 16-bit "
                         f"milliseconds of the drive's consumer heartbeat time 0x1016")
    return host_node << 16 | ms


def _variable(name: str, index: int, kind: int, sub: int = 0) -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type = kind
    var.access_type = "rw"
    return var


def _od() -> canopen.ObjectDictionary:
    """The objects this driver touches, with their CiA 301/402 types (no EDS needed)."""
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
        od.add_object(_variable(name, index, kind))
    rec = ODRecord("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    rec.add_member(_variable("Number of entries", CONSUMER_HEARTBEAT, dt.UNSIGNED8, 0))
    rec.add_member(_variable("Consumer heartbeat time 1", CONSUMER_HEARTBEAT, dt.UNSIGNED32, 1))
    od.add_object(rec)
    # PDO communication and mapping parameters (CiA 301 7.5.2.35-38), what canopen's PdoMap reads and writes
    for n in range(2):
        for com, mapping in ((0x1400 + n, 0x1600 + n), (0x1800 + n, 0x1A00 + n)):
            rec = ODRecord(f"PDO communication parameter 0x{com:04X}", com)
            for sub, name, kind in ((1, "COB-ID", dt.UNSIGNED32), (2, "Transmission type", dt.UNSIGNED8)):
                rec.add_member(_variable(name, com, kind, sub))
            od.add_object(rec)
            rec = ODRecord(f"PDO mapping parameter 0x{mapping:04X}", mapping)
            rec.add_member(_variable("Number of mapped objects", mapping, dt.UNSIGNED8, 0))
            for sub in range(1, 9):
                rec.add_member(_variable(f"Mapped object {sub}", mapping, dt.UNSIGNED32, sub))
            od.add_object(rec)
    return od


class Cia402Table(SupervisedTable):
    """Rate-controlled turntable on a CiA 402 drive (profile velocity mode; supervision: SupervisedTable).

    node: the drive's CANopen node id. gear_ratio: motor revolutions per table revolution. units_per_rev: drive
    user units per motor revolution. limits: the station's TableLimits (None: ``default_limits``). host_node:
    node id of the heartbeat this driver produces; host_heartbeat_period_s: its period. drive_consumer_timeout_s:
    written to the drive's 0x1016:1 on enable (0.001 .. 65.535 s; None: leave the drive's own setting).
    sync_period_s: SYNC period (TPDO feedback rate), also the supervisor's. sdo_timeout_s: wait for each SDO
    answer (one retry). Other arguments as :class:`drivers.odrive_can.ODriveCanTable`.
    """

    def __init__(self, interface: str = "virtual", channel: str = "bench", bitrate: int | None = None,
                 node: int = 1, gear_ratio: float = 1.0, bus: can.BusABC | None = None, clock=None,
                 limits: TableLimits | dict | None = None,
                 units_per_rev: int = 65536, host_node: int = 127, host_heartbeat_period_s: float = 0.05,
                 drive_consumer_timeout_s: float | None = 0.5, heartbeat_timeout_s: float = 1.0,
                 sync_period_s: float = 0.01, connect_timeout_s: float = 2.0, sdo_timeout_s: float = 0.5,
                 rest_rate_rad_s: float = 0.01, stop_accel_rad_s2: float = 1.0, bus_kwargs: dict | None = None):
        if not 1 <= node <= 127 or not 1 <= host_node <= 127 or node == host_node:
            raise ValueError(f"CANopen node ids must be 1..127 and differ: drive {node}, host {host_node}")
        if not gear_ratio or not math.isfinite(gear_ratio):
            raise ValueError(f"gear_ratio must be a finite non-zero number, got {gear_ratio}")
        if units_per_rev <= 0:
            raise ValueError(f"units_per_rev must be > 0 user units per motor revolution, got {units_per_rev}")
        super().__init__(clock=clock, limits=limits, heartbeat_timeout_s=heartbeat_timeout_s,
                         cycle_period_s=sync_period_s, connect_timeout_s=connect_timeout_s,
                         rest_rate_rad_s=rest_rate_rad_s, stop_accel_rad_s2=stop_accel_rad_s2, drive_ramps=True)
        self._consumer_value = (None if drive_consumer_timeout_s is None
                                else consumer_heartbeat_value(host_node, drive_consumer_timeout_s))
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.node, self.host_node = node, host_node
        self.gear_ratio = float(gear_ratio)
        self.units_per_rev = int(units_per_rev)
        self.host_heartbeat_period_s = float(host_heartbeat_period_s)
        self.drive_consumer_timeout_s = drive_consumer_timeout_s
        self.sync_period_s = self.cycle_period_s
        self.sdo_timeout_s = float(sdo_timeout_s)
        self._bus_kwargs = dict(bus_kwargs or {})
        self._bus = bus
        self._own_bus = bus is None
        self._network: canopen.Network | None = None
        self._drive: canopen.BaseNode402 | None = None
        self._sdo_lock = threading.Lock()
        self._next_host_heartbeat = 0.0
        self._nmt_state: int | None = None
        self._statusword: int | None = None
        self._error_code = 0
        self._status_t: float | None = None
        self._velocity: int | None = None
        self._position_raw: int | None = None
        self._position_units = 0  # unwrapped
        self._feedback_t: float | None = None
        self._target_var = None  # RPDO2's target velocity
        self._disarm_at_rest = False  # after our quick stop: disable voltage once at rest (option codes 5..8)

    @property
    def where(self) -> str:
        return f"CiA 402 node {self.node} on {self.interface}:{self.channel}"

    # ------------------------------------------------------------------ units
    def _to_units(self, table_rad: float) -> float:
        return table_rad / TWO_PI * self.gear_ratio * self.units_per_rev

    def _to_table(self, units: float) -> float:
        return units / self.units_per_rev / self.gear_ratio * TWO_PI

    def _wall_s(self, seconds: float) -> float:
        """``seconds`` of this driver's clock in wall seconds (canopen waits on the wall clock)."""
        return seconds / float(getattr(self._clock, "speed", 1.0))

    # ------------------------------------------------------------------ SDO (configuration only)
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

    def _configure_pdos(self) -> None:
        """TPDO1/2 and RPDO1/2 as in the module doc, written by SDO with canopen's PdoMap."""
        try:
            for maps, table, cob_base in ((self._drive.tpdo, TPDOS, 0x180), (self._drive.rpdo, RPDOS, 0x200)):
                for n, objects, trans_type in table:
                    pdo = maps[n]
                    pdo.clear()
                    for index in objects:
                        pdo.add_variable(index)
                    pdo.cob_id = cob_base + 0x100 * (n - 1) + self.node
                    pdo.trans_type = trans_type
                    pdo.enabled = True
                    with self._sdo_lock:
                        pdo.save()
        except (SdoCommunicationError, SdoAbortedError, can.CanError) as exc:
            raise DriverError(f"{self.where}: PDO configuration by SDO failed: {exc}") from exc
        # what setup_402_state_machine does, without its warning that 0x6060 is not in an RPDO (it is written by
        # SDO on purpose: a mode byte beside the controlword would be re-sent with every state change)
        self._drive.setup_pdos(upload=False)
        self._drive.tpdo[1].add_callback(self._on_status)
        self._drive.tpdo[2].add_callback(self._on_motion)
        self._target_var = self._drive.rpdo[2][TARGET_VELOCITY]

    # ------------------------------------------------------------------ receive path (canopen's thread)
    def _on_heartbeat(self, state: int) -> None:
        self._nmt_state = state
        self._heard(self._clock.now())

    def _on_emcy(self, emcy) -> None:
        if emcy.code:  # code 0: error reset / no error
            self._latch_fault(f"{self.where}: EMCY 0x{emcy.code:04x} {emcy.get_desc()}")

    def _on_status(self, pdo) -> None:
        sw, code, _mode = (var.raw for var in pdo)
        with self._lock:
            self._statusword, self._error_code, self._status_t = sw, code, self._clock.now()
            feeding = self._feeding
        state = statusword_state(sw)
        if self._disarm_at_rest and state == "QUICK STOP ACTIVE":
            fb = self._feedback()
            if fb is not None and abs(fb[1]) <= self.rest_rate_rad_s:
                # a drive whose quick stop option code keeps QUICK STOP ACTIVE holds zero powered: disable it
                self._disarm_at_rest = False
                try:
                    self._controlword(State402.CW_DISABLE_VOLTAGE)
                except DriverError:
                    pass
        elif state not in ("QUICK STOP ACTIVE", "OPERATION ENABLED"):  # (OE: the quick stop is not acted on yet)
            self._disarm_at_rest = False
        if state in ("FAULT", "FAULT REACTION ACTIVE"):
            self._latch_fault(f"{self.where}: drive in {state}, error code 0x{code:04x}")
        elif feeding and state != "OPERATION ENABLED":
            self._latch_fault(f"{self.where}: drive left OPERATION ENABLED without a fault (now {state})")

    def _on_motion(self, pdo) -> None:
        vel, pos = (var.raw for var in pdo)
        with self._lock:
            if self._position_raw is not None:
                self._position_units += (pos - self._position_raw + 2**31) % 2**32 - 2**31  # i32 wrap
            else:
                self._position_units = pos
            self._position_raw, self._velocity = pos, vel
            self._feedback_t = self._clock.now()

    # ------------------------------------------------------------------ SupervisedTable hooks
    def _send_setpoint(self, rate_rad_s: float) -> None:
        try:
            self._target_var.raw = round(self._to_units(rate_rad_s))
            self._drive.rpdo[2].transmit()
        except can.CanError as exc:
            raise DriverError(f"{self.where}: RPDO target velocity not sent: {exc}") from exc

    def _controlword(self, value: int) -> None:
        """Controlword by RPDO1 (canopen's BaseNode402 setter: sent at once)."""
        try:
            self._drive.controlword = value
        except can.CanError as exc:
            raise DriverError(f"{self.where}: RPDO controlword 0x{value:04x} not sent: {exc}") from exc

    def _halt_now(self) -> None:
        """Target zero and quick stop (the drive ramps at 0x6085 itself), by RPDO: nothing waits for an answer."""
        for send in (lambda: self._send_setpoint(0.0), lambda: self._controlword(State402.CW_QUICK_STOP)):
            try:
                send()
            except (DriverError, AttributeError, TypeError):
                pass  # not connected yet, or the bus is gone: the heartbeat consumer is the last line
        self._disarm_at_rest = True  # then disabled at rest, if the drive stays in QUICK STOP ACTIVE

    def _estop_now(self) -> None:
        self._halt_now()

    def _feedback(self) -> tuple[float, float] | None:
        if self._velocity is None:
            return None
        return self._feedback_t, self._to_table(self._velocity)

    def _drive_running(self) -> bool:
        with self._lock:
            sw = self._statusword
        return sw is not None and statusword_state(sw) == "OPERATION ENABLED"

    def _apply_accel(self, accel_rad_s2: float) -> None:
        # floor: the drive never ramps faster than asked
        accel_units = max(1, math.floor(abs(self._to_units(accel_rad_s2))))
        self._sdo_write(PROFILE_ACCEL, accel_units)
        self._sdo_write(PROFILE_DECEL, accel_units)

    def _cycle(self, now: float) -> None:
        try:
            self._network.sync.transmit()
            if now >= self._next_host_heartbeat:
                self._network.send_message(0x700 + self.host_node, [0x05])  # NMT state OPERATIONAL
                self._next_host_heartbeat = max(self._next_host_heartbeat + self.host_heartbeat_period_s, now)
        except can.CanError:
            pass  # the drive's heartbeat watch and its consumer judge a dead bus

    def _release(self) -> None:
        if self._network is not None and self._network.notifier is not None:
            self._network.notifier.stop(timeout=1.0)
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
        self._network = canopen.Network(self._bus)
        self._network.NOTIFIER_CYCLE = 0.05  # so that close() does not wait a second for the notifier
        self._network.connect()
        drive = self._drive = canopen.BaseNode402(self.node, _od())
        self._network.add_node(drive)
        drive.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
        drive.sdo.MAX_RETRIES = 2  # one lost frame on a busy serial adapter is not yet a dead drive
        # canopen's state walk waits on the wall clock: give it this driver's timeouts in wall seconds
        drive.TIMEOUT_SWITCH_STATE_FINAL = max(0.8, self._wall_s(self.connect_timeout_s))
        drive.TIMEOUT_SWITCH_STATE_SINGLE = max(0.4, drive.TIMEOUT_SWITCH_STATE_FINAL / 2)
        drive.TIMEOUT_CHECK_TPDO = max(0.2, self._wall_s(self.heartbeat_timeout_s))
        drive.nmt.add_heartbeat_callback(self._on_heartbeat)
        drive.emcy.add_callback(self._on_emcy)
        self._wait_for(lambda: self._heartbeat_t is not None, self.connect_timeout_s, "no heartbeat (0x700 + node)")
        self._configure_pdos()
        drive.nmt.state = "OPERATIONAL"  # PDOs flow from now on
        self._start_supervision()  # SYNC: the drive answers with TPDO1 and TPDO2
        self._wait_for(lambda: self._status_t is not None and self._feedback_t is not None,
                       self.connect_timeout_s, f"no TPDO feedback after SYNC (0x{0x180 + self.node:03x}, "
                                               f"0x{0x280 + self.node:03x})")

    def enable(self) -> None:
        if self._drive is None:
            raise DriverError(f"{self.where}: enable() before connect()")
        self._end_feeding()
        self._drive.nmt.state = "OPERATIONAL"
        supported = self._sdo_read(SUPPORTED_MODES)
        if not supported & PV_SUPPORTED_BIT:
            raise DriverError(f"{self.where}: drive does not support profile velocity mode (0x6502 = 0x{supported:08x})")
        self._sdo_write(MODES_OF_OPERATION, PROFILE_VELOCITY_MODE)
        mode = self._sdo_read(MODES_DISPLAY)
        if mode != PROFILE_VELOCITY_MODE:
            raise DriverError(f"{self.where}: mode display 0x6061 = {mode} after writing 3 (profile velocity)")
        if self._consumer_value is not None:
            self._sdo_write(CONSUMER_HEARTBEAT, self._consumer_value, sub=1)
        self._send_setpoint(0.0)
        with self._lock:
            start = statusword_state(self._statusword)
        if start in ("FAULT", "FAULT REACTION ACTIVE"):
            self._controlword(State402.CW_DISABLE_VOLTAGE)  # fault reset acts on the rising edge of bit 7
        try:
            self._drive.state = "OPERATION ENABLED"  # canopen's CiA 402 walk (see the module doc)
        except (RuntimeError, ValueError) as exc:
            raise DriverError(f"{self.where}: statusword did not reach OPERATION ENABLED from {start} "
                              f"({exc}; drive in {statusword_state(self._statusword)})") from None
        self._disarm_at_rest = False
        self._clear_fault()
        self._begin_feeding()
        self._raise_if_fault()

    def disable(self) -> None:
        self._end_feeding()
        self._send_setpoint(0.0)
        with self._lock:
            state = statusword_state(self._statusword)
        if state in ("SWITCH ON DISABLED", "FAULT", "FAULT REACTION ACTIVE", "NOT READY TO SWITCH ON"):
            return
        try:
            self._drive.state = "SWITCH ON DISABLED"  # disable voltage (transitions 7, 9, 10, 12)
        except (RuntimeError, ValueError) as exc:
            raise DriverError(f"{self.where}: statusword did not reach SWITCH ON DISABLED from {state} "
                              f"({exc}; drive in {statusword_state(self._statusword)})") from None

    def state(self) -> TableState:
        self._check_alive()
        now = self._clock.now()
        with self._lock:
            if self._feedback_t is None or now - self._feedback_t > self.heartbeat_timeout_s:
                raise DriverTimeout(f"{self.where}: no TPDO feedback for {self.heartbeat_timeout_s} s")
            sw, t = self._statusword, self._feedback_t
            rate, angle = self._to_table(self._velocity), self._to_table(self._position_units)
        st = statusword_state(sw)
        return TableState(t=t, angle_rad=angle, rate_rad_s=rate, enabled=st == "OPERATION ENABLED",
                          fault=st if "FAULT" in st else None)

    @property
    def statusword(self) -> int | None:
        """The latest statusword from TPDO1."""
        with self._lock:
            return self._statusword

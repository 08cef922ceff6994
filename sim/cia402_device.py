"""Emulated CiA 402 drive (profile velocity mode) on a python-can bus, as a ``canopen.LocalNode``; moves the shaft.

Independent of ``drivers.cia402``: the object dictionary and the state machine are written here from
protocols.md section 6 (statusword values 0x40 / 0x21 / 0x23 / 0x27 / 0x07 / 0x08; controlword 06 / 07 / 0F /
02 / 00 / rising edge of bit 7). What it models:

* NMT (pre-operational after boot, started by the host), heartbeat 0x700 + node every ``heartbeat_period_s``;
* all eight CiA 402 states: NOT READY TO SWITCH ON for ``self_test_s`` after boot (then SWITCH ON DISABLED by
  itself), the controlword transitions 2-12 and 15-16, a fault in any state -> FAULT REACTION ACTIVE (braking
  at 0x6085 while the shaft turns) -> FAULT;
* profile velocity: in OPERATION ENABLED the shaft ramps to the target velocity 0x60FF at 0x6083 (speeding up)
  or 0x6084 (slowing down), user units per motor revolution ``units_per_rev``;
* quick stop (controlword 0x02) ramps at 0x6085 (0x605A quick stop option code 2, the default) or 0x6084 (1),
  then SWITCH ON DISABLED, or stays in QUICK STOP ACTIVE (5, 6); 0: coasts. Leaving OPERATION ENABLED otherwise
  removes the torque and the table coasts at ``coast_decel_rad_s2``;
* PDOs (CiA 301): TPDO1/2 and RPDO1/2 configured by the host over SDO (0x1400/0x1600/0x1800/0x1A00 and +1,
  canopen's own PdoMap reading the configuration back from the object dictionary); a TPDO of transmission
  type n (1..240) goes out at every n-th SYNC (0x080) with the mapped objects' values, an RPDO acts when it
  arrives; PDOs flow only in NMT OPERATIONAL;
* heartbeat consumer 0x1016:1 (host node << 16 | ms): a silent host is a fault (0x8130) with an EMCY;
* faults on request: ``inject_fault("over_current")`` (0x2310, EMCY, FAULT REACTION ACTIVE then FAULT; braked at
  0x6085), ``inject_fault("lost_bus")`` (deaf and mute until ``restore_bus()``), ``inject_fault("mute")`` (stops
  sending, still obeys: a broken TX line).
* ``command(cw)``: a controlword from elsewhere (the drive's panel, another master), to put it in a state.

Times are seconds of the duck-typed ``clock``; the shaft is a ``sim.physics.ShaftTrajectory``.
"""

from __future__ import annotations

from drivers.base import WallClock
import math
import struct
import threading

import can
import canopen
from canopen.objectdictionary import ODRecord, ODVariable, datatypes as dt
from canopen.sdo import SdoAbortedError

from sim.physics import ShaftTrajectory

TWO_PI = 2.0 * math.pi
SW = {"NOT READY TO SWITCH ON": 0x0000, "SWITCH ON DISABLED": 0x0040, "READY TO SWITCH ON": 0x0021,
      "SWITCHED ON": 0x0023, "OPERATION ENABLED": 0x0027, "QUICK STOP ACTIVE": 0x0007, "FAULT": 0x0008,
      "FAULT REACTION ACTIVE": 0x000F}
ERR_OVER_CURRENT = 0x2310
ERR_HEARTBEAT = 0x8130
FAULTS = {"over_current": ERR_OVER_CURRENT}
NMT_CODES = {"INITIALISING": 0x00, "PRE-OPERATIONAL": 0x7F, "OPERATIONAL": 0x05, "STOPPED": 0x04}


def build_object_dictionary(units_per_rev: int, node_id: int = 1) -> canopen.ObjectDictionary:
    """The drive's objects (defaults: pv supported, 1 rev/s^2 ramps, quick stop 10 rev/s^2)."""
    od = canopen.ObjectDictionary()
    entries = [
        (0x1000, "Device type", dt.UNSIGNED32, 0x00020192, "ro"),
        (0x1001, "Error register", dt.UNSIGNED8, 0, "ro"),
        (0x1017, "Producer heartbeat time", dt.UNSIGNED16, 0, "rw"),  # heartbeat is sent on the clock instead
        (0x603F, "Error code", dt.UNSIGNED16, 0, "ro"),
        (0x6040, "Controlword", dt.UNSIGNED16, 0, "rw"),
        (0x6041, "Statusword", dt.UNSIGNED16, 0, "ro"),
        (0x6060, "Modes of operation", dt.INTEGER8, 0, "rw"),
        (0x6061, "Modes of operation display", dt.INTEGER8, 0, "ro"),
        (0x6064, "Position actual value", dt.INTEGER32, 0, "ro"),
        (0x606C, "Velocity actual value", dt.INTEGER32, 0, "ro"),
        (0x6083, "Profile acceleration", dt.UNSIGNED32, units_per_rev, "rw"),
        (0x6084, "Profile deceleration", dt.UNSIGNED32, units_per_rev, "rw"),
        (0x6085, "Quick stop deceleration", dt.UNSIGNED32, 10 * units_per_rev, "rw"),
        (0x605A, "Quick stop option code", dt.INTEGER16, 2, "rw"),
        (0x60FF, "Target velocity", dt.INTEGER32, 0, "rw"),
        (0x6502, "Supported drive modes", dt.UNSIGNED32, 1 << 2 | 1 << 1, "ro"),  # pv, vl
    ]
    for index, name, kind, default, access in entries:
        var = ODVariable(name, index)
        var.data_type, var.default, var.access_type = kind, default, access
        od.add_object(var)
    rec = ODRecord("Consumer heartbeat time", 0x1016)
    for sub, name, kind, default in [(0, "Number of entries", dt.UNSIGNED8, 1),
                                     (1, "Consumer heartbeat time 1", dt.UNSIGNED32, 0)]:
        var = ODVariable(name, 0x1016, sub)
        var.data_type, var.default, var.access_type = kind, default, "ro" if sub == 0 else "rw"
        rec.add_member(var)
    od.add_object(rec)
    add_pdo_objects(od, node_id)
    return od


PDO_NOT_VALID = 1 << 31


def add_pdo_objects(od: canopen.ObjectDictionary, node_id: int, count: int = 2) -> None:
    """RPDO/TPDO communication (0x1400+, 0x1800+) and mapping (0x1600+, 0x1A00+) records, CiA 301 layout:
    predefined COB-IDs (RPDOn 0x100 + 0x100 n + node, TPDOn 0x80 + 0x100 n + node), all invalid until the host
    configures them."""
    for n in range(count):
        for com, mapping, cob, name in ((0x1400 + n, 0x1600 + n, 0x200 + 0x100 * n + node_id, f"RPDO{n + 1}"),
                                        (0x1800 + n, 0x1A00 + n, 0x180 + 0x100 * n + node_id, f"TPDO{n + 1}")):
            rec = ODRecord(f"{name} communication parameter", com)
            subs = [(0, "Highest sub-index supported", dt.UNSIGNED8, 5, "ro"),
                    (1, "COB-ID", dt.UNSIGNED32, cob | PDO_NOT_VALID, "rw"),
                    (2, "Transmission type", dt.UNSIGNED8, 255, "rw"),
                    (3, "Inhibit time", dt.UNSIGNED16, 0, "rw"),
                    (5, "Event timer", dt.UNSIGNED16, 0, "rw")]
            for sub, sub_name, kind, default, access in subs:
                var = ODVariable(sub_name, com, sub)
                var.data_type, var.default, var.access_type = kind, default, access
                rec.add_member(var)
            od.add_object(rec)
            rec = ODRecord(f"{name} mapping parameter", mapping)
            var = ODVariable("Number of mapped objects", mapping, 0)
            var.data_type, var.default, var.access_type = dt.UNSIGNED8, 0, "rw"
            rec.add_member(var)
            for sub in range(1, 9):
                var = ODVariable(f"Mapped object {sub}", mapping, sub)
                var.data_type, var.default, var.access_type = dt.UNSIGNED32, 0, "rw"
                rec.add_member(var)
            od.add_object(rec)


class _Network(canopen.Network):
    """A canopen Network that can lose its bus (drops everything both ways while ``lost``)."""

    lost = False
    mute = False

    def send_message(self, can_id, data, remote=False):
        if not (self.lost or self.mute):
            super().send_message(can_id, data, remote)

    def notify(self, can_id, data, timestamp):
        if not self.lost:
            super().notify(can_id, data, timestamp)




class EmulatedCia402Drive:
    """One CiA 402 drive on ``bus`` (the bus stays the caller's). ``start()``, then ``close()``.

    self_test_s: time in NOT READY TO SWITCH ON after start (the drive's own self test); 0: none."""

    def __init__(self, bus: can.BusABC, node: int = 1, clock=None, shaft: ShaftTrajectory | None = None,
                 gear_ratio: float = 1.0, units_per_rev: int = 65536, heartbeat_period_s: float = 0.1,
                 coast_decel_rad_s2: float = 0.5, self_test_s: float = 0.0):
        self.node = node
        self.clock = clock or WallClock()
        self.shaft = shaft if shaft is not None else ShaftTrajectory(t0_s=self.clock.now())
        self.gear_ratio = float(gear_ratio)
        self.units_per_rev = int(units_per_rev)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.coast_decel_rad_s2 = float(coast_decel_rad_s2)
        self.self_test_s = float(self_test_s)
        self.network = _Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05
        self.local = self.network.create_node(node, build_object_dictionary(self.units_per_rev, node))
        self.local.add_write_callback(self._on_write)
        self.local.add_read_callback(self._on_read)
        for pdo in self.local.rpdo.map.values():
            pdo.add_callback(self._on_rpdo)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._state = "NOT READY TO SWITCH ON"
        self._ready_t = math.inf
        self._controlword = 0
        self._error_code = 0
        self._commanded: tuple[float, float] | None = None
        self._quick_stop_until: float | None = None
        self._t_reach = self._shaft_t = self.clock.now()
        self._consumer: tuple[int, float] | None = None  # (host node, timeout s)
        self._host_seen: float | None = None
        self._sync_count = 0
        self.host_heartbeats = 0
        self.syncs = 0
        self.tpdos_sent = 0
        self.rpdos_received = 0
        self.host_silence_at_fault_s: float | None = None  # host heartbeat silence when the consumer tripped
        self.history: list[tuple[float, str]] = []  # (clock s, state) at every change
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "EmulatedCia402Drive":
        self.network.connect()
        self.network.subscribe(0x080, self._on_sync)
        self.network.send_message(0x700 + self.node, [0x00])  # boot-up
        self.local.nmt.state = "PRE-OPERATIONAL"
        with self._lock:
            t = self.clock.now()
            self._set_state("NOT READY TO SWITCH ON", t)
            self._ready_t = t + self.self_test_s
            self._tick(t)
        self._thread = threading.Thread(target=self._run, name=f"emulated-cia402-{self.node}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.network.notifier is not None:
            self.network.notifier.stop(timeout=1.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ faults and inspection
    def inject_fault(self, kind: str) -> None:
        if kind == "lost_bus":
            self.network.lost = True
        elif kind == "mute":
            self.network.mute = True
        elif kind in FAULTS:
            with self._lock:
                self._fault(FAULTS[kind], self.clock.now())
        else:
            raise ValueError(f"unknown fault {kind!r}; expected 'lost_bus', 'mute' or one of {sorted(FAULTS)}")

    def restore_bus(self) -> None:
        self.network.lost = self.network.mute = False

    def command(self, controlword: int) -> None:
        """A controlword from elsewhere (panel, another master): runs the state machine as a received one."""
        with self._lock:
            self.local.data_store.setdefault(0x6040, {})[0] = struct.pack("<H", controlword)
            self._on_controlword(controlword, self.clock.now())

    def set_object(self, index: int, value: int) -> None:
        """Set an object of the drive's dictionary locally (e.g. 0x605A, 0x60FF, 0x6085), as its panel would."""
        with self._lock:
            obj = self.local.object_dictionary[index]
            self.local.data_store.setdefault(index, {})[0] = obj.encode_raw(value)
            self._command_shaft(self.clock.now())

    @property
    def state(self) -> str:
        with self._lock:
            self._tick(self.clock.now())
            return self._state

    @property
    def error_code(self) -> int:
        with self._lock:
            return self._error_code

    def rate_rad_s(self) -> float:
        return self.shaft.state(self.clock.now())[1]

    # ------------------------------------------------------------------ model
    def _set_state(self, state: str, t: float) -> None:
        if state != self._state or not self.history:
            self.history.append((t, state))
        self._state = state

    def _od(self, index: int, sub: int = 0) -> int:
        obj = self.local.object_dictionary[index]
        if sub:
            obj = obj[sub]
        data = self.local.data_store.get(index, {}).get(sub)
        return obj.decode_raw(data) if data is not None else obj.default

    def _rad(self, units: float) -> float:
        return units / self.units_per_rev / self.gear_ratio * TWO_PI

    def _command_shaft(self, t: float) -> None:
        _, rate_now, _ = self.shaft.state(t)
        if self._state == "OPERATION ENABLED" and self._od(0x6060) == 3:
            rate = self._rad(self._od(0x60FF))
            slowing = abs(rate) < abs(rate_now) or rate * rate_now < 0
            accel = self._rad(self._od(0x6084 if slowing else 0x6083))
        elif self._state == "QUICK STOP ACTIVE":
            option = self._od(0x605A)
            rate = 0.0
            accel = self._rad(self._od(0x6084 if option in (1, 5) else 0x6085))
        elif self._state == "FAULT REACTION ACTIVE":
            rate, accel = 0.0, self._rad(self._od(0x6085))
        else:
            rate, accel = 0.0, self.coast_decel_rad_s2
        if accel <= 0:
            accel = self.coast_decel_rad_s2
        if self._commanded != (rate, accel):
            self._shaft_t = max(t, self._shaft_t)  # the shaft takes commands in time order only
            self._t_reach = self.shaft.command_rate(self._shaft_t, rate, accel)
            self._commanded = (rate, accel)
        if self._state == "QUICK STOP ACTIVE" and self._quick_stop_until is None:
            self._quick_stop_until = self._t_reach

    def _fault(self, code: int, t: float) -> None:
        if self._state in ("FAULT", "FAULT REACTION ACTIVE"):
            return
        braking = self._state in ("OPERATION ENABLED", "QUICK STOP ACTIVE")
        self._error_code, self._quick_stop_until = code, None
        self._set_state("FAULT REACTION ACTIVE" if braking else "FAULT", t)
        self._command_shaft(t)
        self.local.emcy.send(code, register=0x01)
        self._tick(t)

    def _tick(self, t: float) -> None:
        if self._state == "NOT READY TO SWITCH ON" and t >= self._ready_t:
            self._set_state("SWITCH ON DISABLED", t)  # self test passed (transition 1)
        if self._state == "FAULT REACTION ACTIVE" and t >= self._t_reach:
            self._set_state("FAULT", t)  # braked to rest (transition 14)
            self._command_shaft(t)
        if self._state == "QUICK STOP ACTIVE" and self._quick_stop_until is not None and t >= self._quick_stop_until:
            if self._od(0x605A) in (1, 2):  # quick stop option codes 5, 6 stay in QUICK STOP ACTIVE
                self._set_state("SWITCH ON DISABLED", t)  # transition 12
                self._quick_stop_until = None
                self._command_shaft(t)
        if self._consumer and self._state in ("OPERATION ENABLED", "QUICK STOP ACTIVE"):
            _, timeout = self._consumer
            if self._host_seen is None or t - self._host_seen > timeout:
                self.host_silence_at_fault_s = t - self._host_seen if self._host_seen is not None else None
                self._fault(ERR_HEARTBEAT, t)

    def _on_controlword(self, cw: int, t: float) -> None:
        """CiA 402 controlword commands (the bits that matter: 7 fault reset, 3 enable operation, 2 quick stop
        (active low), 1 enable voltage, 0 switch on)."""
        previous, self._controlword = self._controlword, cw
        s = self._state
        new = s
        if s in ("NOT READY TO SWITCH ON", "FAULT REACTION ACTIVE"):
            pass  # no command acts until the self test or the fault reaction is over
        elif s == "FAULT":
            if cw & 0x80 and not previous & 0x80:  # rising edge of fault reset (transition 15)
                new, self._error_code = "SWITCH ON DISABLED", 0
                self.local.emcy.reset()
        elif not cw & 0x02:  # disable voltage (transitions 7, 9, 10, 12)
            new = "SWITCH ON DISABLED"
        elif not cw & 0x04:  # quick stop (transition 11; 7, 10 from the others)
            if s == "OPERATION ENABLED":
                new = "QUICK STOP ACTIVE"
                self._quick_stop_until = None
                if self._od(0x605A) == 0:  # option 0: disable the drive function, coast
                    new = "SWITCH ON DISABLED"
            elif s != "QUICK STOP ACTIVE":
                new = "SWITCH ON DISABLED"
        elif cw & 0x8F == 0x06:  # shutdown (transitions 2, 6, 8)
            if s in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                new = "READY TO SWITCH ON"
        elif cw & 0x8F == 0x07:  # switch on (3) or disable operation (5)
            if s in ("READY TO SWITCH ON", "OPERATION ENABLED"):
                new = "SWITCHED ON"
        elif cw & 0x8F == 0x0F:  # enable operation (4, 16)
            if s in ("SWITCHED ON", "QUICK STOP ACTIVE"):
                new = "OPERATION ENABLED"
                self._quick_stop_until = None
            elif s == "READY TO SWITCH ON":
                new = "SWITCHED ON"  # 0x0F also switches on; one more 0x0F enables
        self._set_state(new, t)
        self._command_shaft(t)

    def _on_write(self, index, subindex, od, data):
        with self._lock:
            t = self.clock.now()
            if index == 0x6040:
                # store first so that _command_shaft sees the new word, then run the state machine
                self.local.data_store.setdefault(index, {})[subindex] = bytes(data)
                self._on_controlword(struct.unpack("<H", data)[0], t)
            elif index == 0x1016 and subindex == 1:
                (value,) = struct.unpack("<I", data)
                host, ms = value >> 16 & 0xFF, value & 0xFFFF
                if value >> 24 or not 1 <= host <= 127 and ms:
                    raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
                if self._consumer:
                    self.network.unsubscribe(0x700 + self._consumer[0], self._on_host_heartbeat)
                self._consumer = (host, ms / 1000.0) if ms else None
                if ms:
                    self._host_seen = t
                    self.network.subscribe(0x700 + host, self._on_host_heartbeat)
            elif index in (0x60FF, 0x6083, 0x6084, 0x6085, 0x6060, 0x605A):
                self.local.data_store.setdefault(index, {})[subindex] = bytes(data)
                self._command_shaft(t)
            elif 0x1400 <= index <= 0x1A03 and subindex == 1:
                # a PDO is (in)validated: store first, then read the whole configuration back (canopen's PdoMap)
                self.local.data_store.setdefault(index, {})[subindex] = bytes(data)
                self._reload_pdos()

    def _reload_pdos(self) -> None:
        for pdos in (self.local.rpdo, self.local.tpdo):
            for pdo in pdos.map.values():
                self._unsubscribe(pdo)
                pdo.read()  # from this node's own object dictionary (data store, then defaults); subscribes
                if pdos is self.local.tpdo:
                    self._unsubscribe(pdo)  # a TPDO is sent, not received

    def _unsubscribe(self, pdo) -> None:
        if pdo.cob_id is not None and pdo.on_message in self.network.subscribers.get(pdo.cob_id, []):
            self.network.unsubscribe(pdo.cob_id, pdo.on_message)

    def _value(self, index: int, t: float) -> int | None:
        """What the drive reports for ``index`` now (SDO upload and TPDO alike)."""
        if index == 0x6041:
            return SW[self._state]
        if index == 0x6061:
            return self._od(0x6060)
        if index == 0x603F:
            return self._error_code
        if index == 0x1001:
            return 0x01 if self._error_code else 0
        if index in (0x606C, 0x6064):
            theta, rate, _ = self.shaft.state(t)
            scale = self.units_per_rev * self.gear_ratio / TWO_PI
            if index == 0x606C:
                return round(rate * scale)
            return (round(theta * scale) + 2**31) % 2**32 - 2**31  # i32 wraps like a real drive's
        return None

    def _on_read(self, index, subindex, od):
        with self._lock:
            t = self.clock.now()
            self._tick(t)
            return self._value(index, t)

    def _on_sync(self, can_id, data, timestamp):
        if self.network.lost or self.local.nmt.state != "OPERATIONAL":
            return
        frames = []
        with self._lock:
            t = self.clock.now()
            self._tick(t)
            self.syncs += 1
            self._sync_count += 1
            for pdo in self.local.tpdo.map.values():
                n = pdo.trans_type
                if not pdo.enabled or n is None or not 1 <= n <= 240 or self._sync_count % n:
                    continue
                for var in pdo:
                    value = self._value(var.index, t)
                    var.raw = value if value is not None else self._od(var.index, var.subindex)
                frames.append(pdo)
        for pdo in frames:
            pdo.transmit()
            self.tpdos_sent += 1

    def _on_rpdo(self, pdo) -> None:
        if self.local.nmt.state != "OPERATIONAL":
            return
        with self._lock:
            t = self.clock.now()
            self.rpdos_received += 1
            for var in pdo:
                data = bytes(var.get_data())
                if var.index == 0x6040:
                    self.local.data_store.setdefault(0x6040, {})[0] = data
                    self._on_controlword(struct.unpack("<H", data)[0], t)
                elif var.index in (0x60FF, 0x6060, 0x6083, 0x6084):
                    self.local.data_store.setdefault(var.index, {})[var.subindex] = data
                    self._command_shaft(t)

    def _on_host_heartbeat(self, can_id, data, timestamp):
        with self._lock:
            self._host_seen = self.clock.now()
            self.host_heartbeats += 1

    def _run(self) -> None:
        next_hb = self.clock.now()
        while not self._stop.is_set():
            t = self.clock.now()
            with self._lock:
                self._tick(t)
            if self.heartbeat_period_s > 0 and t >= next_hb:
                nmt = NMT_CODES.get(self.local.nmt.state, 0x7F)
                self.network.send_message(0x700 + self.node, [nmt])
                next_hb += self.heartbeat_period_s
                if next_hb <= t:
                    next_hb = t + self.heartbeat_period_s
            self.clock.sleep(min(0.01, max(0.0, next_hb - self.clock.now())))

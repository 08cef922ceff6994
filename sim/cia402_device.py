"""Emulated CiA 402 drive (profile velocity mode) on a python-can bus, as a ``canopen.LocalNode``; moves the shaft.

Independent of ``drivers.cia402``: the object dictionary and the state machine are written here from
protocols.md section 6 (statusword values 0x40 / 0x21 / 0x23 / 0x27 / 0x07 / 0x08; controlword 06 / 07 / 0F /
02 / 00 / rising edge of bit 7). What it models:

* NMT (pre-operational after boot, started by the host), heartbeat 0x700 + node every ``heartbeat_period_s``;
* profile velocity: in OPERATION ENABLED the shaft ramps to the target velocity 0x60FF at 0x6083 (speeding up)
  or 0x6084 (slowing down), user units per motor revolution ``units_per_rev``;
* quick stop (controlword 0x02) ramps at 0x6085 and ends in SWITCH ON DISABLED; leaving OPERATION ENABLED
  otherwise removes the torque and the table coasts at ``coast_decel_rad_s2``;
* heartbeat consumer 0x1016:1 (host node << 16 | ms): a silent host is a fault (0x8130) with an EMCY;
* faults on request: ``inject_fault("over_current")`` (0x2310, EMCY, FAULT; braked at 0x6085),
  ``inject_fault("lost_bus")`` (deaf and mute until ``restore_bus()``).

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

from sim.physics import ShaftTrajectory

TWO_PI = 2.0 * math.pi
SW = {"NOT READY TO SWITCH ON": 0x0000, "SWITCH ON DISABLED": 0x0040, "READY TO SWITCH ON": 0x0021,
      "SWITCHED ON": 0x0023, "OPERATION ENABLED": 0x0027, "QUICK STOP ACTIVE": 0x0007, "FAULT": 0x0008}
ERR_OVER_CURRENT = 0x2310
ERR_HEARTBEAT = 0x8130
FAULTS = {"over_current": ERR_OVER_CURRENT}
NMT_CODES = {"INITIALISING": 0x00, "PRE-OPERATIONAL": 0x7F, "OPERATIONAL": 0x05, "STOPPED": 0x04}


def build_object_dictionary(units_per_rev: int) -> canopen.ObjectDictionary:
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
    return od


class _Network(canopen.Network):
    """A canopen Network that can lose its bus (drops everything both ways while ``lost``)."""

    lost = False

    def send_message(self, can_id, data, remote=False):
        if not self.lost:
            super().send_message(can_id, data, remote)

    def notify(self, can_id, data, timestamp):
        if not self.lost:
            super().notify(can_id, data, timestamp)




class EmulatedCia402Drive:
    """One CiA 402 drive on ``bus`` (the bus stays the caller's). ``start()``, then ``close()``."""

    def __init__(self, bus: can.BusABC, node: int = 1, clock=None, shaft: ShaftTrajectory | None = None,
                 gear_ratio: float = 1.0, units_per_rev: int = 65536, heartbeat_period_s: float = 0.1,
                 coast_decel_rad_s2: float = 0.5):
        self.node = node
        self.clock = clock or WallClock()
        self.shaft = shaft if shaft is not None else ShaftTrajectory(t0_s=self.clock.now())
        self.gear_ratio = float(gear_ratio)
        self.units_per_rev = int(units_per_rev)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.coast_decel_rad_s2 = float(coast_decel_rad_s2)
        self.network = _Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05
        self.local = self.network.create_node(node, build_object_dictionary(self.units_per_rev))
        self.local.add_write_callback(self._on_write)
        self.local.add_read_callback(self._on_read)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._state = "NOT READY TO SWITCH ON"
        self._controlword = 0
        self._error_code = 0
        self._commanded: tuple[float, float] | None = None
        self._quick_stop_until: float | None = None
        self._t_reach = self._shaft_t = self.clock.now()
        self._fault_braking = False
        self._consumer: tuple[int, float] | None = None  # (host node, timeout s)
        self._host_seen: float | None = None
        self.host_heartbeats = 0
        self.host_silence_at_fault_s: float | None = None  # host heartbeat silence when the consumer tripped
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "EmulatedCia402Drive":
        self.network.connect()
        self.network.send_message(0x700 + self.node, [0x00])  # boot-up
        self.local.nmt.state = "PRE-OPERATIONAL"
        with self._lock:
            self._state = "SWITCH ON DISABLED"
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
        elif kind in FAULTS:
            with self._lock:
                self._fault(FAULTS[kind], self.clock.now())
        else:
            raise ValueError(f"unknown fault {kind!r}; expected 'lost_bus' or one of {sorted(FAULTS)}")

    def restore_bus(self) -> None:
        self.network.lost = False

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
        elif self._state == "QUICK STOP ACTIVE" or (self._state == "FAULT" and self._fault_braking):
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
        if self._state == "FAULT":
            return
        braking = self._state in ("OPERATION ENABLED", "QUICK STOP ACTIVE")
        self._state, self._error_code = "FAULT", code
        self._fault_braking, self._quick_stop_until = braking, None
        self._command_shaft(t)
        self.local.emcy.send(code, register=0x01)

    def _tick(self, t: float) -> None:
        if self._state == "QUICK STOP ACTIVE" and self._quick_stop_until is not None and t >= self._quick_stop_until:
            self._state, self._quick_stop_until = "SWITCH ON DISABLED", None
            self._command_shaft(t)
        if self._consumer and self._state in ("OPERATION ENABLED", "QUICK STOP ACTIVE"):
            _, timeout = self._consumer
            if self._host_seen is None or t - self._host_seen > timeout:
                self.host_silence_at_fault_s = t - self._host_seen if self._host_seen is not None else None
                self._fault(ERR_HEARTBEAT, t)

    def _on_controlword(self, cw: int, t: float) -> None:
        previous, self._controlword = self._controlword, cw
        s = self._state
        if s == "FAULT":
            if cw & 0x80 and not previous & 0x80:  # rising edge of fault reset
                self._state, self._error_code = "SWITCH ON DISABLED", 0
                self.local.emcy.reset()
        elif not cw & 0x02:  # disable voltage
            self._state = "SWITCH ON DISABLED"
        elif not cw & 0x04:  # quick stop
            self._state = "QUICK STOP ACTIVE" if s == "OPERATION ENABLED" else "SWITCH ON DISABLED"
        elif cw & 0x8F == 0x06:  # shutdown
            if s in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                self._state = "READY TO SWITCH ON"
        elif cw & 0x8F == 0x07:  # switch on (or disable operation)
            if s in ("READY TO SWITCH ON", "OPERATION ENABLED"):
                self._state = "SWITCHED ON"
        elif cw & 0x8F == 0x0F:  # enable operation
            if s in ("SWITCHED ON", "QUICK STOP ACTIVE"):
                self._state = "OPERATION ENABLED"
            elif s == "READY TO SWITCH ON":
                self._state = "SWITCHED ON"  # 0x0F also switches on; one more 0x0F enables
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
                host, ms = value >> 16 & 0x7F, value & 0xFFFF
                if self._consumer:
                    self.network.unsubscribe(0x700 + self._consumer[0], self._on_host_heartbeat)
                self._consumer = (host, ms / 1000.0) if ms else None
                if ms:
                    self._host_seen = t
                    self.network.subscribe(0x700 + host, self._on_host_heartbeat)
            elif index in (0x60FF, 0x6083, 0x6084, 0x6085, 0x6060):
                self.local.data_store.setdefault(index, {})[subindex] = bytes(data)
                self._command_shaft(t)

    def _on_read(self, index, subindex, od):
        with self._lock:
            t = self.clock.now()
            self._tick(t)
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

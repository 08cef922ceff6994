"""Stations (DESIGN.md section 6): a YAML station file -> the IMU and turntable drivers, the site and the id.

A station file (``format: benchctl-station/1``)::

    format: benchctl-station/1
    id: bench-2                                   # required: goes into every run and result
    site: {gravity: 9.8154, latitude_deg: 55.75, shaft_azimuth_deg: 12.0}   # optional; overrides the procedure's
    imu:   {driver: xsens-serial, port: /dev/serial/by-id/usb-Xsens-if00, baudrate: 921600}
    table: {driver: odrive-can, interface: socketcan, channel: can0, node: 0, gear_ratio: 1.0,
            max_rate: 10 rad/s, max_accel: 5 rad/s^2, max_segment: 30 min, max_run: 4 h}

Driver options are the keyword arguments of the driver class (``drivers.load_imu_driver(name)``); unknown
options are refused with the list of known ones. The table's limits (``max_rate``, ``max_accel``,
``min_accel``, ``max_segment``: the longest step, ``max_run``: the longest run; units as in procedures) are
not driver options: ``benchctl check`` and ``run`` refuse a plan beyond them, and a driver that takes
``limits`` gets them too. Each one left out is the driver class's ``default_limits`` (``TableLimits()``
without one). The simulated station instead says::

    format: benchctl-station/1
    id: sim
    simulated: {speed: 50, seed: 1, grade: mems}      # table: odrive-can (default) | cia402
    table: {max_rate: 5 rad/s}        # optional: limits only (default: 80 % of the emulated gyro's range)

and runs the emulated MTi (Xbus on a pty) and the emulated ODrive (CAN Simple on a python-can virtual bus; or
the emulated CiA 402 drive, PDOs over CANopen, with ``table: cia402``)
behind the *real* drivers, all on one :class:`benchctl.clock.VirtualClock` (``realtime``: the wall clock).
With no station file, :func:`simulated_station_config` gives that station.

Several IMUs on one fixture (a production table) are listed instead of ``imu``, each with the position it sits
in on the fixture (the run records each into ``RUN/<serial>/``, DESIGN.md section 8)::

    imus:
      - {position: A, driver: xsens-serial, port: /dev/ttyUSB0}
      - {position: B, driver: xsens-can, channel: can1}
    on_imu_fault: abort-dut          # abort-dut (default): only that DUT ends aborted; abort-run: the whole run

and the simulated station takes ``simulated: {imus: N}`` (1 to 8 emulated MTis, each on its own pty, with
independent true errors and fixture errors, all on the one simulated shaft).
"""

from __future__ import annotations

import hashlib
import inspect
import math
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchctl.errors import InputError
from drivers.base import TableLimits
from benchctl.yamlpos import YamlDocument

FORMAT = "benchctl-station/1"
MAX_FILE_BYTES = 1 << 20  # a station file is a few hundred bytes
SITE_KEYS = ("gravity", "latitude_deg", "shaft_azimuth_deg", "earth_rate")
SIM_KEYS = ("speed", "seed", "grade", "tilt_deg", "fixture_deg", "sigma_f", "sigma_w", "wobble_rad",
            "device_id", "imus", "table")
SIM_DEFAULTS: dict[str, Any] = {"speed": 50.0, "seed": 1, "grade": "mems", "tilt_deg": 0.0, "fixture_deg": 2.0,
                                "sigma_f": 1e-3, "sigma_w": 1e-3, "wobble_rad": 0.0, "device_id": None,
                                "imus": None, "table": "odrive-can"}
SIM_TABLES = ("odrive-can", "cia402")  # the emulated drive behind the real driver of that name
MAX_SIM_IMUS = 8
IMU_FAULT_POLICIES = ("abort-dut", "abort-run")
# simulated: number -> (low, high, what is expected). The speed's bounds: a virtual second gets at least 1 ms of
# wall time (the emulators' threads must still get their turn) and at most 10 s (a run must end); the noise's:
# the solvers weigh by it (zero noise would be infinite weight)
SIM_RANGES = {"speed": (0.1, 1000.0, "a speed-up factor from 0.1 to 1000"),
              "tilt_deg": (-90.0, 90.0, "a shaft elevation in degrees, -90 to 90"),
              "fixture_deg": (0.0, 45.0, "a fixture error 1-sigma in degrees, 0 to 45"),
              "sigma_f": (1e-9, 1.0, "an accelerometer noise per sample in m/s^2, 1e-9 to 1"),
              "sigma_w": (1e-9, 0.1, "a gyro noise per sample in rad/s, 1e-9 to 0.1"),
              "wobble_rad": (0.0, 0.5, "a table angle non-uniformity in rad, 0 to 0.5")}
# Options a station file may not set: the station itself provides them.
_RESERVED_OPTIONS = {"clock", "bus", "self", "limits"}
# table: keys that are limits, not driver options -> (TableLimits field, quantity kind of procedure.UNITS)
LIMIT_KEYS = {"max_rate": ("max_rate_rad_s", "rate"), "max_accel": ("max_accel_rad_s2", "accel"),
              "min_accel": ("min_accel_rad_s2", "accel"), "max_segment": ("max_segment_s", "duration"),
              "max_run": ("max_run_s", "duration")}
# Firmware endpoint id of axis0.controller.config.vel_ramp_rate used by the simulated ODrive: with it the
# drive ramps by itself at the commanded acceleration (drivers/odrive_can.py module docstring).
SIM_VEL_RAMP_RATE_ENDPOINT = 402


class StationError(InputError):
    """A station file that does not follow the schema; the message says file:line: key: what was expected."""


@dataclass(frozen=True)
class DriverSpec:
    """A driver by registry name with its constructor options."""

    name: str
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StationConfig:
    """A validated station file. ``site`` holds only the keys the file gives; ``simulated`` the emulator settings
    (None for a real station)."""

    id: str
    imu: DriverSpec | None
    table: DriverSpec | None
    site: dict
    simulated: dict | None
    path: Path | None = None
    sha256: str = ""
    table_limits: TableLimits = field(default_factory=TableLimits)
    imus: tuple["ImuSlot", ...] = ()  # several IMUs on the fixture (``imus:``); empty for a single ``imu:``
    on_imu_fault: str = "abort-dut"
    store: str | None = None  # results database: SQLite path (relative to the file) or postgresql:// URL
    outbox: str | None = None  # where results wait while the database cannot be reached
    self_check: dict | None = None  # {reference, every_days[, baseline, false_alarm]}: its reference IMU

    @property
    def multi(self) -> bool:
        """Several-DUT layout (``RUN/<serial>/``): the file lists ``imus:`` or says ``simulated: {imus: N}``."""
        return bool(self.imus) or bool(self.simulated and self.simulated.get("imus"))

    def positions(self) -> list[str]:
        """Fixture position names, in order (one unnamed position for a single IMU)."""
        if self.imus:
            return [slot.position for slot in self.imus]
        if self.simulated and self.simulated.get("imus"):
            return [f"P{i + 1}" for i in range(int(self.simulated["imus"]))]
        return [""]

    def describe(self) -> dict:
        """The ``station`` entry of run.yaml."""
        out: dict[str, Any] = {"id": self.id}
        if self.multi:
            out["on_imu_fault"] = self.on_imu_fault
        if self.path is not None:
            out["file"] = str(Path(self.path).resolve())  # absolute: a resume may start elsewhere
            out["sha256"] = self.sha256
        if self.simulated is not None:
            # the real drivers, talking to emulated devices (MTi on a pty, ODrive on a virtual CAN bus)
            out.update(imu="xsens-serial", table=self.simulated.get("table", "odrive-can"),
                       simulated=dict(self.simulated))
        elif self.imus:
            out.update(imus=[{"position": slot.position, "driver": slot.spec.name, **slot.spec.options}
                             for slot in self.imus], table=self.table.name, table_options=dict(self.table.options))
        else:
            out.update(imu=self.imu.name, table=self.table.name,
                       imu_options=dict(self.imu.options), table_options=dict(self.table.options))
        out["table_limits"] = dict(vars(self.table_limits))
        return out


@dataclass(frozen=True)
class ImuSlot:
    """One IMU of a several-IMU fixture: its position name and its driver."""

    position: str
    spec: DriverSpec


def simulated_station_config(**overrides) -> StationConfig:
    """The default station: everything emulated (see the module docstring); ``overrides``: SIM_KEYS."""
    unknown = set(overrides) - set(SIM_KEYS)
    if unknown:
        raise StationError(f"unknown simulated station setting(s) {sorted(unknown)}; expected {list(SIM_KEYS)}")
    for key, value in overrides.items():
        problem = _sim_value_problem(key, value)
        if problem:
            raise StationError(f"simulated.{key}: {problem}")
    return StationConfig(id="sim", imu=None, table=None, site={}, simulated={**SIM_DEFAULTS, **overrides},
                         table_limits=simulated_table_limits())


def simulated_table_limits(gyro_range_rad_s: float | None = None, base: TableLimits | None = None) -> TableLimits:
    """The simulated station's table limits: ``base`` (the station file's; default TableLimits()) with the rate
    kept where the emulated gyro of full scale ``gyro_range_rad_s`` (rad/s; default the emulator's own default
    range) still reads unclipped (:func:`drivers.table_base.limits_within_gyro_range`)."""
    from drivers.table_base import limits_within_gyro_range

    if gyro_range_rad_s is None:
        from sim.xsens_device import SensorModel

        gyro_range_rad_s = float(inspect.signature(SensorModel).parameters["gyro_range_rad_s"].default)
    return limits_within_gyro_range(gyro_range_rad_s, base=base)


def _table_limits(doc: YamlDocument, raw: dict, defaults: TableLimits) -> TableLimits:
    """The limit keys of a station's ``table:`` mapping over ``defaults``."""
    from benchctl.procedure import parse_quantity

    given = {}
    for key, (name, kind) in LIMIT_KEYS.items():
        if key not in raw:
            continue
        try:
            value = parse_quantity(raw[key], kind)
        except ValueError as exc:
            raise doc.error(("table", key), str(exc)) from None
        if not value > 0:
            raise doc.error(("table", key), f"expected a limit > 0, got {raw[key]!r}")
        given[name] = value
    values = {**vars(defaults), **given}
    if values["min_accel_rad_s2"] > values["max_accel_rad_s2"]:
        raise doc.error(("table", "min_accel" if "min_accel" in raw else "max_accel"),
                        f"min_accel {values['min_accel_rad_s2']:g} rad/s^2 is above max_accel "
                        f"{values['max_accel_rad_s2']:g} rad/s^2; expected min_accel <= max_accel")
    return TableLimits(**values)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _annotation_is(param: inspect.Parameter, name: str) -> bool:
    """True when a driver's parameter is annotated with exactly ``name`` (as text under postponed annotations)."""
    annotation = param.annotation
    return annotation == name or getattr(annotation, "__name__", None) == name


def _sim_value_problem(key: str, value: Any) -> str | None:
    """What is wrong with one ``simulated:`` setting (None: nothing)."""
    if key == "grade":
        from sim.physics import SensorErrors

        if value not in SensorErrors.GRADES:
            return f"expected one of {', '.join(SensorErrors.GRADES)}, got {value!r}"
    elif key == "table":
        if value not in SIM_TABLES:
            return f"expected one of {', '.join(SIM_TABLES)}, got {value!r}"
    elif key in ("device_id", "imus") and value is None:
        return None
    elif key == "imus":
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= MAX_SIM_IMUS:
            return f"expected the number of emulated IMUs, 1 to {MAX_SIM_IMUS}, got {value!r}"
    elif key in ("seed", "device_id"):
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**32:
            return f"expected an integer >= 0 (below 2^32), got {value!r}"
    else:
        low, high, what = SIM_RANGES[key]
        if not _is_number(value) or not math.isfinite(value) or not low <= value <= high or (
                key == "speed" and value <= 0):
            return f"expected {what}, got {value!r}"
    return None


def load_station(path: str | os.PathLike) -> StationConfig:
    """Read and validate a station file; raises StationError naming file, line and key."""
    path = Path(path)
    doc = YamlDocument.from_file(path, StationError, what="station file", max_bytes=MAX_FILE_BYTES)
    raw = doc.raw
    data = doc.data
    allowed = ("format", "id", "description", "site", "imu", "imus", "on_imu_fault", "table", "simulated", "store",
               "outbox", "self_check")
    if not isinstance(data, dict):
        raise doc.error((), f"expected a mapping with keys {', '.join(allowed)}, got {type(data).__name__}")
    for key in data:
        if key not in allowed:
            raise doc.error((key,), f"unknown key {key!r}; expected one of {', '.join(allowed)}")
    for key in ("format", "id"):
        if key not in data:
            raise doc.error((), f"missing required key {key!r}")
    if data["format"] != FORMAT:
        raise doc.error(("format",), f"unknown format {data['format']!r}; expected {FORMAT!r}")
    station_id = data["id"]
    if not isinstance(station_id, (str, int)) or isinstance(station_id, bool) or not str(station_id).strip():
        raise doc.error(("id",), f"expected a station id (text), got {station_id!r}")
    site = _site(doc, data.get("site"))
    sha = hashlib.sha256(raw).hexdigest()
    on_imu_fault = data.get("on_imu_fault", "abort-dut")
    if on_imu_fault not in IMU_FAULT_POLICIES:
        raise doc.error(("on_imu_fault",), f"expected one of {', '.join(IMU_FAULT_POLICIES)}, got {on_imu_fault!r}")
    common = {"on_imu_fault": on_imu_fault, **_line_keys(doc, data, path)}

    if "simulated" in data:
        table = data.get("table")
        if "imu" in data or "imus" in data or (table is not None and not (isinstance(table, dict) and set(table) <= set(LIMIT_KEYS))):
            key = "imu" if "imu" in data else "imus" if "imus" in data else "table"
            raise doc.error((key,), "a simulated station has no real drivers; expected either 'simulated' (with "
                                    f"at most table limits: {', '.join(LIMIT_KEYS)}) or 'imu' and 'table'")
        limits = simulated_table_limits(base=_table_limits(doc, table or {}, TableLimits()))
        sim = data["simulated"] if data["simulated"] is not None else {}
        if not isinstance(sim, dict):
            raise doc.error(("simulated",), f"expected a mapping of {', '.join(SIM_KEYS)}, got {sim!r}")
        for key, value in sim.items():
            if key not in SIM_KEYS:
                raise doc.error(("simulated", key), f"unknown key {key!r}; expected one of {', '.join(SIM_KEYS)}")
            problem = _sim_value_problem(key, value)
            if problem:
                raise doc.error(("simulated", key), problem)
        return StationConfig(id=str(station_id), imu=None, table=None, site=site,
                             simulated={**SIM_DEFAULTS, **sim}, path=path, sha256=sha, table_limits=limits, **common)

    from drivers import IMU_DRIVERS, TABLE_DRIVERS, load_imu_driver, load_table_driver

    if "imu" in data and "imus" in data:
        raise doc.error(("imus",), "give either 'imu' (one IMU) or 'imus' (a list, one per fixture position)")
    slots: list[ImuSlot] = []
    if "imus" in data:
        raw_imus = data["imus"]
        if not isinstance(raw_imus, list) or not raw_imus:
            raise doc.error(("imus",), f"expected a list of {{position, driver, options...}}, got {raw_imus!r}")
        for i, item in enumerate(raw_imus):
            if not isinstance(item, dict) or "position" not in item:
                raise doc.error(("imus", i), "expected a mapping with 'position' (its place on the fixture), "
                                             f"'driver' and the driver's options, got {item!r}")
            position = item["position"]
            if not isinstance(position, (str, int)) or isinstance(position, bool) or not str(position).strip() \
                    or "/" in str(position):
                raise doc.error(("imus", i, "position"), f"expected a position name (text, no '/'), got "
                                                         f"{position!r}")
            if str(position) in [slot.position for slot in slots]:
                raise doc.error(("imus", i, "position"), f"position {position!r} is listed twice")
            spec = _driver_spec(doc, ("imus", i), {k: v for k, v in item.items() if k != "position"},
                                IMU_DRIVERS, load_imu_driver, what="imu")
            slots.append(ImuSlot(str(position), spec))
    elif "imu" not in data:
        raise doc.error((), "missing required key 'imu' (or 'imus', or 'simulated' for the simulated station)")
    if "table" not in data:
        raise doc.error((), "missing required key 'table' (or 'simulated' for the simulated station)")
    imu = _driver_spec(doc, "imu", data["imu"], IMU_DRIVERS, load_imu_driver) if "imu" in data else None
    raw_table = data["table"]
    if isinstance(raw_table, dict):  # the limits are the station's, not the driver's options
        raw_table = {k: v for k, v in raw_table.items() if k not in LIMIT_KEYS}
    table = _driver_spec(doc, "table", raw_table, TABLE_DRIVERS, load_table_driver)
    defaults = getattr(load_table_driver(table.name), "default_limits", None) or TableLimits()
    limits = _table_limits(doc, data["table"], defaults)
    return StationConfig(id=str(station_id), imu=imu, table=table, site=site, simulated=None,
                         path=path, sha256=sha, imus=tuple(slots), table_limits=limits, **common)


def _line_keys(doc: YamlDocument, data: dict, path: Path) -> dict:
    """``store`` (an SQLite path, relative to the station file, or a database URL), ``outbox`` (a folder) and
    ``self_check: {reference: SERIAL, every_days: N[, baseline: N, false_alarm: P]}``."""
    out: dict[str, Any] = {}
    for key in ("store", "outbox"):
        if key in data:
            value = data[key]
            if not isinstance(value, str) or not value.strip():
                raise doc.error((key,), f"expected a {'database path or URL' if key == 'store' else 'folder'}, "
                                        f"got {value!r}")
            out[key] = value if "://" in value else str((path.parent / value).resolve())
    if "self_check" in data:
        raw = data["self_check"]
        shape = "{reference: SERIAL, every_days: N > 0, baseline: N >= 2, false_alarm: 0 < P < 0.5}"
        if not isinstance(raw, dict) or not isinstance(raw.get("reference"), (str, int)) or isinstance(
                raw.get("reference"), bool) or set(raw) - {"reference", "every_days", "baseline", "false_alarm"}:
            raise doc.error(("self_check",), f"expected {shape} (baseline and false_alarm optional), got {raw!r}")
        check = {"reference": str(raw["reference"])}
        for key, default, ok in (("every_days", 7, lambda v: v > 0),
                                 ("baseline", None, lambda v: isinstance(v, int) and v >= 2),
                                 ("false_alarm", None, lambda v: 0 < v < 0.5)):
            value = raw.get(key, default)
            if value is None:
                continue
            if not _is_number(value) or not ok(value):
                raise doc.error(("self_check", key), f"expected {shape}, got {key}: {value!r}")
            check[key] = value if key == "baseline" else float(value)
        out["self_check"] = check
    return out


def _site(doc: YamlDocument, raw: Any) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise doc.error(("site",), f"expected a mapping of {', '.join(SITE_KEYS)}, got {raw!r}")
    out = {}
    for key, value in raw.items():
        if key not in SITE_KEYS:
            raise doc.error(("site", key), f"unknown key {key!r}; expected one of {', '.join(SITE_KEYS)}")
        if key == "earth_rate":
            if not isinstance(value, bool):
                raise doc.error(("site", key), f"expected true or false, got {value!r}")
        elif not _is_number(value) or not math.isfinite(value):
            raise doc.error(("site", key), f"expected a number, got {value!r}")
        elif key == "gravity" and not 9.7 <= value <= 9.9:
            raise doc.error(("site", key), f"expected the local gravity in m/s^2 (9.7 to 9.9), got {value!r}")
        elif key == "latitude_deg" and not -90 <= value <= 90:
            raise doc.error(("site", key), f"expected a latitude in degrees, -90 to 90, got {value!r}")
        out[key] = value if key == "earth_rate" else float(value)
    return out


def _driver_spec(doc: YamlDocument, key, raw: Any, registry: dict, loader, what: str | None = None) -> DriverSpec:
    """``key``: the key (or key path, a tuple) of the driver's mapping; ``what``: imu or table (default: key)."""
    what = what or key
    path = key if isinstance(key, tuple) else (key,)
    if not isinstance(raw, dict):
        raise doc.error(path, f"expected a mapping with 'driver' and its options, got {raw!r}")
    if "driver" not in raw:
        raise doc.error(path, f"missing required key 'driver' (one of {', '.join(sorted(registry))})")
    name = raw["driver"]
    if name not in registry:
        raise doc.error(path + ("driver",), f"unknown {what} driver {name!r}; expected one of {', '.join(sorted(registry))}")
    options = {k: v for k, v in raw.items() if k != "driver"}
    try:
        cls = loader(name)
    except ImportError as exc:
        raise doc.error(path + ("driver",), f"driver {name!r} is not available in this installation ({exc})") from None
    params = {p.name: p for p in inspect.signature(cls.__init__).parameters.values()
              if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    known = sorted(set(params) - _RESERVED_OPTIONS)
    for option, p in params.items():
        if option not in _RESERVED_OPTIONS and p.default is inspect.Parameter.empty and option not in options:
            raise doc.error(path, f"missing required option {option!r} for driver {name}")
    for option, value in options.items():
        if option in _RESERVED_OPTIONS:
            raise doc.error(path + (option,), f"option {option!r} is set by the station, not the file")
        if option not in params:
            raise doc.error(path + (option,), f"unknown option {option!r} for driver {name}; expected one of "
                                           f"{', '.join(known)}")
        default = params[option].default
        if _annotation_is(params[option], "str") and not isinstance(value, str):
            raise doc.error(path + (option,), f"expected a text (the driver's {option}), got {value!r}")
        if default is not inspect.Parameter.empty and default is not None:
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, (int, float)):
                ok = _is_number(value) and (isinstance(value, int) or isinstance(default, float))
            elif isinstance(default, str):
                ok = isinstance(value, str)
            else:
                ok = True
            if not ok:
                raise doc.error(path + (option,), f"expected {type(default).__name__} like the driver's default "
                                               f"{default!r}, got {value!r}")
    return DriverSpec(name=name, options=options)


# ============================================================================================== live station
@dataclass
class StationImu:
    """One IMU of a live station: its fixture position, its driver and, when simulated, its emulator and world."""

    position: str
    driver: Any
    emulator: Any = None
    world: Any = None


class Station:
    """Drivers (and, when simulated, the emulated devices and the world) ready to run a procedure.

    ``imus``: every IMU on the fixture (one for a single-IMU station; ``imu`` is the first). Use as a context
    manager: ``open()`` starts the emulators (simulated) and the drivers' ports; ``close()`` releases everything,
    whatever happened. The runner brings the table to a safe state itself.
    """

    def __init__(self, config: StationConfig, clock, imu, table, *, world=None, closers=(), site: dict,
                 imus: list[StationImu] | None = None):
        self.config = config
        self.clock = clock
        self.imus = imus if imus is not None else [StationImu("", imu, None, world)]
        self.imu = self.imus[0].driver
        self.table = table
        self.world = world if world is not None else self.imus[0].world
        self.site = site
        self._closers = list(closers)
        self.imu_emulator = self.imus[0].emulator
        self.drive_emulator = None

    @property
    def simulated(self) -> bool:
        return self.world is not None

    def remount(self, axis: str | None) -> None:
        """The simulated operator fixes every IMU with ``axis`` along the shaft (each with its own fixture error);
        a real station does nothing (the technician did it before confirming)."""
        if self.world is not None:
            if axis is None:
                raise ValueError("the simulated operator needs the mounting's nominal axis (+x ... -z)")
            for slot in self.imus:
                slot.world.remount(axis)

    def truth(self, index: int = 0):
        """The true calibration (symmetric gauge) of the simulated IMU ``index``, or None for a real station."""
        world = self.imus[index].world
        if world is None:
            return None
        from benchctl.calib.model import truth_calibration

        e = world.errors
        lever = e.lever_arm_m if float(abs(e.lever_arm_m).sum()) else None
        source = {"simulation": dict(self.config.simulated)}
        if self.config.multi:
            source["position"] = self.imus[index].position
        truth = truth_calibration(e.S_f, e.b_f, e.S_w, e.b_w, lever_arm_m=lever, source=source)
        truth.extra = {"tilt_rad": float(world.site.tilt_rad), "sigma_f": float(e.sigma_f),
                       "sigma_w": float(e.sigma_w)}
        return truth

    def close(self) -> None:
        while self._closers:
            closer = self._closers.pop()
            try:
                closer()
            except Exception:  # noqa: BLE001 - release the rest whatever one of them does
                pass

    def __enter__(self) -> "Station":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def merged_site(procedure_site: dict, station_site: dict) -> dict:
    """The run's site: the procedure's, with what the station knows of where it stands on top."""
    site = {"gravity": 9.81, "latitude_deg": None, "shaft_azimuth_deg": None, "earth_rate": False}
    site.update({k: v for k, v in (procedure_site or {}).items() if k in SITE_KEYS})
    site.update(station_site or {})
    return site


def build_station(config: StationConfig, procedure_site: dict, *, realtime: bool = False,
                  sample_rate_hz: float = 100.0) -> Station:
    """Instantiate the drivers of ``config`` (starting the emulators of a simulated station)."""
    from benchctl.clock import RealClock, VirtualClock

    site = merged_site(procedure_site, config.site)
    if config.simulated is None:
        from drivers import load_imu_driver, load_table_driver

        clock = RealClock()
        closers = []
        try:
            slots = []
            for slot in config.imus or (ImuSlot("", config.imu),):
                driver = load_imu_driver(slot.spec.name)(**slot.spec.options)
                closers.append(driver.close)
                slots.append(StationImu(slot.position, driver))
            table_cls = load_table_driver(config.table.name)
            table = table_cls(**config.table.options, **_limits_option(table_cls, config.table_limits))
            closers.append(table.close)
        except BaseException:
            for closer in reversed(closers):
                try:
                    closer()
                except Exception:  # noqa: BLE001
                    pass
            raise
        return Station(config, clock, slots[0].driver, table, closers=closers, site=site, imus=slots)
    sim = config.simulated
    clock = RealClock() if realtime else VirtualClock(speed=float(sim["speed"]))
    return _build_simulated(config, clock, site, sample_rate_hz)


def _limits_option(driver_cls, limits: TableLimits) -> dict:
    """``{"limits": limits}`` for a table driver whose constructor takes them (the drivers' own last line of
    defence against a command beyond the station's limits), else nothing."""
    params = inspect.signature(driver_cls.__init__).parameters
    return {"limits": limits} if "limits" in params else {}


def _build_simulated(config: StationConfig, clock, site: dict, sample_rate_hz: float) -> Station:
    import can
    import numpy as np

    from drivers.odrive_can import ODriveCanTable
    from drivers.xsens_serial import XsensSerialImu
    from sim import physics
    from sim.odrive_device import EmulatedODrive
    from sim.xsens_device import serial_emulator_on_tempdir

    sim = config.simulated
    world_site = physics.Site(gravity_m_s2=float(site["gravity"]), latitude_deg=float(site["latitude_deg"] or 0.0),
                              shaft_azimuth_deg=float(site["shaft_azimuth_deg"] or 0.0),
                              tilt_rad=float(np.radians(sim["tilt_deg"])), earth_rate=bool(site["earth_rate"]))
    world = physics.World.default(seed=int(sim["seed"]), grade=sim["grade"], site=world_site,
                                  wobble_rad=float(sim["wobble_rad"]), sigma_f=float(sim["sigma_f"]),
                                  sigma_w=float(sim["sigma_w"]))
    world.fixture_sigma_deg = float(sim["fixture_deg"])
    # More IMUs on the one shaft: each its own true errors, fixture errors and noise (its own generator).
    worlds = [world]
    for i in range(1, int(sim.get("imus") or 1)):
        rng = np.random.default_rng([int(sim["seed"]), i])
        errors = physics.SensorErrors.random(rng, sim["grade"], sigma_f=float(sim["sigma_f"]),
                                             sigma_w=float(sim["sigma_w"]))
        worlds.append(physics.World(world_site, errors, rng, shaft=world.shaft,
                                    fixture_sigma_deg=float(sim["fixture_deg"])))
    positions = config.positions()
    closers = []
    # Periods in virtual seconds, long enough that at the clock's speed every thread still gets ~10 ms of wall
    # time per period (a GIL-bound process cannot keep 1 ms deadlines), short enough to supervise a spin.
    # Timeouts get a floor of wall time: a virtual clock stretches any host hiccup (another process on the core,
    # a garbage collection) by its speed, and that must not pass for a silent device.
    speed = float(getattr(clock, "speed", 1.0))
    period = max(0.1, 0.01 * speed)
    timeout = max(5 * period, 2.0 * speed)  # 2 s of wall time at any speed: a loaded CI host stalls threads
    try:
        channel = f"benchctl-sim-{uuid.uuid4().hex}"
        drive_bus = can.Bus(interface="virtual", channel=channel)
        closers.append(drive_bus.shutdown)
        cia402 = sim.get("table", "odrive-can") == "cia402"
        if cia402:
            from sim.cia402_device import EmulatedCia402Drive

            drive = EmulatedCia402Drive(drive_bus, node=1, clock=clock, shaft=world.shaft, heartbeat_period_s=period)
        else:
            drive = EmulatedODrive(drive_bus, node=0, clock=clock, shaft=world.shaft,
                                   vel_ramp_rate_endpoint=SIM_VEL_RAMP_RATE_ENDPOINT, watchdog_timeout_s=2 * timeout,
                                   heartbeat_period_s=period, encoder_period_s=period / 2)
        drive.start()
        closers.append(drive.close)
        device_id = sim.get("device_id")
        if device_id is None:
            device_id = 0x03700000 + int(sim["seed"]) % 0x10000
        slots = []
        for i, (position, w) in enumerate(zip(positions, worlds)):
            # several IMUs: serials 0x0371ssss, 0x0372ssss, ... (one apart in the digit after 037)
            emulator = serial_emulator_on_tempdir(w.imu_raw, clock, device_id=int(device_id) + (i << 16))
            port = emulator.start()
            closers.append(emulator.close)
            imu = XsensSerialImu(port=emulator.link_path or port, clock=clock, timeout_s=timeout,
                                 min_wall_timeout_s=2.0)
            closers.append(imu.close)
            slots.append(StationImu(position, imu, emulator, w))
        # the simulated table may spin as fast as the emulated gyros read unclipped (drivers.table_base)
        limits = simulated_table_limits(min(slot.emulator.sensor.gyro_range_rad_s for slot in slots),
                                        base=config.table_limits)
        if cia402:
            from drivers.cia402 import Cia402Table

            # the drive's heartbeat consumer holds at most 65.535 s (0x1016: 16-bit ms)
            table = Cia402Table(interface="virtual", channel=channel, node=1, clock=clock, limits=limits,
                                heartbeat_timeout_s=timeout, sync_period_s=period / 2, connect_timeout_s=4 * timeout,
                                host_heartbeat_period_s=period / 2, drive_consumer_timeout_s=min(2 * timeout, 65.0))
        else:
            table = ODriveCanTable(interface="virtual", channel=channel, node=0, clock=clock, limits=limits,
                                   vel_ramp_rate_endpoint=SIM_VEL_RAMP_RATE_ENDPOINT, heartbeat_timeout_s=timeout,
                                   feed_period_s=period / 2, connect_timeout_s=4 * timeout, estimate_max_age_s=period)
        closers.append(table.close)
    except BaseException:
        for closer in reversed(closers):
            try:
                closer()
            except Exception:  # noqa: BLE001
                pass
        raise
    station = Station(config, clock, slots[0].driver, table, world=world, closers=closers, site=site, imus=slots)
    station.drive_emulator = drive
    return station

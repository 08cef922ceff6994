"""Hardware drivers behind the small interfaces of :mod:`drivers.base`.

Drivers are selected by name (as python-can selects an interface): a station file says ``imu: xsens-serial``
and :func:`load_imu_driver` imports the module that implements it only then. Besides the built-in names, any
installed package may add drivers through entry points, as python-can's ``can.interface`` group does::

    # the plugin's pyproject.toml
    [project.entry-points."benchctl.imu_drivers"]
    acme-evb = "benchctl_acme.imu:AcmeEvbImu"         # an ImuDriver subclass
    [project.entry-points."benchctl.table_drivers"]
    acme-table = "benchctl_acme.table:AcmeTable"      # a TurntableDriver subclass

A built-in name always means the built-in driver (a plugin cannot replace it); an unknown name is refused with
every name known, built-in and installed.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points

IMU_GROUP = "benchctl.imu_drivers"
TABLE_GROUP = "benchctl.table_drivers"


class DriverRegistry(Mapping):
    """Driver names -> targets (``"module:Class"`` built-in, or an entry point), built-ins first; the entry
    points of ``group`` are looked up each time (a package installed meanwhile is seen)."""

    def __init__(self, kind: str, group: str, builtins: dict[str, str]):
        self.kind, self.group, self.builtins = kind, group, dict(builtins)

    def _plugins(self) -> dict:
        found = {}
        for ep in entry_points(group=self.group):
            if ep.name not in self.builtins:
                found.setdefault(ep.name, ep)
        return found

    def _all(self) -> dict:
        return {**self._plugins(), **self.builtins}

    def __getitem__(self, name: str):
        if name in self.builtins:
            return self.builtins[name]
        return self._plugins()[name]

    def __iter__(self):
        return iter(sorted(self._all()))

    def __len__(self) -> int:
        return len(self._all())

    def __contains__(self, name) -> bool:
        return name in self.builtins or name in self._plugins()

    def load(self, name: str):
        """The driver class registered under ``name``; ValueError listing every known name."""
        try:
            target = self[name]
        except KeyError:
            raise ValueError(f"unknown {self.kind} driver {name!r}; expected one of {', '.join(self)} (built-in, "
                             f"or installed under the {self.group!r} entry point)") from None
        if isinstance(target, str):
            module, cls = target.split(":")
            return getattr(importlib.import_module(module), cls)
        return target.load()

    def source(self, name: str) -> str:
        """Where ``name`` comes from: ``built-in`` or the distribution that provides it."""
        if name in self.builtins:
            return "built-in"
        ep = self._plugins()[name]
        dist = getattr(ep, "dist", None)
        return f"{dist.name} {dist.version}" if dist is not None else ep.value


IMU_DRIVERS = DriverRegistry("IMU", IMU_GROUP, {
    "xsens-serial": "drivers.xsens_serial:XsensSerialImu",
    "xsens-can": "drivers.xsens_can:XsensCanImu",
})
TABLE_DRIVERS = DriverRegistry("turntable", TABLE_GROUP, {
    "odrive-can": "drivers.odrive_can:ODriveCanTable",
    "cia402": "drivers.cia402:Cia402Table",
})


def load_imu_driver(name: str):
    """The ImuDriver class registered under ``name`` (built-in or entry point)."""
    return IMU_DRIVERS.load(name)


def load_table_driver(name: str):
    """The TurntableDriver class registered under ``name`` (built-in or entry point)."""
    return TABLE_DRIVERS.load(name)

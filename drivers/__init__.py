"""Hardware drivers behind the small interfaces of :mod:`drivers.base`.

Drivers are selected by name (as python-can selects an interface): a station file says ``imu: xsens-serial``
and :func:`load_imu_driver` imports the module that implements it only then.
"""

from __future__ import annotations

import importlib

IMU_DRIVERS = {
    "xsens-serial": "drivers.xsens_serial:XsensSerialImu",
    "xsens-can": "drivers.xsens_can:XsensCanImu",
}
TABLE_DRIVERS = {
    "odrive-can": "drivers.odrive_can:ODriveCanTable",
    "cia402": "drivers.cia402:Cia402Table",
}


def _load(table: dict[str, str], kind: str, name: str):
    try:
        target = table[name]
    except KeyError:
        raise ValueError(f"unknown {kind} driver {name!r}; expected one of {sorted(table)}") from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)


def load_imu_driver(name: str):
    """The ImuDriver class registered under ``name``."""
    return _load(IMU_DRIVERS, "IMU", name)


def load_table_driver(name: str):
    """The TurntableDriver class registered under ``name``."""
    return _load(TABLE_DRIVERS, "turntable", name)

"""Units of imported samples and their conversion to SI (m/s^2, rad/s, s); raw counts are kept as counts.

``--units acc=g,gyro=deg/s,t=ms`` is parsed by :func:`parse_units`; :func:`convert` returns the SI samples and
the conversion said in words for run.yaml and the console.
"""

from __future__ import annotations

import math

import numpy as np

from benchctl.errors import InputError

STANDARD_GRAVITY = 9.80665  # m/s^2 per g (the unit g, not the site's gravity)
COUNTS = "counts"

# unit -> factor to SI (None: raw counts, kept as they are)
FACTORS: dict[str, dict[str, float | None]] = {
    "accelerometer": {"m/s^2": 1.0, "g": STANDARD_GRAVITY, "mg": STANDARD_GRAVITY * 1e-3, COUNTS: None},
    "gyroscope": {"rad/s": 1.0, "deg/s": math.pi / 180.0, "mdeg/s": math.pi / 180e3, "rpm": math.pi / 30.0,
                  COUNTS: None},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
}
SI = {"accelerometer": "m/s^2", "gyroscope": "rad/s", "time": "s"}
ALIASES = {"m/s2": "m/s^2", "m/s²": "m/s^2", "dps": "deg/s", "°/s": "deg/s", "count": COUNTS, "lsb": COUNTS,
           "raw": COUNTS, "sec": "s"}
KEYS = {"acc": "accelerometer", "accel": "accelerometer", "accelerometer": "accelerometer",
        "gyr": "gyroscope", "gyro": "gyroscope", "gyroscope": "gyroscope", "t": "time", "time": "time"}
FACTOR_TEXT = {"g": "x 9.80665 (standard gravity)", "mg": "x 9.80665e-3", "deg/s": "x pi/180",
               "mdeg/s": "x pi/180e3", "rpm": "x pi/30", "ms": "x 1e-3", "us": "x 1e-6", "ns": "x 1e-9"}


def unit_name(quantity: str, text: str, where: str) -> str:
    """The canonical name of ``text`` as a unit of ``quantity``, or an InputError naming the choices."""
    name = ALIASES.get(text.strip(), text.strip())
    if name not in FACTORS[quantity]:
        raise InputError(f"{where}: unknown {quantity} unit {text!r}; expected one of "
                         f"{', '.join(FACTORS[quantity])}")
    return name


def parse_units(text: str | None, defaults: dict[str, str], where: str = "--units") -> dict[str, str]:
    """``acc=g,gyro=deg/s,t=ms`` over ``defaults`` -> {quantity: unit}."""
    units = dict(defaults)
    for item in (text or "").split(","):
        if not item.strip():
            continue
        key, sep, value = item.partition("=")
        quantity = KEYS.get(key.strip().lower())
        if not sep or quantity is None:
            raise InputError(f"{where}: expected QUANTITY=UNIT items such as acc=g,gyro=deg/s,t=ms "
                             f"(quantities acc, gyro, t), got {item.strip()!r}")
        units[quantity] = unit_name(quantity, value, f"{where} {key.strip()}")
    return units


def convert(quantity: str, values: np.ndarray, unit: str) -> tuple[np.ndarray, str, str | None]:
    """(values in SI or counts, the unit they are now in, the conversion in words or None when none)."""
    factor = FACTORS[quantity][unit]
    if factor is None:
        return values, COUNTS, None
    if factor == 1.0:
        return values, SI[quantity], None
    return values * factor, SI[quantity], f"{unit} -> {SI[quantity]} ({FACTOR_TEXT[unit]})"

"""Any logger's CSV (or semicolon, tab, whitespace separated text): its columns and units stated by the user.

``--columns`` gives the role of each column: either in file order (``t,ax,ay,az,gx,gy,gz``, ``-`` skips a
column, columns past the list are ignored) or by header name (``time=t,accX=ax,...``). Roles: ``t`` (optional
with ``--rate``), ``ax ay az`` (accelerometer), ``gx gy gz`` (gyro), and the optional ``temp`` (deg C),
``counter``, ``status`` kept in imu.csv. Without ``--columns`` the header must use the role names.
``--units acc=g,gyro=deg/s,t=ms`` (default SI) converts to m/s^2, rad/s and s; ``counts`` keeps raw counts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.errors import InputError
from benchctl.importers import ImportedData
from benchctl.importers.text_table import read_table
from benchctl.importers.units import SI, convert, parse_units

SAMPLE_ROLES = ("ax", "ay", "az", "gx", "gy", "gz")
EXTRA_ROLES = ("temp", "counter", "status")
ROLES = ("t",) + SAMPLE_ROLES + EXTRA_ROLES
SKIP = "-"


def column_roles(spec: str | None, header: list[str] | None, ncol: int, path: Path) -> dict[str, int]:
    """{role: column index} from ``--columns`` (module docstring) or the header's own names."""
    if spec is None:
        if header is None or not set(SAMPLE_ROLES) <= set(header):
            raise InputError(f"{path}:1: the header does not name the columns {', '.join(SAMPLE_ROLES)}; expected "
                             "--columns (e.g. t,ax,ay,az,gx,gy,gz in file order, or NAME=ROLE by header name)")
        return {role: header.index(role) for role in ROLES if role in header}
    items = [i.strip() for i in spec.split(",")]
    roles: dict[str, int] = {}
    for pos, item in enumerate(items):
        name, sep, role = item.rpartition("=")
        role = role.strip()
        if sep:
            if header is None:
                raise InputError(f"--columns: {item!r} names a header column, but {path} has no header line; give "
                                 "the roles in file order (t,ax,ay,az,gx,gy,gz)")
            if name.strip() not in header:
                raise InputError(f"--columns: {item!r}: {path} has no column {name.strip()!r} (its header: "
                                 f"{', '.join(header)})")
            index = header.index(name.strip())
        else:
            index = pos
            if index >= ncol:
                raise InputError(f"--columns: {len(items)} roles, but {path} has {ncol} columns")
        if role == SKIP:
            continue
        if role not in ROLES:
            raise InputError(f"--columns: unknown role {role!r}; expected one of {', '.join(ROLES)} or - to skip")
        if role in roles:
            raise InputError(f"--columns: role {role!r} is given twice")
        roles[role] = index
    missing = [r for r in SAMPLE_ROLES if r not in roles]
    if missing:
        raise InputError(f"--columns: no column for {', '.join(missing)}; expected all of {', '.join(SAMPLE_ROLES)}")
    return roles


def read_csv_samples(path: str | Path, *, rate_hz: float | None, columns: str | None = None,
                     units: str | None = None) -> ImportedData:
    """A logger's file -> ImportedData in SI (or counts), segments from the detector."""
    table = read_table(path, what="the IMU samples")
    roles = column_roles(columns, table.header, table.data.shape[1], table.path)
    if rate_hz is not None and not rate_hz > 0:
        raise InputError(f"--rate: expected the sample rate in Hz (> 0), got {rate_hz!r}")
    if "t" not in roles and rate_hz is None:
        raise InputError(f"{table.path}: no time column; expected --rate HZ (the sample rate) or a column with role t")
    unit = parse_units(units, SI)
    data = table.data
    if data.shape[0] < 2:
        raise InputError(f"{table.path}: {data.shape[0]} samples; expected a calibration recording")
    conversions, notes = {}, []
    if units is None:
        notes.append("units assumed SI (m/s^2, rad/s, s); --units acc=...,gyro=...,t=... says otherwise")
    if "t" in roles:
        t, _, conv = convert("time", data[:, roles["t"]], unit["time"])
        if conv:
            conversions["time"] = conv
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise InputError(f"{table.path}:{table.line_of_row(i)}, column {roles['t'] + 1}: t = {float(data[i, roles['t']])!r} "
                             f"is not after {float(data[i - 1, roles['t']])!r}; expected increasing sample times")
        measured = 1.0 / float(np.median(np.diff(t)))
        if rate_hz is not None and abs(measured / rate_hz - 1) > 0.05:
            notes.append(f"--rate {rate_hz:g} Hz, but the time column steps at {measured:.4g} Hz (median); the "
                         "times are kept as they are")
        rate = float(rate_hz or round(measured, 6))
    else:
        t, rate = np.arange(data.shape[0]) / rate_hz, float(rate_hz)
    accel, accel_unit, conv_a = convert("accelerometer", data[:, [roles[r] for r in SAMPLE_ROLES[:3]]],
                                        unit["accelerometer"])
    gyro, gyro_unit, conv_g = convert("gyroscope", data[:, [roles[r] for r in SAMPLE_ROLES[3:]]], unit["gyroscope"])
    conversions.update({k: v for k, v in (("accelerometer", conv_a), ("gyroscope", conv_g)) if v})
    extra = {r: data[:, roles[r]] for r in EXTRA_ROLES if r in roles}
    return ImportedData(source="csv", files=[table.path], t=t, accel=accel, gyro=gyro, sample_rate_hz=rate,
                        units={"accelerometer": accel_unit, "gyroscope": gyro_unit}, conversions=conversions,
                        extra=extra, notes=notes,
                        details={"columns": {r: (table.header[i] if table.header else i + 1)
                                             for r, i in roles.items()}})

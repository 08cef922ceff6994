"""imu_tk's example data (Tedaldi, Pretto & Menegatti, ICRA 2014; ``bin/test_data/xsens_acc.mat``,
``xsens_gyro.mat``): two ASCII files despite the name, each line a time (s) and three raw counts.

The counts are kept as counts (16-bit, offset about 32768 in the Xsens example): the calibration maps counts to
SI, starting from the data (|raw| at rest), and run.yaml says the raw units are counts. Both files must have the
same sample times (imu_tk's example writes them so). The segments come from the static-interval detector, its
thresholds from the initial rest (imu_tk's example: the first 50 s, ``--rest 50``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.errors import InputError
from benchctl.importers import ImportedData
from benchctl.importers.text_table import read_table


def _read(path: str | Path, what: str):
    table = read_table(path, delimiter=None, what=f"imu_tk's {what} samples (time s, three counts per line)")
    if table.header is not None:
        raise InputError(f"{table.path}:{table.first_data_line - 1}: expected numbers (time s and three counts), "
                         f"got {' '.join(table.header)!r}")
    if table.data.shape[1] != 4:
        raise InputError(f"{table.path}:{table.first_data_line}: expected 4 values per line (time s and three "
                         f"{what} counts), got {table.data.shape[1]}")
    if table.data.shape[0] < 2:
        raise InputError(f"{table.path}: {table.data.shape[0]} samples; expected a calibration recording")
    return table


def read_imu_tk(acc_path: str | Path, gyro_path: str | Path, *, rate_hz: float | None = None) -> ImportedData:
    """imu_tk's accelerometer and gyro files -> ImportedData in raw counts (segments: the detector's)."""
    acc, gyro = _read(acc_path, "accelerometer"), _read(gyro_path, "gyroscope")
    if acc.data.shape[0] != gyro.data.shape[0]:
        raise InputError(f"{gyro.path}: {gyro.data.shape[0]} samples but {acc.path} has {acc.data.shape[0]}; "
                         "expected one gyro sample per accelerometer sample (the same times)")
    t = acc.data[:, 0]
    differ = np.flatnonzero(gyro.data[:, 0] != t)
    if differ.size:
        i = int(differ[0])
        raise InputError(f"{gyro.path}:{gyro.line_of_row(i)}: t = {float(gyro.data[i, 0])!r} s but {acc.path}:"
                         f"{acc.line_of_row(i)} has t = {float(t[i])!r} s; expected the same sample times in both files")
    step = np.diff(t)
    if np.any(step <= 0):
        i = int(np.flatnonzero(step <= 0)[0]) + 1
        raise InputError(f"{acc.path}:{acc.line_of_row(i)}: t = {float(t[i])!r} s is not after {float(t[i - 1])!r} s; expected "
                         "increasing times")
    measured = 1.0 / float(np.median(step))
    if rate_hz is not None and not rate_hz > 0:
        raise InputError(f"--rate: expected the sample rate in Hz (> 0), got {rate_hz!r}")
    notes = []
    if rate_hz is not None and abs(measured / rate_hz - 1) > 0.05:
        notes.append(f"--rate {rate_hz:g} Hz, but the files' times step at {measured:.4g} Hz (median); the times "
                     "are kept as they are")
    return ImportedData(
        source="imu_tk", files=[acc.path, gyro.path], t=t, accel=acc.data[:, 1:4],
        gyro=gyro.data[:, 1:4], sample_rate_hz=float(rate_hz or round(measured, 6)),
        units={"accelerometer": "counts", "gyroscope": "counts"},
        details={"raw": "counts as in the files (imu_tk's Xsens example: 16-bit, offset about 32768); "
                        "the calibration maps them to m/s^2 and rad/s"},
        notes=notes + ["raw counts kept: the calibration maps counts to m/s^2 and rad/s"])

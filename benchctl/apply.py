"""Calibrated samples: a calibration applied to a CSV of raw samples (``benchctl apply CAL IN.csv OUT.csv``).

IN.csv has the columns of imu.csv (``t, ax, ay, az, gx, gy, gz`` first, in the raw units the calibration maps
from; optional columns after them); OUT.csv has the same columns, the six sample columns calibrated
(f = S_f f' + b_f in m/s^2, w = S_w w' + b_w + G f in rad/s; the biases at the sample's ``temp`` when the
calibration has temperature coefficients), the other columns copied as read.
"""

from __future__ import annotations

import os
from pathlib import Path


from benchctl.errors import InputError
from benchctl.exporters import CalibrationDoc
from benchctl.importers.text_table import read_table, required_columns
from benchctl.recording import REQUIRED_COLUMNS


def apply_to_csv(doc: CalibrationDoc, in_path: str | Path, out_path: str | Path) -> int:
    """Write the calibrated samples of ``in_path`` to ``out_path`` (atomically); returns the number of rows."""
    table = read_table(in_path, what="the raw samples (t, ax, ay, az, gx, gy, gz)")
    cols = required_columns(table, REQUIRED_COLUMNS, "imu.csv")
    data = table.data
    temp = data[:, table.column("temp")] if "temp" in table.header else None
    f, w = doc.apply(data[:, cols[1:4]], data[:, cols[4:7]], temperature_c=temp)
    out = data.copy()
    out[:, cols[1:4]], out[:, cols[4:7]] = f, w
    text = ",".join(table.header) + "\n" + "".join(",".join(map(repr, row)) + "\n" for row in out.tolist())
    out_path = Path(out_path)
    if out_path.resolve() == table.path.resolve():
        raise InputError(f"{out_path}: is the input file; expected another file for the calibrated samples")
    tmp = out_path.with_name(out_path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out_path)
    return int(data.shape[0])

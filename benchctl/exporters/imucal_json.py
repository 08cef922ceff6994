"""imucal's Ferraris calibration JSON (imucal 2.x, ``FerrarisCalibrationInfo.to_json_file``), both ways.

imucal's model (``imucal/ferraris_calibration_info.py``), with a', w' the raw samples in ``from_acc_unit``,
``from_gyr_unit`` and the result in ``acc_unit`` (m/s^2), ``gyr_unit`` (deg/s by default)::

    a = R_a^-1 K_a^-1 (a' - b_a)
    w = R_g^-1 K_g^-1 (w' - K_ga a - b_g)          K_ga acting on the calibrated a

K diagonal (scale), R with unit-norm rows (misalignment), as imucal's FerrarisCalibration builds them.
benchctl's (DESIGN.md section 8), in SI: f = S_f f' + b_f, w = S_w w' + b_w + G f. With c_in the raw gyro unit
in rad/s (1 for rad/s or counts, pi/180 when imucal's input is deg/s over SI data) and c_out = rad/s in
``gyr_unit``::

    M_a = R_a^-1 K_a^-1 = S_f                 b_a  = -S_f^-1 b_f
    M_g = R_g^-1 K_g^-1 = c_out c_in S_w      b_g  = -M_g^-1 c_out b_w      K_ga = -M_g^-1 c_out G

and K R = M^-1 is split by row norms. imucal has no uncertainties, lever arm or temperature model: the export
says so in its comment and on the console.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from benchctl.calib.model import Calibration
from benchctl.errors import InputError
from benchctl.exporters import CalibrationDoc

FORMAT_VERSION = "2.0.0"  # imucal's _CAL_FORMAT_VERSION
RAD_PER = {"rad/s": 1.0, "deg/s": math.pi / 180.0}  # angular-rate units imucal files use, in rad/s
RAW = ("counts", "a.u.")  # raw units: no conversion


def _split(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (diagonal), R (unit-norm rows) with K R = M^-1 (imucal's Eq. 12/22-23 construction)."""
    inv = np.linalg.inv(M)
    K = np.diag(np.linalg.norm(inv, axis=1))
    return K, np.linalg.inv(K) @ inv


def _gyro_factors(raw_gyro_unit: str, gyr_unit: str) -> tuple[str, float, float]:
    """(from_gyr_unit, c_in, c_out) for a calibration mapping ``raw_gyro_unit`` to rad/s, written in ``gyr_unit``."""
    if gyr_unit not in RAD_PER:
        raise InputError(f"--gyr-unit: expected one of {', '.join(RAD_PER)}, got {gyr_unit!r}")
    c_out = 1.0 / RAD_PER[gyr_unit]
    if raw_gyro_unit in RAW:
        return raw_gyro_unit, 1.0, c_out
    return gyr_unit, RAD_PER[gyr_unit], c_out  # SI raw data, given to imucal in its own gyro unit


def to_imucal(doc: CalibrationDoc, gyr_unit: str = "deg/s") -> tuple[dict, list[str]]:
    """imucal's FerrarisCalibrationInfo mapping (its JSON key order) and notes."""
    cal = doc.cal
    from_gyr, c_in, c_out = _gyro_factors(doc.raw_units["gyroscope"], gyr_unit)
    M_a, M_g = cal.S_f, c_out * c_in * cal.S_w
    G = doc.G if doc.G is not None else np.zeros((3, 3))
    K_a, R_a = _split(M_a)
    K_g, R_g = _split(M_g)
    notes = [f"raw units {doc.raw_units['accelerometer']}, {doc.raw_units['gyroscope']} ({doc.raw_units_from})"]
    left_out = ["uncertainties"]
    if cal.lever_arm_m is not None:
        left_out.append("lever arm")
    if getattr(cal, "temp_coeff_f", None) is not None:
        left_out.append(f"bias temperature coefficients (biases at {cal.temp_ref_c or 0:g} deg C)")
    if doc.G is None:
        notes.append("the calibration has no g-sensitivity: K_ga = 0")
    notes.append("imucal's model has no " + ", ".join(left_out) + ": left out")
    info = {
        "acc_unit": "m/s^2",
        "gyr_unit": gyr_unit,
        "from_acc_unit": doc.raw_units["accelerometer"],
        "from_gyr_unit": from_gyr,
        "comment": (f"exported by benchctl from {doc.path.name} ({cal.method}, gauge {cal.gauge}, IMU "
                    f"{cal.imu.get('serial', '?')}); model f = S_f f' + b_f, w = S_w w' + b_w + G f; "
                    f"not in imucal's model: {', '.join(left_out)}"),
        "K_a": K_a, "R_a": R_a, "b_a": -np.linalg.solve(cal.S_f, cal.b_f),
        "K_g": K_g, "R_g": R_g, "K_ga": -np.linalg.solve(M_g, c_out * G),
        "b_g": -np.linalg.solve(M_g, c_out * cal.b_w),
        "cal_type": "Ferraris",
        "_format_version": FORMAT_VERSION,
    }
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in info.items()}, notes


def to_imucal_text(doc: CalibrationDoc, gyr_unit: str = "deg/s") -> tuple[str, list[str]]:
    info, notes = to_imucal(doc, gyr_unit)
    return json.dumps(info, indent=4) + "\n", notes


def from_imucal(info: dict, path: Path) -> CalibrationDoc:
    """imucal's Ferraris (or Turntable) calibration JSON -> benchctl's model, in SI (inverse of to_imucal)."""
    if info.get("cal_type") not in ("Ferraris", "Turntable"):
        raise InputError(f"{path}: cal_type: expected imucal's 'Ferraris' or 'Turntable' calibration, got "
                         f"{info.get('cal_type')!r}")
    if str(info.get("_format_version")) != FORMAT_VERSION:
        raise InputError(f"{path}: _format_version: expected imucal's {FORMAT_VERSION!r}, got "
                         f"{info.get('_format_version')!r}")
    mats = {}
    for key, shape in (("K_a", (3, 3)), ("R_a", (3, 3)), ("b_a", (3,)), ("K_g", (3, 3)), ("R_g", (3, 3)),
                       ("K_ga", (3, 3)), ("b_g", (3,))):
        try:
            a = np.asarray(info[key], float)
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: {key}: expected numbers of shape {shape}") from None
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise InputError(f"{path}: {key}: expected finite numbers of shape {shape}, got shape {a.shape}")
        mats[key] = a
    if info.get("acc_unit", "m/s^2") != "m/s^2":
        raise InputError(f"{path}: acc_unit: expected 'm/s^2' (benchctl calibrates to SI), got {info['acc_unit']!r}")
    gyr_unit, from_gyr = info.get("gyr_unit", "deg/s"), info.get("from_gyr_unit") or "counts"
    if gyr_unit not in RAD_PER:
        raise InputError(f"{path}: gyr_unit: expected one of {', '.join(RAD_PER)}, got {gyr_unit!r}")
    c_out = 1.0 / RAD_PER[gyr_unit]
    c_in = RAD_PER.get(from_gyr, 1.0)  # a raw unit (counts, a.u.) maps as it is
    M_a = np.linalg.inv(mats["R_a"]) @ np.linalg.inv(mats["K_a"])
    M_g = np.linalg.inv(mats["R_g"]) @ np.linalg.inv(mats["K_g"])
    S_f, S_w = M_a, M_g / (c_out * c_in)
    G = -M_g @ mats["K_ga"] / c_out
    cal = Calibration(S_f=S_f, b_f=-M_a @ mats["b_a"], S_w=S_w, b_w=-M_g @ mats["b_g"] / c_out, gauge="imucal",
                      method=f"imucal {info['cal_type']}", source={"file": str(path), "comment": info.get("comment")},
                      G=G)
    raw = {"accelerometer": info.get("from_acc_unit") or "counts",
           "gyroscope": "rad/s" if from_gyr in RAD_PER else from_gyr}
    return CalibrationDoc(cal=cal, path=path, raw_units=raw, raw_units_from=f"{path} (from_acc_unit, from_gyr_unit)")

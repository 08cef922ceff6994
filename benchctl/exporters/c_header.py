"""A C header a firmware includes: the calibration's matrices and biases as constants, the model in comments and
a ``static inline`` function that applies it (C99, no library calls)."""

from __future__ import annotations

import re

import numpy as np

from benchctl.errors import InputError
from benchctl.exporters import CalibrationDoc

CTYPES = {"float": ("%.9g", "f"), "double": ("%.17g", "")}  # digits that round-trip the type


def _literal(x: float, ctype: str) -> str:
    fmt, suffix = CTYPES[ctype]
    text = fmt % x
    if not re.search(r"[.eEn]", text):  # "1" -> "1.0": "1f" is not a C literal
        text += ".0"
    return text + suffix


def _array(name: str, values, ctype: str) -> str:
    a = np.asarray(values, float)
    if a.ndim == 1:
        body = ", ".join(_literal(x, ctype) for x in a)
        return f"static const {ctype} {name}[3] = {{{body}}};"
    rows = ",\n    ".join("{" + ", ".join(_literal(x, ctype) for x in row) + "}" for row in a)
    return f"static const {ctype} {name}[3][3] = {{\n    {rows}}};"


def to_c_header(doc: CalibrationDoc, prefix: str = "BENCHCTL_IMU", ctype: str = "float") -> tuple[str, list[str]]:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise InputError(f"--prefix: expected a C identifier (letters, digits, _), got {prefix!r}")
    if ctype not in CTYPES:
        raise InputError(f"--ctype: expected one of {', '.join(CTYPES)}, got {ctype!r}")
    cal, P, fn = doc.cal, prefix.upper(), prefix.lower()
    G = doc.G
    k_f, k_w = getattr(cal, "temp_coeff_f", None), getattr(cal, "temp_coeff_w", None)
    temp = k_f is not None and k_w is not None
    acc_u, gyr_u = doc.raw_units["accelerometer"], doc.raw_units["gyroscope"]
    model_w = "w = S_w w' + b_w" + (" + G f" if G is not None else "")
    bias_t = " (b(T) = b + k (T - T_ref))" if temp else ""
    lines = [
        f"/* IMU calibration exported by benchctl from {doc.path.name}",
        f" * IMU {cal.imu.get('serial', '?')}, method {cal.method}, gauge {cal.gauge}, run "
        f"{cal.source.get('run', '?')}, created {cal.source.get('created', '?')}",
        " *",
        f" * Model (benchctl-calibration/1, DESIGN.md sections 3 and 8){bias_t}:",
        f" *   f = S_f f' + b_f        f: specific force, m/s^2;  f': raw accelerometer, {acc_u}",
        f" *   {model_w:<23} w: angular rate, rad/s;    w': raw gyro, {gyr_u}",
    ]
    if G is not None:
        lines.append(" *   G: the gyro's g-sensitivity, (rad/s)/(m/s^2), acting on the calibrated f")
    lines += [
        " * Matrices are row-major: S[i][j] takes raw axis j into calibrated axis i.",
        " * *_STD: 1-sigma uncertainties of the same entries (0 where not estimated).",
        " */",
        f"#ifndef {P}_CALIBRATION_H",
        f"#define {P}_CALIBRATION_H",
        "",
        f'#define {P}_SERIAL "{cal.imu.get("serial", "")}"',
    ]

    for name, value, sd in (("ACC_S", cal.S_f, cal.S_f_std), ("ACC_B", cal.b_f, cal.b_f_std),
                            ("GYR_S", cal.S_w, cal.S_w_std), ("GYR_B", cal.b_w, cal.b_w_std)):
        lines += [_array(f"{P}_{name}", value, ctype),
                  _array(f"{P}_{name}_STD", np.zeros(np.shape(value)) if sd is None else sd, ctype)]
    if G is not None:
        lines.append(_array(f"{P}_GYR_G", G, ctype))
    if temp:
        lines += [_array(f"{P}_ACC_K", k_f, ctype), _array(f"{P}_GYR_K", k_w, ctype),
                  f"static const {ctype} {P}_T_REF_C = {_literal(float(cal.temp_ref_c or 0.0), ctype)};"]
    t_arg = f", {ctype} temperature_c" if temp else ""
    lines += [
        "",
        f"/* acc = S_f acc_raw + b_f; gyr = S_w gyr_raw + b_w{' + G acc' if G is not None else ''}"
        f"{' (biases at temperature_c, deg C)' if temp else ''} */",
        f"static inline void {fn}_calibrate(const {ctype} acc_raw[3], const {ctype} gyr_raw[3]{t_arg},",
        f"                                  {ctype} acc[3], {ctype} gyr[3])",
        "{",
        "    int i;",
        "    for (i = 0; i < 3; ++i) {",
        f"        acc[i] = {P}_ACC_S[i][0] * acc_raw[0] + {P}_ACC_S[i][1] * acc_raw[1] + {P}_ACC_S[i][2] * acc_raw[2]"
        f" + {P}_ACC_B[i]{f' + {P}_ACC_K[i] * (temperature_c - {P}_T_REF_C)' if temp else ''};",
        "    }",
        "    for (i = 0; i < 3; ++i) {",
        f"        gyr[i] = {P}_GYR_S[i][0] * gyr_raw[0] + {P}_GYR_S[i][1] * gyr_raw[1] + {P}_GYR_S[i][2] * gyr_raw[2]"
        f" + {P}_GYR_B[i]{f' + {P}_GYR_K[i] * (temperature_c - {P}_T_REF_C)' if temp else ''}"
        + (f"\n               + {P}_GYR_G[i][0] * acc[0] + {P}_GYR_G[i][1] * acc[1] + {P}_GYR_G[i][2] * acc[2]"
           if G is not None else "") + ";",
        "    }",
        "}",
        "",
        f"#endif /* {P}_CALIBRATION_H */",
    ]
    notes = [f"raw units {acc_u}, {gyr_u} ({doc.raw_units_from}); {ctype} constants"]
    return "\n".join(lines) + "\n", notes

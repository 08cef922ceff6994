"""kalibr's IMU YAML (``imu.yaml`` for ``kalibr_calibrate_imu_camera --imu``): the noise densities and bias
random walks of the calibration's ``noise`` section (DESIGN.md section 8, estimated from a run's stops).

kalibr takes one value per triad and quantity; the largest axis is written (kalibr's filter then trusts the
sensor no more than its worst axis), the three axes in a comment. Units: kalibr's noise density is per sqrt(Hz)
(m/s^2/sqrt(Hz), rad/s/sqrt(Hz)), its random walk per sqrt(Hz) of the bias rate (m/s^3/sqrt(Hz),
rad/s^2/sqrt(Hz)), which is benchctl's random walk per sqrt(s) of the bias. A calibration without ``noise`` is
refused: no numbers are invented. The scale, misalignment and bias are not part of kalibr's IMU YAML (apply
them to the data first: ``benchctl apply``).
"""

from __future__ import annotations

import math

import numpy as np
import yaml

from benchctl.errors import InputError
from benchctl.exporters import CalibrationDoc

KEYS = (("accelerometer", "white_density", "accelerometer_noise_density", "m/s^2/sqrt(Hz)", "white noise"),
        ("accelerometer", "random_walk", "accelerometer_random_walk", "m/s^3/sqrt(Hz)", "bias random walk"),
        ("gyroscope", "white_density", "gyroscope_noise_density", "rad/s/sqrt(Hz)", "white noise"),
        ("gyroscope", "random_walk", "gyroscope_random_walk", "rad/s^2/sqrt(Hz)", "bias random walk"))


def _values(doc: CalibrationDoc, triad: str, key: str) -> np.ndarray:
    noise = doc.noise
    if noise is None:
        raise InputError(f"{doc.path}: no noise section: kalibr's IMU YAML needs the noise densities and bias random "
                         "walks, which benchctl solve estimates from a run's stops (noise: {accelerometer: "
                         "{white_density, random_walk}, gyroscope: {...}}); nothing written")
    value = (noise.get(triad) or {}).get(key) if isinstance(noise.get(triad), dict) else None
    if value is None:
        raise InputError(f"{doc.path}: noise.{triad}.{key}: not in the calibration (not estimated); kalibr's IMU "
                         "YAML needs it; nothing written")
    try:
        arr = np.asarray(value, float).reshape(-1)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.size != 3 or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InputError(f"{doc.path}: noise.{triad}.{key}: expected three non-negative numbers, got {value!r}")
    return arr


def _yaml_line(key: str, value) -> str:
    """``key: value`` as YAML 1.1 reads it back (kalibr reads with PyYAML: 3e-05 would be a string, 3.0e-05 not)."""
    return yaml.safe_dump({key: value}, width=1000).strip()


def to_kalibr(doc: CalibrationDoc, rate_hz: float | None = None, topic: str = "/imu0") -> tuple[str, list[str]]:
    rate = rate_hz if rate_hz is not None else doc.sample_rate_hz
    if rate is None or not (rate > 0 and math.isfinite(rate)):
        raise InputError(f"{doc.path}: the sample rate is not known (the run is not at hand); give --rate HZ "
                         "(kalibr's update_rate)")
    lines = [f"# kalibr IMU configuration, exported by benchctl from {doc.path.name} (method {doc.cal.method}, IMU "
             f"{doc.cal.imu.get('serial', '?')})",
             "# noise from the run's stops (Allan deviation); one value per triad: the largest axis (x, y, z in the "
             "comment)"]
    for triad, key, name, unit, what in KEYS:
        v = _values(doc, triad, key)
        lines.append(f"{_yaml_line(name, float(v.max()))}  # {unit}, {what}; x, y, z: "
                     + ", ".join(f"{x:.4g}" for x in v))
    lines += [_yaml_line("rostopic", topic), f"{_yaml_line('update_rate', float(rate))}  # Hz"]
    notes = ["kalibr's IMU YAML has no scale, misalignment or bias: apply them to the data first (benchctl apply)"]
    return "\n".join(lines) + "\n", notes

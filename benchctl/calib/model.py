"""The calibration model f = S_f f' + b_f, w = S_w w' + b_w + G f (seed paper eq. 1; DESIGN.md sections 3, 8).

Holds a result (values, uncertainties, optional covariance), applies it to raw samples, moves it between the
two gauges, reads and writes the ``benchctl-calibration/1`` file (DESIGN.md section 5) and compares it with a
truth after removing the unobservable common rotation (orthogonal Procrustes over [S_f S_w], section 7).

Parameter vector order (used by every solver's covariance): vec_row(S_f) (9), b_f (3), vec_row(S_w) (9),
b_w (3), then lever arm r (3) when estimated, then vec_row(G) (9) when the g-sensitivity is estimated, then the
bias temperature coefficients k_f (3), k_w (3) when estimated (:meth:`Calibration.layout`).

Optional parts (DESIGN.md section 8, the sensor engineer's format):
- G (3x3, (rad/s)/(m/s^2)): the gyro's g-sensitivity acting on the calibrated specific force f.
- Temperature: biases b(T) = b + k (T - T_ref), T_ref the run's mean temperature (so b is the run's bias).
- ``noise``: white density, bias instability and random walk per channel from the stops (benchctl.calib.noise).
- ``bias_path``: the wandering part of the biases per segment (calibrated units, about the reported mean bias)
  when a drift model was fitted; the reported bias is the run's mean bias and its sigma that of the mean.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

FORMAT = "benchctl-calibration/1"
MODEL = "f = S_f f' + b_f; w = S_w w' + b_w"
MODEL_G = "f = S_f f' + b_f; w = S_w w' + b_w + G f"
GAUGES = ("symmetric", "upper-triangular")
METHODS = ("fft", "ekf", "mle", "truth")
G0 = 9.80665  # m/s^2 per g, for reporting biases in mg


class CalibrationFileError(ValueError):
    """A calibration file that cannot be read; the message names the file and key."""


@dataclass
class Calibration:
    """One calibration result. Matrices are 3x3, biases 3-vectors (m/s^2, rad/s), lever arm in m (z frame)."""

    S_f: np.ndarray
    b_f: np.ndarray
    S_w: np.ndarray
    b_w: np.ndarray
    gauge: str = "symmetric"
    method: str = "fft"
    lever_arm_m: np.ndarray | None = None
    covariance: np.ndarray | None = None  # over the parameter vector (module docstring), in this gauge
    S_f_std: np.ndarray | None = None
    b_f_std: np.ndarray | None = None
    S_w_std: np.ndarray | None = None
    b_w_std: np.ndarray | None = None
    lever_arm_std: np.ndarray | None = None
    G: np.ndarray | None = None  # g-sensitivity, (rad/s)/(m/s^2), when estimated
    G_std: np.ndarray | None = None
    temp_coeff_f: np.ndarray | None = None  # bias temperature coefficients, m/s^2/K and rad/s/K
    temp_coeff_w: np.ndarray | None = None
    temp_coeff_f_std: np.ndarray | None = None
    temp_coeff_w_std: np.ndarray | None = None
    temp_ref_c: float | None = None  # the temperature the biases refer to (deg C)
    noise: dict | None = None  # DESIGN.md section 8 noise section
    bias_path: dict | None = None  # drift model: the biases' wandering part per segment
    residuals: dict = field(default_factory=dict)  # accel_rms (m/s^2), gyro_rms (rad/s), ...
    imu: dict = field(default_factory=dict)  # serial, model, ...
    source: dict = field(default_factory=dict)  # run, created, procedure, ...
    extra: dict = field(default_factory=dict)  # solver diagnostics (tilt, rates, consistency, ...)

    def __post_init__(self):
        self.S_f, self.S_w = np.asarray(self.S_f, float), np.asarray(self.S_w, float)
        self.b_f, self.b_w = np.asarray(self.b_f, float), np.asarray(self.b_w, float)
        for name in ("lever_arm_m", "G", "temp_coeff_f", "temp_coeff_w"):
            if getattr(self, name) is not None:
                setattr(self, name, np.asarray(getattr(self, name), float))
        if (self.temp_coeff_f is None) != (self.temp_coeff_w is None):
            raise ValueError("temperature coefficients come for both triads or neither")
        if self.covariance is not None:
            self._stds_from_covariance()

    # -- parameter vector --------------------------------------------------------------------------------
    def layout(self) -> dict[str, slice]:
        """Slices of the parameter vector (module docstring): S_f, b_f, S_w, b_w[, r][, G][, k_f, k_w]."""
        out, i = {}, 0
        for name, n, present in (("S_f", 9, True), ("b_f", 3, True), ("S_w", 9, True), ("b_w", 3, True),
                                 ("r", 3, self.lever_arm_m is not None), ("G", 9, self.G is not None),
                                 ("k_f", 3, self.temp_coeff_f is not None),
                                 ("k_w", 3, self.temp_coeff_w is not None)):
            if present:
                out[name] = slice(i, i + n)
                i += n
        return out

    def vector(self) -> np.ndarray:
        parts = [self.S_f.ravel(), self.b_f, self.S_w.ravel(), self.b_w]
        for value in (self.lever_arm_m, self.G, self.temp_coeff_f, self.temp_coeff_w):
            if value is not None:
                parts.append(np.ravel(value))
        return np.concatenate(parts)

    def _stds_from_covariance(self) -> None:
        std = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        lay = self.layout()
        if std.size != lay["b_w"].stop + sum(sl.stop - sl.start for k, sl in lay.items() if k in
                                             ("r", "G", "k_f", "k_w")):
            raise ValueError(f"covariance of size {std.size} does not match the parameter vector {list(lay)}")
        self.S_f_std, self.b_f_std = std[lay["S_f"]].reshape(3, 3), std[lay["b_f"]]
        self.S_w_std, self.b_w_std = std[lay["S_w"]].reshape(3, 3), std[lay["b_w"]]
        if "r" in lay:
            self.lever_arm_std = std[lay["r"]]
        if "G" in lay:
            self.G_std = std[lay["G"]].reshape(3, 3)
        if "k_f" in lay:
            self.temp_coeff_f_std, self.temp_coeff_w_std = std[lay["k_f"]], std[lay["k_w"]]

    # -- use ---------------------------------------------------------------------------------------------
    def apply(self, accel_raw: np.ndarray, gyro_raw: np.ndarray, temperature_c=None):
        """Calibrated specific force (N,3) m/s^2 and angular rate (N,3) rad/s from raw samples:
        f = S_f f' + b_f(T), w = S_w w' + b_w(T) + G f, with b(T) = b + k (T - T_ref) when the calibration has
        temperature coefficients (``temperature_c``: deg C per sample or one value; without it the biases at
        the reference temperature are used)."""
        f = accel_raw @ self.S_f.T + self.b_f
        w = gyro_raw @ self.S_w.T + self.b_w
        if self.temp_coeff_f is not None and temperature_c is not None:
            dT = np.asarray(temperature_c, float) - float(self.temp_ref_c or 0.0)
            dT = dT[..., None] if np.ndim(dT) else dT
            f = f + dT * self.temp_coeff_f
            w = w + dT * self.temp_coeff_w
        if self.G is not None:
            w = w + f @ self.G.T
        return f, w

    def rotated(self, U: np.ndarray) -> "Calibration":
        """The same calibration expressed in a frame rotated by U (S -> U S, b -> U b, r -> U r, G -> U G U^T,
        k -> U k)."""
        def rot(v):
            return None if v is None else U @ v

        return replace(
            self,
            S_f=U @ self.S_f, b_f=U @ self.b_f, S_w=U @ self.S_w, b_w=U @ self.b_w,
            lever_arm_m=rot(self.lever_arm_m), G=None if self.G is None else U @ self.G @ U.T,
            temp_coeff_f=rot(self.temp_coeff_f), temp_coeff_w=rot(self.temp_coeff_w),
            covariance=None,
        )

    def in_gauge(self, gauge: str) -> "Calibration":
        """This calibration in ``gauge``; the covariance (if any) is carried through the gauge map's Jacobian."""
        if gauge not in GAUGES:
            raise ValueError(f"gauge must be one of {GAUGES}, got {gauge!r}")
        out = self.rotated(gauge_rotation(self.S_f, gauge))
        out.gauge = gauge
        if self.covariance is not None:
            J = _gauge_map_jacobian(self.vector(), gauge, self.layout())
            out.covariance = J @ self.covariance @ J.T
            out._stds_from_covariance()
        else:
            # without a covariance, stds are kept as the best available first-order figure
            for name in ("S_f_std", "b_f_std", "S_w_std", "b_w_std", "lever_arm_std", "G_std", "temp_coeff_f_std",
                         "temp_coeff_w_std"):
                setattr(out, name, getattr(self, name))
        return out

    # -- file --------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        def triad(S, b, S_std, b_std):
            d = {"matrix": S.tolist(), "bias": b.tolist()}
            if S_std is not None:
                d["matrix_std"] = np.asarray(S_std).tolist()
            if b_std is not None:
                d["bias_std"] = np.asarray(b_std).tolist()
            return d

        d = {
            "format": FORMAT,
            "model": MODEL if self.G is None else MODEL_G,
            "gauge": self.gauge,
            "method": self.method,
            "imu": dict(self.imu),
            "accelerometer": triad(self.S_f, self.b_f, self.S_f_std, self.b_f_std),
            "gyroscope": triad(self.S_w, self.b_w, self.S_w_std, self.b_w_std),
        }
        if self.G is not None:
            d["gyroscope"]["g_sensitivity"] = self.G.tolist()
            if self.G_std is not None:
                d["gyroscope"]["g_sensitivity_std"] = np.asarray(self.G_std).tolist()
        if self.lever_arm_m is not None:
            d["lever_arm"] = self.lever_arm_m.tolist()
            if self.lever_arm_std is not None:
                d["lever_arm_std"] = np.asarray(self.lever_arm_std).tolist()
        if self.temp_coeff_f is not None:
            d["temperature"] = {"reference_c": _plain(self.temp_ref_c),
                                "accelerometer_bias_coefficient": self.temp_coeff_f.tolist(),
                                "gyroscope_bias_coefficient": self.temp_coeff_w.tolist()}
            if self.temp_coeff_f_std is not None:
                d["temperature"]["accelerometer_bias_coefficient_std"] = np.asarray(self.temp_coeff_f_std).tolist()
                d["temperature"]["gyroscope_bias_coefficient_std"] = np.asarray(self.temp_coeff_w_std).tolist()
        if self.noise is not None:
            d["noise"] = _plain(self.noise)
        if self.bias_path is not None:
            d["bias_path"] = _plain(self.bias_path)
        d["residuals"] = {k: _plain(v) for k, v in self.residuals.items()}
        d["source"] = {k: _plain(v) for k, v in self.source.items()}
        if self.extra:
            d["extra"] = {k: _plain(v) for k, v in self.extra.items()}
        return d

    def write(self, path) -> Path:
        """Write the calibration file atomically (temporary file, then rename)."""
        path = Path(path)
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120)
        _atomic_write(path, text)
        return path

    @classmethod
    def from_dict(cls, d: dict, where: str = "<calibration>") -> "Calibration":
        if not isinstance(d, dict):
            raise CalibrationFileError(f"{where}: expected a mapping at the top level")
        if d.get("format") != FORMAT:
            raise CalibrationFileError(f"{where}: format: expected {FORMAT!r}, got {d.get('format')!r}")

        def arr(section, key, shape, required=True):
            try:
                value = d[section][key]
            except (KeyError, TypeError):
                if required:
                    raise CalibrationFileError(f"{where}: {section}.{key}: missing") from None
                return None
            a = np.asarray(value, float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise CalibrationFileError(f"{where}: {section}.{key}: expected finite numbers of shape {shape}")
            return a

        lever = d.get("lever_arm")
        temp = d.get("temperature") if isinstance(d.get("temperature"), dict) else None

        def temp_arr(key):
            if temp is None or temp.get(key) is None:
                return None
            a = np.asarray(temp[key], float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise CalibrationFileError(f"{where}: temperature.{key}: expected 3 finite numbers")
            return a

        if temp is not None and (temp_arr("accelerometer_bias_coefficient") is None
                                 or temp_arr("gyroscope_bias_coefficient") is None):
            raise CalibrationFileError(f"{where}: temperature: expected accelerometer_bias_coefficient and "
                                       "gyroscope_bias_coefficient (3 numbers each)")
        return cls(
            G=arr("gyroscope", "g_sensitivity", (3, 3), False),
            G_std=arr("gyroscope", "g_sensitivity_std", (3, 3), False),
            temp_coeff_f=temp_arr("accelerometer_bias_coefficient"),
            temp_coeff_w=temp_arr("gyroscope_bias_coefficient"),
            temp_coeff_f_std=temp_arr("accelerometer_bias_coefficient_std"),
            temp_coeff_w_std=temp_arr("gyroscope_bias_coefficient_std"),
            temp_ref_c=None if temp is None else temp.get("reference_c"),
            noise=d.get("noise") if isinstance(d.get("noise"), dict) else None,
            bias_path=d.get("bias_path") if isinstance(d.get("bias_path"), dict) else None,
            S_f=arr("accelerometer", "matrix", (3, 3)), b_f=arr("accelerometer", "bias", (3,)),
            S_w=arr("gyroscope", "matrix", (3, 3)), b_w=arr("gyroscope", "bias", (3,)),
            S_f_std=arr("accelerometer", "matrix_std", (3, 3), False),
            b_f_std=arr("accelerometer", "bias_std", (3,), False),
            S_w_std=arr("gyroscope", "matrix_std", (3, 3), False),
            b_w_std=arr("gyroscope", "bias_std", (3,), False),
            gauge=d.get("gauge", "symmetric"), method=d.get("method", ""),
            lever_arm_m=None if lever is None else np.asarray(lever, float),
            lever_arm_std=None if d.get("lever_arm_std") is None else np.asarray(d["lever_arm_std"], float),
            residuals=dict(d.get("residuals") or {}), imu=dict(d.get("imu") or {}),
            source=dict(d.get("source") or {}), extra=dict(d.get("extra") or {}),
        )

    @classmethod
    def read(cls, path) -> "Calibration":
        path = Path(path)
        try:
            d = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise CalibrationFileError(f"{path}: not valid YAML: {exc}") from None
        return cls.from_dict(d, str(path))

    # -- summary -----------------------------------------------------------------------------------------
    def summary(self) -> str:
        """Parameters with units a technician reads (ppm, mrad, mg, deg/h beside SI) and their 1-sigma."""
        lines = [f"method {self.method}, gauge {self.gauge}"]

        def pm(std, i, j=None, k=1.0):
            if std is None:
                return ""
            s = std[i] if j is None else std[i, j]
            return f" +- {s * k:.3g}"

        for name, S, b, Sd, bd, bunit in (
            ("accelerometer", self.S_f, self.b_f, self.S_f_std, self.b_f_std, ("mg", 1e3 / G0, "m/s^2")),
            ("gyroscope", self.S_w, self.b_w, self.S_w_std, self.b_w_std, ("deg/h", np.degrees(1) * 3600, "rad/s")),
        ):
            lines.append(f"{name}:")
            for i, ax in enumerate("xyz"):
                lines.append(f"  scale {ax}: {(S[i, i] - 1) * 1e6:+.1f} ppm{pm(Sd, i, i, 1e6)}")
            for i, j in ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)):
                lines.append(f"  misalignment {'xyz'[i]}{'xyz'[j]}: {S[i, j] * 1e3:+.4f} mrad{pm(Sd, i, j, 1e3)}")
            u, k, si = bunit
            for i, ax in enumerate("xyz"):
                lines.append(f"  bias {ax}: {b[i] * k:+.4g} {u}{pm(bd, i, None, k)} ({b[i]:+.4e} {si})")
        if self.G is not None:
            k = np.degrees(1) * 3600 * G0  # (rad/s)/(m/s^2) -> (deg/h)/g
            lines.append("g-sensitivity (deg/h per g):")
            for i, ax in enumerate("xyz"):
                lines.append(f"  {ax}: " + "  ".join(
                    f"{self.G[i, j] * k:+.3g}{pm(self.G_std, i, j, k)}" for j in range(3)))
        if self.temp_coeff_f is not None:
            lines.append(f"bias temperature coefficients (about {self.temp_ref_c:.2f} deg C):")
            for name, kc, kd, u, scale in (("accelerometer", self.temp_coeff_f, self.temp_coeff_f_std, "mg/K",
                                            1e3 / G0),
                                           ("gyroscope", self.temp_coeff_w, self.temp_coeff_w_std, "deg/h/K",
                                            np.degrees(1) * 3600)):
                lines.append(f"  {name}: " + ", ".join(f"{kc[i] * scale:+.3g}{pm(kd, i, None, scale)}"
                                                       for i in range(3)) + f" {u}")
        if self.lever_arm_m is not None:
            lines.append("lever arm: " + ", ".join(f"{v * 1e3:+.2f}" for v in self.lever_arm_m) + " mm")
        if self.noise:
            from benchctl.calib.noise import noise_summary

            lines += noise_summary(self.noise)
        if self.bias_path:
            lines.append(f"bias drift modelled: {len(self.bias_path.get('t', []))} segment biases about the "
                         "run's mean (bias_path in the file)")
        for key, value in self.residuals.items():
            lines.append(f"residual {key}: {value:.3g}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- gauges
def gauge_rotation(S_f: np.ndarray, gauge: str) -> np.ndarray:
    """The rotation U that puts a calibration into ``gauge`` (S_f -> U S_f symmetric positive definite, or
    upper triangular with a positive diagonal)."""
    if gauge == "symmetric":
        from scipy.linalg import polar  # imported here: every command reads this module, few need scipy

        U, _ = polar(S_f, side="right")  # S_f = U P
        return U.T
    if gauge == "upper-triangular":
        Q, R = np.linalg.qr(S_f)
        D = np.diag(np.sign(np.diag(R)))
        Q = Q @ D  # make R's diagonal positive
        if np.linalg.det(Q) < 0:
            raise ValueError("S_f has a negative determinant: an axis is reversed, no proper gauge exists")
        return Q.T
    raise ValueError(f"gauge must be one of {GAUGES}, got {gauge!r}")


def _gauge_map(vec: np.ndarray, gauge: str, layout: dict) -> np.ndarray:
    S_f = vec[0:9].reshape(3, 3)
    U = gauge_rotation(S_f, gauge)
    out = vec.copy()
    for name, sl in layout.items():
        if sl.stop - sl.start == 9:  # matrices: S -> U S; G -> U G U^T
            M = vec[sl].reshape(3, 3)
            out[sl] = (U @ M @ (U.T if name == "G" else np.eye(3))).ravel()
        else:  # vectors: biases, lever arm, temperature coefficients
            out[sl] = U @ vec[sl]
    return out


def _gauge_map_jacobian(vec: np.ndarray, gauge: str, layout: dict, h: float = 1e-7) -> np.ndarray:
    n = vec.size
    J = np.empty((n, n))
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        J[:, i] = (_gauge_map(vec + d, gauge, layout) - _gauge_map(vec - d, gauge, layout)) / (2 * h)
    return J


# ----------------------------------------------------------------------------------------------- truth comparison
def procrustes_rotation(estimate: Calibration, truth: Calibration) -> np.ndarray:
    """The proper rotation U minimising ||U [S_f S_w]_est - [S_f S_w]_true||_F."""
    A = np.hstack([estimate.S_f, estimate.S_w])
    B = np.hstack([truth.S_f, truth.S_w])
    from scipy.spatial.transform import Rotation

    rot, _ = Rotation.align_vectors(B.T, A.T)
    return rot.as_matrix()


_OFF = ~np.eye(3, dtype=bool)


def parameter_errors(estimate: Calibration, truth: Calibration) -> dict:
    """Gauge-free errors of one estimate: per triad the 3 scale-factor, 6 misalignment and 3 bias errors."""
    est = estimate.rotated(procrustes_rotation(estimate, truth))
    out = {}
    for name, dS, db in (("accelerometer", est.S_f - truth.S_f, est.b_f - truth.b_f),
                         ("gyroscope", est.S_w - truth.S_w, est.b_w - truth.b_w)):
        out[name] = {"scale": np.diag(dS).copy(), "misalignment": dS[_OFF], "bias": db}
    if est.G is not None or truth.G is not None:  # an estimate without G says G = 0
        G_est = np.zeros((3, 3)) if est.G is None else est.G
        G_true = np.zeros((3, 3)) if truth.G is None else truth.G
        out["gyroscope"]["g_sensitivity"] = (G_est - G_true).ravel()
    return out


def normalised_errors(estimate: Calibration, truth: Calibration) -> np.ndarray | None:
    """(estimate - truth) / reported 1-sigma per parameter of the file vector (lever arm when both have it),
    in the estimate's gauge, where the gauge leaves no freedom; None without a 1-sigma (the covariance, or the
    standard deviations of a result file). Their mean square is the NEES per degree of freedom of a diagonal
    check: about 1 for an honest sigma."""
    if estimate.S_f_std is None or estimate.S_w_std is None:
        return None
    t = truth.in_gauge(estimate.gauge) if truth.gauge != estimate.gauge else truth
    est_parts, true_parts, std_parts = [], [], []
    pairs = [(estimate.S_f, t.S_f, estimate.S_f_std), (estimate.b_f, t.b_f, estimate.b_f_std),
             (estimate.S_w, t.S_w, estimate.S_w_std), (estimate.b_w, t.b_w, estimate.b_w_std),
             (estimate.lever_arm_m, t.lever_arm_m, estimate.lever_arm_std),
             (estimate.G, t.G if t.G is not None else (None if estimate.G is None else np.zeros((3, 3))),
              estimate.G_std),
             (estimate.temp_coeff_f, t.temp_coeff_f, estimate.temp_coeff_f_std),
             (estimate.temp_coeff_w, t.temp_coeff_w, estimate.temp_coeff_w_std)]
    for e, v, sd in pairs:  # the parts both have, with a 1-sigma
        if e is not None and v is not None and sd is not None:
            est_parts.append(np.ravel(e)), true_parts.append(np.ravel(v)), std_parts.append(np.ravel(sd))
    e, v, std = (np.concatenate(x) for x in (est_parts, true_parts, std_parts))
    ok = std > 0
    return (e - v)[ok] / std[ok]


def truth_comparison(estimate: Calibration, truth: Calibration) -> str:
    """Lines for a simulated run: largest gauge-free errors per triad and the normalised errors."""
    errors = parameter_errors(estimate, truth)
    lines = ["against sim-truth.yaml (gauge removed), largest |error|:"]
    for triad, unit in (("accelerometer", "m/s^2"), ("gyroscope", "rad/s")):
        e = errors[triad]
        lines.append(f"  {triad:<14} scale {abs(e['scale']).max():.2e}  misalignment "
                     f"{abs(e['misalignment']).max():.2e} rad  bias {abs(e['bias']).max():.2e} {unit}")
    z = normalised_errors(estimate, truth)
    if z is not None and len(z):
        lines.append(f"  error / reported sigma: {normalised_summary(z)} (an honest sigma gives RMS about 1)")
    return "\n".join(lines)


def normalised_summary(z: np.ndarray) -> str:
    """'RMS r, largest m over n parameters' of normalised errors (:func:`normalised_errors`)."""
    return f"RMS {np.sqrt(np.mean(z**2)):.2f}, largest {np.max(np.abs(z)):.2f} over {len(z)} parameters"


def j_metrics(errors: list[dict] | dict) -> dict:
    """J1 (scale factors), J2 (misalignments), J3 (biases) per triad: RMS over entries and trials
    (DESIGN.md section 7)."""
    errors = [errors] if isinstance(errors, dict) else errors
    out = {}
    for triad in ("accelerometer", "gyroscope"):
        out[triad] = {
            j: float(np.sqrt(np.mean(np.concatenate([e[triad][k] for e in errors]) ** 2)))
            for j, k in (("J1", "scale"), ("J2", "misalignment"), ("J3", "bias"))
        }
    return out


def truth_calibration(S_f, b_f, S_w, b_w, lever_arm_m=None, gauge: str = "symmetric", **meta) -> Calibration:
    """A simulator's truth as a calibration in ``gauge`` (so it compares directly with results); ``meta`` may
    carry G and the temperature coefficients too."""
    cal = Calibration(S_f=S_f, b_f=b_f, S_w=S_w, b_w=b_w, lever_arm_m=lever_arm_m, method="truth", **meta)
    return cal.in_gauge(gauge)


# ----------------------------------------------------------------------------------------------- helpers
def _plain(value):
    """YAML-safe plain Python value (numpy scalars and arrays to floats and lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise

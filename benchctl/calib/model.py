"""The calibration model f = S_f f' + b_f, w = S_w w' + b_w (seed paper eq. 1; DESIGN.md section 3).

Holds a result (values, uncertainties, optional covariance), applies it to raw samples, moves it between the
two gauges, reads and writes the ``benchctl-calibration/1`` file (DESIGN.md section 5) and compares it with a
truth after removing the unobservable common rotation (orthogonal Procrustes over [S_f S_w], section 7).

Parameter vector order (used by every solver's covariance): vec_row(S_f) (9), b_f (3), vec_row(S_w) (9),
b_w (3), then lever arm r (3) when estimated.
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
    residuals: dict = field(default_factory=dict)  # accel_rms (m/s^2), gyro_rms (rad/s), ...
    imu: dict = field(default_factory=dict)  # serial, model, ...
    source: dict = field(default_factory=dict)  # run, created, procedure, ...
    extra: dict = field(default_factory=dict)  # solver diagnostics (tilt, rates, consistency, ...)

    def __post_init__(self):
        self.S_f, self.S_w = np.asarray(self.S_f, float), np.asarray(self.S_w, float)
        self.b_f, self.b_w = np.asarray(self.b_f, float), np.asarray(self.b_w, float)
        if self.lever_arm_m is not None:
            self.lever_arm_m = np.asarray(self.lever_arm_m, float)
        if self.covariance is not None:
            self._stds_from_covariance()

    # -- parameter vector --------------------------------------------------------------------------------
    def vector(self) -> np.ndarray:
        parts = [self.S_f.ravel(), self.b_f, self.S_w.ravel(), self.b_w]
        if self.lever_arm_m is not None:
            parts.append(self.lever_arm_m)
        return np.concatenate(parts)

    def _stds_from_covariance(self) -> None:
        std = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        self.S_f_std, self.b_f_std = std[0:9].reshape(3, 3), std[9:12]
        self.S_w_std, self.b_w_std = std[12:21].reshape(3, 3), std[21:24]
        if std.size >= 27:
            self.lever_arm_std = std[24:27]

    # -- use ---------------------------------------------------------------------------------------------
    def apply(self, accel_raw: np.ndarray, gyro_raw: np.ndarray):
        """Calibrated specific force (N,3) m/s^2 and angular rate (N,3) rad/s from raw samples."""
        return accel_raw @ self.S_f.T + self.b_f, gyro_raw @ self.S_w.T + self.b_w

    def rotated(self, U: np.ndarray) -> "Calibration":
        """The same calibration expressed in a frame rotated by U (S -> U S, b -> U b, r -> U r)."""
        return replace(
            self,
            S_f=U @ self.S_f, b_f=U @ self.b_f, S_w=U @ self.S_w, b_w=U @ self.b_w,
            lever_arm_m=None if self.lever_arm_m is None else U @ self.lever_arm_m,
            covariance=None,
        )

    def in_gauge(self, gauge: str) -> "Calibration":
        """This calibration in ``gauge``; the covariance (if any) is carried through the gauge map's Jacobian."""
        if gauge not in GAUGES:
            raise ValueError(f"gauge must be one of {GAUGES}, got {gauge!r}")
        out = self.rotated(gauge_rotation(self.S_f, gauge))
        out.gauge = gauge
        if self.covariance is not None:
            J = _gauge_map_jacobian(self.vector(), gauge, self.lever_arm_m is not None)
            out.covariance = J @ self.covariance @ J.T
            out._stds_from_covariance()
        else:
            # without a covariance, stds are kept as the best available first-order figure
            for name in ("S_f_std", "b_f_std", "S_w_std", "b_w_std", "lever_arm_std"):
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
            "model": MODEL,
            "gauge": self.gauge,
            "method": self.method,
            "imu": dict(self.imu),
            "accelerometer": triad(self.S_f, self.b_f, self.S_f_std, self.b_f_std),
            "gyroscope": triad(self.S_w, self.b_w, self.S_w_std, self.b_w_std),
        }
        if self.lever_arm_m is not None:
            d["lever_arm"] = self.lever_arm_m.tolist()
            if self.lever_arm_std is not None:
                d["lever_arm_std"] = np.asarray(self.lever_arm_std).tolist()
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
        return cls(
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
        if self.lever_arm_m is not None:
            lines.append("lever arm: " + ", ".join(f"{v * 1e3:+.2f}" for v in self.lever_arm_m) + " mm")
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


def _gauge_map(vec: np.ndarray, gauge: str) -> np.ndarray:
    S_f = vec[0:9].reshape(3, 3)
    U = gauge_rotation(S_f, gauge)
    out = [(U @ S_f).ravel(), U @ vec[9:12], (U @ vec[12:21].reshape(3, 3)).ravel(), U @ vec[21:24]]
    if vec.size > 24:
        out.append(U @ vec[24:27])
    return np.concatenate(out)


def _gauge_map_jacobian(vec: np.ndarray, gauge: str, lever: bool, h: float = 1e-7) -> np.ndarray:
    n = vec.size
    J = np.empty((n, n))
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        J[:, i] = (_gauge_map(vec + d, gauge) - _gauge_map(vec - d, gauge)) / (2 * h)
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
    return out


def normalised_errors(estimate: Calibration, truth: Calibration) -> np.ndarray | None:
    """(estimate - truth) / reported 1-sigma per parameter of the file vector (lever arm when both have it),
    in the estimate's gauge, where the gauge leaves no freedom; None without a 1-sigma (the covariance, or the
    standard deviations of a result file). Their mean square is the NEES per degree of freedom of a diagonal
    check: about 1 for an honest sigma."""
    if estimate.covariance is not None:
        std = np.sqrt(np.clip(np.diag(estimate.covariance), 0.0, None))
    elif estimate.S_f_std is not None and estimate.S_w_std is not None:
        parts = [estimate.S_f_std.ravel(), estimate.b_f_std, estimate.S_w_std.ravel(), estimate.b_w_std]
        if estimate.lever_arm_m is not None and estimate.lever_arm_std is not None:
            parts.append(estimate.lever_arm_std)
        std = np.concatenate(parts)
    else:
        return None
    t = truth.in_gauge(estimate.gauge) if truth.gauge != estimate.gauge else truth
    e, v = estimate.vector(), t.vector()
    n = min(len(e), len(v), len(std))
    std = std[:n]
    ok = std > 0
    return (e[:n] - v[:n])[ok] / std[ok]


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
    """A simulator's truth as a calibration in ``gauge`` (so it compares directly with results)."""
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

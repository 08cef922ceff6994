"""Cramer-Rao lower bound of the multi-position model (``multipos_model.py``): the Fisher information of exactly
the residuals the solver fits, J1-J3 after removing the gauge as ``crlb.py`` does (first-order Procrustes).

For a recording the bound is evaluated at a calibration (the estimate, or a simulator's truth) with the
recording's own poses and motions; its problems name what the plan cannot determine.
"""

from __future__ import annotations

import math

import numpy as np

from benchctl.calib.crlb import CrlbResult, procrustes_projection
from benchctl.calib.experiment import NotObservable
from benchctl.calib.multipos import _inverse_fisher, _rank_problems, fit, prepare, state_from_calibration

_OFF = ~np.eye(3, dtype=bool)


def j_bounds(cov24: np.ndarray, S_f, b_f, S_w, b_w) -> tuple[dict, dict, np.ndarray]:
    """(J, per-entry std, gauge-free covariance) from a covariance over (vec S_f, b_f, vec S_w, b_w)."""
    L = procrustes_projection(S_f, b_f, S_w, b_w, 24)
    C = L @ cov24 @ L.T
    var = np.clip(np.diag(C), 0.0, None)
    J, std = {}, {}
    for triad, (k0, b0) in (("accelerometer", (0, 9)), ("gyroscope", (12, 21))):
        v = var[k0:k0 + 9].reshape(3, 3)
        groups = {"scale": np.diag(v), "misalignment": v[_OFF], "bias": var[b0:b0 + 3]}
        std[triad] = {k: np.sqrt(x) for k, x in groups.items()}
        J[triad] = {j: float(np.sqrt(np.mean(groups[k]))) for j, k in (("J1", "scale"), ("J2", "misalignment"),
                                                                        ("J3", "bias"))}
    return J, std, C


def bound(recording, calibration=None, sigma=None, gauge: str = "symmetric", g_sensitivity="auto",
          prep=None) -> CrlbResult:
    """The bound of the multi-position model for a recording at ``calibration`` (default: the solver's estimate
    from the same data). sigma: (sigma_f, sigma_w) per sample (default: the poses' scatter)."""
    prep = prep or prepare(recording, gauge, g_sensitivity, sigma=sigma)
    model = prep.model
    if sigma is not None:
        model.sigma_f = np.broadcast_to(np.asarray(sigma[0], float), 3).copy()
        model.sigma_w = np.broadcast_to(np.asarray(sigma[1], float), 3).copy()
    if calibration is None:
        st = fit(prep, reweight=False)[0]
    else:
        st = state_from_calibration(prep, calibration)
    model.group_scale = {}
    model.freeze_weights(st)
    _, J = model.evaluate(st)
    problems = _rank_problems(model, J)
    cov_x = _inverse_fisher(J) if not problems else np.linalg.pinv(J.T @ J)
    D = model.output_jacobian()
    cov = (D @ cov_x @ D.T)[:24, :24]
    S_f, b_f, S_w, b_w, _ = model.calibration_of(st)
    Jd, std, C = j_bounds(cov, S_f, b_f, S_w, b_w)
    text = []
    if problems:
        text.append("Not determined by this plan: " + ", ".join(problems) + ".")
    if not model.gyro:
        text.append("The motions do not observe the gyros: the bound is for the accelerometer alone.")
        Jd["gyroscope"] = {k: math.inf for k in ("J1", "J2", "J3")}
    text += [n for n in prep.notes if n.startswith("Ferraris")]
    A = J.T @ J
    ev = np.linalg.eigvalsh(A / np.outer(np.sqrt(np.diag(A)), np.sqrt(np.diag(A))))
    return CrlbResult(J=Jd, std=std, problems=text, rank=int(np.sum(ev > 1e-10 * ev[-1])), n_params=model.n_params,
                      condition=float(ev[-1] / max(ev[0], 1e-300)), sigma_f=model.sigma_f, sigma_w=model.sigma_w,
                      lever_arm=False, harmonics=0, n_samples=len(prep.exp.t),
                      unobservable=list(problems) + ([] if model.gyro else ["gyroscope"]), covariance=C,
                      fisher=A, names=list(model.names))


def require_observable(result: CrlbResult) -> None:
    if result.unobservable:
        raise NotObservable(" ".join(result.problems))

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
    # the solver's module (scipy.optimize, scipy.stats) only here: benchctl check imports this one for its misfit
    from benchctl.calib.multipos import _inverse_fisher, _rank_problems, fit, prepare, state_from_calibration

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


def procedure_misfit(procedure) -> str | None:
    """Why ``benchctl solve --method auto`` would solve a procedure's recording with the multi-position solver
    (a vertical shaft, a spin of fewer than two revolutions), None when it would use the turntable solvers."""
    from benchctl.calib.experiment import experiment_from_procedure
    from benchctl.calib.experiment import MIN_REVOLUTIONS

    exp = experiment_from_procedure(procedure)
    if exp.site.shaft != "horizontal":
        return f"{exp.site.shaft} shaft"
    for seg in exp.segments:
        if seg.kind == "spin" and abs(seg.rate or 0.0) * (seg.n - 1) / procedure.sample_rate_hz < \
                2 * np.pi * MIN_REVOLUTIONS:
            return f"{seg.describe()}: fewer than {MIN_REVOLUTIONS:g} revolutions"
    return None


def bound_for_procedure(procedure, sigma_f: float = 1e-3, sigma_w: float = 1e-3, seed: int = 1) -> CrlbResult:
    """The multi-position bound of a planned procedure: its recording simulated without noise (nominal sensor,
    the simulator's fixture errors and table start angles for ``seed``), the bound at the truth with the given
    white noise per sample (m/s^2, rad/s)."""
    from benchctl.calib.model import truth_calibration
    from benchctl.simulate import simulate_procedure
    from sim.physics import SensorErrors

    why = procedure_misfit(procedure)
    if why == "vertical shaft":  # a table turning about the vertical, its angle feedback recorded (table.csv)
        from benchctl.simulate_plans import simulate_plan

        recording, _ = simulate_plan("vertical-table", seed=seed, noise=False, errors=SensorErrors(),
                                     sample_rate_hz=procedure.sample_rate_hz, procedure=procedure)
        why += ", the table's angle feedback recorded"
    else:
        recording, _ = simulate_procedure(procedure, seed=seed, noise=False, errors=SensorErrors())
    truth = truth_calibration(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    why = f"Bound of the multi-position model ({why})."
    try:
        result = bound(recording, truth, sigma=(sigma_f, sigma_w), g_sensitivity=False)
    except NotObservable as exc:  # the plan cannot calibrate: said as a problem, not raised
        inf = {k: math.inf for k in ("J1", "J2", "J3")}
        return CrlbResult(J={"accelerometer": dict(inf), "gyroscope": dict(inf)}, std={}, problems=[why, str(exc)],
                          rank=0, n_params=0, condition=math.inf, sigma_f=np.full(3, sigma_f),
                          sigma_w=np.full(3, sigma_w), lever_arm=False, harmonics=0, n_samples=len(recording.t),
                          unobservable=["accelerometer"])
    result.problems.insert(0, why)
    return result

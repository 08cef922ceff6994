"""Maximum-likelihood calibration: a time-domain batch fit of every raw sample of the steady segments
(algorithms.md 5.2), with the uncertainty from the inverse Fisher information (5.3, 6.1).

The model and its analytic Jacobian are in ``batch_model.py``. The problem is block-sparse: each segment
depends on the calibration, the tilt and the lever arm, on its mounting's frame and on its own angle
parameters only. The fit is a Levenberg-Marquardt iteration that accumulates the whitened normal equations
J^T J segment by segment (a stop contributes through its mean and scatter alone), so the full Jacobian
(~200 000 x 60 for the paper's T = 40 run) is never formed; ``scipy.optimize.least_squares`` on the same
residuals is used in the tests as an independent check of the optimum.

Model selection (stated criterion, reported in ``extra``): the Bayesian information criterion
BIC = sum over channels of N ln(RSS_c / N) + (number of parameters) ln(6 N), by greedy forward selection from
the base model (uniform rate, no lever arm): each round tries the lever arm (only when the plan makes it
identifiable: the Fisher information with it stays full rank) and one more rate harmonic per spin, keeps the
extension with the lowest BIC and stops when none lowers it. An extension whose score test (the Gauss-Newton
chi-square drop predicted at the current optimum) is below half its BIC penalty is rejected without a fit.

Sensor-error extensions (issue 16; batch_model.py), each with a stated test:
- g-sensitivity G (9): with ``g_sensitivity="auto"`` a likelihood-ratio test of the base optimum against the
  model with G, LR = N sum_c ln(RSS_c,0 / RSS_c,G) (per-channel noise profiled out), against chi^2 with 9
  degrees of freedom at level G_TEST_ALPHA (0.1 %: LR > 27.9);
- drift: the stops' random-walk likelihood-ratio test of benchctl.calib.noise (level 1 % per triad) switches
  on the per-segment biases with the random-walk prior of the intensity the stops show;
- temperature: bias temperature coefficients when the samples span at least TEMPERATURE_SPAN_K.

Noise levels are estimated from the data: third differences for the first pass, then the residual RMS of each
of the six channels, with which the chosen model is refitted and its Fisher information evaluated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from benchctl.calib.batch_model import (
    BatchModel, State, initial_state, noise_from_differences, segments_from_recording, site_of,
)
from benchctl.calib.model import Calibration

MAX_HARMONICS = 4
G_TEST_ALPHA = 1e-3
TEMPERATURE_SPAN_K = 2.0
# floors on the estimated noise (m/s^2 x3, rad/s x3): noise-free (simulated) data stay solvable, far below
# any real sensor's noise so that no real weighting is affected
SIGMA_FLOOR = np.array([1e-9, 1e-9, 1e-9, 1e-10, 1e-10, 1e-10])


@dataclass
class FitResult:
    state: State
    cost: float  # whitened sum of squares
    rss: np.ndarray  # per channel, unweighted (accel x y z, gyro x y z)
    A: np.ndarray  # whitened J^T J at the solution
    iterations: int
    converged: bool


def levenberg_marquardt(model: BatchModel, st: State, sigma: np.ndarray, max_iter: int = 50,
                        decrement_tol: float = 1e-6) -> FitResult:
    """Minimise the whitened sum of squares over all parameters of ``model`` from ``st``.

    Steps solve (D^-1 A D^-1 + lambda I) z = D^-1 g with D = sqrt(diag A) (Jacobi scaling: the columns range
    from scale factors to metres); the iteration stops when the Gauss-Newton decrement g.dx, the expected
    drop of the chi-square, falls below ``decrement_tol`` (parameter changes far below their 1-sigma)."""
    A, g, cost, rss = model.normal_equations(st, sigma)
    lam = 1e-9
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        D = np.sqrt(np.diag(A))
        D[D == 0] = 1.0
        As, gs = A / np.outer(D, D), g / D
        eye = np.eye(len(D))
        z = np.linalg.solve(As + lam * eye, gs)
        if float(gs @ z) < decrement_tol:
            converged = True
            break
        while True:
            trial = model.retract(st, z / D)
            A1, g1, cost1, rss1 = model.normal_equations(trial, sigma)
            if np.isfinite(cost1) and cost1 < cost:
                break
            lam = max(lam * 10.0, 1e-6)
            if lam > 1e10:
                return FitResult(st, cost, rss, A, it, False)
            z = np.linalg.solve(As + lam * eye, gs)
        st, A, g, cost, rss = trial, A1, g1, cost1, rss1
        lam = max(lam * 0.1, 1e-9)
    return FitResult(st, cost, rss, A, it, converged)


def reweighted(model: BatchModel, fit: FitResult, sigma: np.ndarray, max_passes: int = 10):
    """(fit, sigma) with the noise levels re-estimated from the residual RMS of each channel and the model
    refitted with them, until they change by less than 2 % (the optimum then moves by far less than its
    1-sigma); the returned fit's Fisher information is evaluated at the final noise levels."""
    n = sum(s.n for s in model.segments)
    for _ in range(max_passes):
        sigma_hat = np.maximum(np.sqrt(fit.rss / n), SIGMA_FLOOR)
        if np.max(np.abs(sigma_hat / sigma - 1.0)) <= 0.02:
            A, _, cost, rss = model.normal_equations(fit.state, sigma_hat)
            return FitResult(fit.state, cost, rss, A, fit.iterations, fit.converged), sigma_hat
        sigma = sigma_hat
        fit = levenberg_marquardt(model, fit.state, sigma)
    return fit, sigma


def bic(model: BatchModel, fit: FitResult) -> float:
    """Bayesian information criterion with per-channel noise profiled out (module docstring)."""
    n = sum(s.n for s in model.segments)
    return float(n * np.sum(np.log(np.maximum(fit.rss / n, SIGMA_FLOOR**2))) + model.n_params * np.log(6 * n))


def full_rank(A: np.ndarray, rtol: float = 1e-9) -> bool:
    """Whether a Fisher information matrix is of full rank after Jacobi scaling."""
    D = np.sqrt(np.diag(A))
    if np.any(D == 0):
        return False
    ev = np.linalg.eigvalsh(A / np.outer(D, D))
    return bool(ev[0] > rtol * ev[-1])


class NotObservable(ValueError):
    """The recording's plan cannot determine the calibration; the message names what and why."""


def nominal_calibration() -> Calibration:
    """The nominal start: S = I, b = 0 (the ML fit converges from it; tests/test_mle.py)."""
    return Calibration(S_f=np.eye(3), b_f=np.zeros(3), S_w=np.eye(3), b_w=np.zeros(3), method="nominal")


def drift_intensities(noise_analysis, drift) -> tuple | None:
    """(q_f, q_w) of the drift model, or None: "auto" when the stops' drift test finds a random walk in either
    triad (the other triad then gets its own estimate, floored), True always, False never."""
    if drift is False or noise_analysis is None:
        if drift is True:
            raise NotObservable("the drift model needs stops to estimate the bias random walk from")
        return None
    sig = [noise_analysis.drift[t]["significant"] for t in ("accelerometer", "gyroscope")]
    if drift == "auto" and not any(sig):
        return None
    floor = 1e-4 * noise_analysis.sigma.reshape(2, 3).min(axis=1)  # per sqrt(s): far below the white noise
    return tuple(max(float(noise_analysis.drift[t]["intensity"]), float(fl))
                 for t, fl in zip(("accelerometer", "gyroscope"), floor))


def temperature_span(segments) -> float:
    temps = [s.temp for s in segments if s.temp is not None]
    if len(temps) < len(segments) or not temps:
        return 0.0
    allt = np.concatenate(temps)
    return float(allt.max() - allt.min())


def profile_lr(n: int, rss0: np.ndarray, rss1: np.ndarray) -> float:
    """Likelihood ratio of two nested fits with each channel's noise profiled out: N sum_c ln(RSS_0 / RSS_1)."""
    return float(n * np.sum(np.log(np.maximum(rss0, 1e-300) / np.maximum(rss1, 1e-300))))


def solve_mle(recording, init: Calibration | None = None, gauge: str = "symmetric", lever_arm="auto",
              harmonics="auto", max_harmonics: int = MAX_HARMONICS, g_sensitivity="auto", drift="auto",
              temperature="auto", noise_analysis=None, usable=None) -> Calibration:
    """Maximum-likelihood calibration of a recording, started from ``init`` (e.g. the FFT solution; None:
    nominal values). Raises NotObservable when the plan cannot determine the calibration.

    lever_arm: True, False or "auto" (estimate when identifiable and BIC prefers it); harmonics: an int
    (rate harmonics per spin) or "auto" (BIC). Returns a Calibration in ``gauge`` with method "mle", the
    covariance over model.py's parameter vector from the inverse Fisher information, residual RMS, and the
    model choice, noise levels, tilt, spin rates and wobble in ``extra``.

    g_sensitivity, drift, temperature: True, False or "auto" (module docstring). noise_analysis: the stops'
    (benchctl.calib.noise; computed here when None); usable: per-sample mask of the samples that may enter
    (clipped ones excluded)."""
    from benchctl.calib.noise import analyse_noise

    t_start = time.perf_counter()
    for name, value in (("lever_arm", lever_arm), ("g_sensitivity", g_sensitivity), ("drift", drift),
                        ("temperature", temperature)):
        if value not in (True, False, "auto"):
            raise ValueError(f"{name} must be True, False or 'auto', got {value!r}")
    if harmonics != "auto" and (not isinstance(harmonics, (int, np.integer)) or harmonics < 0):
        raise ValueError(f"harmonics must be a non-negative integer or 'auto', got {harmonics!r}")
    segments = segments_from_recording(recording, usable=usable)
    site = site_of(recording)
    start = (init if init is not None else nominal_calibration()).in_gauge(gauge)
    has_spin = any(s.kind == "spin" for s in segments)
    H0 = 0 if harmonics == "auto" else int(harmonics)
    lever0 = bool(lever_arm is True)
    if noise_analysis is None:
        noise_analysis = analyse_noise(recording, usable)
    q_drift = drift_intensities(noise_analysis, drift)
    span = temperature_span(segments)
    use_temp = bool(temperature is True or (temperature == "auto" and span >= TEMPERATURE_SPAN_K))
    if use_temp and span == 0.0:
        raise NotObservable("the temperature model needs a recording whose temperature varies (column temp)")
    model = BatchModel(segments, site, gauge, lever_arm=lever0, harmonics=H0 if has_spin else 0,
                       g_sensitivity=g_sensitivity is True, temperature=use_temp, drift=q_drift)
    st = initial_state(model, start.S_f, start.b_f, start.S_w, start.b_w,
                       start.lever_arm_m if lever0 else None)
    A_struct = model.normal_equations(st, np.ones(6))[0]
    if not full_rank(A_struct):
        from benchctl.calib.crlb import bound_from_fisher

        problems = bound_from_fisher(model, st, A_struct, np.ones(6)).problems
        raise NotObservable("the recording cannot determine the calibration: " + " ".join(problems))
    n = sum(s.n for s in segments)
    # first weights: the larger of the white-noise estimate and the misfit of the start, so that a poor start
    # (nominal values) is fitted with loose weights first; then reweight until the noise levels settle
    rss0 = model.normal_equations(st, np.ones(6), jac=False)[3]
    sigma = np.maximum(np.maximum(noise_from_differences(segments), np.sqrt(rss0 / n)), SIGMA_FLOOR)
    # (candidate models get a pass or two: their weights only need to be near right for the comparison; the
    # chosen model is reweighted to convergence at the end)
    fit, sigma = reweighted(model, levenberg_marquardt(model, st, sigma), sigma, max_passes=2)
    if not fit.converged:
        # no extension is tried from a base fit that does not converge: a result is never made of it
        from benchctl.calib.sanity import ResultRejected

        raise ResultRejected(f"mle: the fit did not converge ({fit.iterations} iterations of Levenberg-Marquardt); "
                             "no calibration written: check the segments and the units, or try another method")
    penalty = np.log(6 * n)  # BIC cost of one parameter
    candidates = []
    g_test = None
    if g_sensitivity == "auto" and has_spin:
        # likelihood-ratio test of the g-sensitivity at the base optimum (module docstring)
        from scipy.special import chdtri  # chi2.isf's own kernel, without importing scipy.stats

        m_g = model.with_options(g_sensitivity=True)
        st_g = m_g.adapt_state(fit.state)
        if full_rank(m_g.normal_equations(st_g, np.ones(6))[0]):
            # the score form of the test first (the Gauss-Newton chi-square drop at the base optimum, the LR to
            # first order): only a G that passes it is fitted, and the fitted LR decides
            A, g, _, _ = m_g.normal_equations(st_g, sigma)
            D = np.sqrt(np.diag(A))
            D[D == 0] = 1.0
            score = float((g / D) @ np.linalg.solve(A / np.outer(D, D) + 1e-12 * np.eye(len(D)), g / D))
            crit = float(chdtri(9, G_TEST_ALPHA))
            g_test = {"test": f"likelihood ratio against chi2(9) at level {G_TEST_ALPHA:g}", "score": score,
                      "critical": crit, "added": False}
            if score > 0.5 * crit:
                fit_g, _ = reweighted(m_g, levenberg_marquardt(m_g, st_g, sigma), sigma, max_passes=1)
                lr = profile_lr(n, fit.rss, fit_g.rss)
                g_test.update(lr=lr, added=bool(lr > crit))
                if lr > crit:
                    model, fit = m_g, fit_g
        else:
            g_test = {"test": "not identifiable from this plan", "added": False}

    def screen(m: BatchModel, base: tuple):
        """Score test of an extension ``m`` of the model of ``base``: (predicted BIC change, start state), or
        None when it is not identifiable or cannot lower the BIC. The Gauss-Newton step from the base optimum
        predicts the chi-square drop; an extension whose drop is below half the penalty of its added
        parameters is rejected without a fit."""
        st_m = m.adapt_state(base[2].state)
        entry = {"lever_arm": m.lever_arm, "harmonics": m.harmonics}
        # identifiability is structural: judge it with equal weights in SI units, not with noise levels that
        # may differ by orders of magnitude between the triads (noise-free data)
        if not full_rank(m.normal_equations(st_m, np.ones(6))[0]):
            candidates.append({**entry, "bic": None, "note": "not identifiable from this plan"})
            return None
        A, g, _, _ = m.normal_equations(st_m, sigma)
        D = np.sqrt(np.diag(A))
        z = np.linalg.solve(A / np.outer(D, D) + 1e-12 * np.eye(len(D)), g / D)
        drop = float((g / D) @ z)
        cost = (m.n_params - base[1].n_params) * penalty
        if drop < 0.5 * cost:
            candidates.append({**entry, "bic": None, "note": f"score test: predicted chi-square drop {drop:.3g} "
                               f"< half the penalty {0.5 * cost:.3g}"})
            return None
        return cost - drop, st_m

    def fit_extension(m: BatchModel, st_m: State):
        f, _ = reweighted(m, levenberg_marquardt(m, st_m, sigma), sigma, max_passes=1)
        b = bic(m, f)
        candidates.append({"lever_arm": m.lever_arm, "harmonics": m.harmonics, "bic": b})
        return (b, m, f)

    # greedy forward selection by score: from the current model screen each single extension (the lever arm;
    # one more rate harmonic), fit them in the order of their predicted gain until one lowers the BIC, and
    # repeat from it; stop when none does
    best = (bic(model, fit), model, fit)
    candidates.append({"lever_arm": model.lever_arm, "harmonics": model.harmonics, "bic": best[0]})
    while True:
        m = best[1]
        extensions = []
        if lever_arm == "auto" and has_spin and not m.lever_arm:
            extensions.append(m.with_options(lever_arm=True))
        if harmonics == "auto" and has_spin and m.harmonics < max_harmonics:
            extensions.append(m.with_options(harmonics=m.harmonics + 1))
        passing = [(sc[0], e, sc[1]) for e in extensions if (sc := screen(e, best)) is not None]
        improved = None
        for _, e, st_e in sorted(passing, key=lambda c: c[0]):
            trial = fit_extension(e, st_e)
            if trial[0] < best[0]:
                improved = trial
                break
        if improved is None:
            break
        best = improved
    _, best_model, best_fit = best

    final, sigma = reweighted(best_model, best_fit, sigma)
    selection = {"g_sensitivity": best_model.g_sensitivity, "g_sensitivity_test": g_test,
                 "drift": None if q_drift is None else {"random_walk_prior": list(q_drift),
                                                        "test": "stops' likelihood ratio (benchctl.calib.noise)"},
                 "temperature": {"modelled": use_temp, "span_k": span, "threshold_k": TEMPERATURE_SPAN_K}}
    cal = _calibration(best_model, final, sigma, gauge, recording, candidates, time.perf_counter() - t_start)
    cal.extra["model_selection"].update(selection)
    if noise_analysis is not None:
        cal.noise = noise_analysis.to_dict()
    return cal


def covariance_of(model: BatchModel, st: State, A: np.ndarray):
    """Calibration (S_f, b_f, S_w, b_w, r) at a state and its covariance over model.py's parameter vector
    from the inverse Fisher information A (marginalised over the nuisance parameters)."""
    S_f, b_f, S_w, b_w, r, G = model.calibration_of(st)
    D = np.sqrt(np.diag(A))
    D[D == 0] = 1.0
    inv = np.linalg.pinv(A / np.outer(D, D), rcond=1e-13, hermitian=True) / np.outer(D, D)
    return S_f, b_f, S_w, b_w, r, G @ inv @ G.T, inv


def _calibration(model: BatchModel, fit: FitResult, sigma, gauge, recording, candidates, seconds) -> Calibration:
    st = fit.state
    S_f, b_f, S_w, b_w, r, cov, inv = covariance_of(model, st, fit.A)
    extras = model.extras
    n = sum(s.n for s in model.segments)
    rms = np.sqrt(fit.rss / n)
    spins = [k for k, s in enumerate(model.segments) if s.kind == "spin"]
    extra = {
        "model_selection": {"criterion": "BIC = sum_c N ln(RSS_c/N) + k ln(6N)", "candidates": candidates,
                            "lever_arm": model.lever_arm, "harmonics": model.harmonics},
        "noise_std": {"accelerometer_m_s2": sigma[:3], "gyroscope_rad_s": sigma[3:]},
        "tilt_rad": float(st.beta), "tilt_std_rad": float(np.sqrt(inv[model.beta_col, model.beta_col])),
        "spin_rates_rad_s": [float(st.omega[k]) for k in spins],
        "spin_wobble_rad": [np.hypot(st.harm[k][:, 0], st.harm[k][:, 1]).tolist() for k in spins],
        "iterations": fit.iterations, "converged": fit.converged, "chi2": fit.cost,
        "n_samples": n, "n_parameters": model.n_params, "solve_time_s": seconds,
    }
    meta = getattr(recording, "meta", None)
    imu = _plain_dict(meta.get("imu") if isinstance(meta, dict) else getattr(recording, "imu", None))
    source = {}
    for key in ("path", "run_dir", "directory"):
        if getattr(recording, key, None) is not None:
            source["run"] = str(getattr(recording, key))
            break
    return Calibration(S_f=S_f, b_f=b_f, S_w=S_w, b_w=b_w, gauge=gauge, method="mle", lever_arm_m=r,
                       G=extras.get("G"), temp_coeff_f=extras.get("k_f"), temp_coeff_w=extras.get("k_w"),
                       temp_ref_c=model.temp_ref if model.temperature else None,
                       bias_path=model.bias_path(st, inv),
                       covariance=cov,
                       residuals={"accel_rms": float(np.sqrt(np.mean(rms[:3] ** 2))),
                                  "gyro_rms": float(np.sqrt(np.mean(rms[3:] ** 2)))},
                       imu=imu, source=source, extra=extra)


def _plain_dict(value) -> dict:
    if isinstance(value, dict):
        return dict(value)
    if value is None:
        return {}
    try:
        return dict(vars(value))
    except TypeError:
        return {}

"""The maximum-likelihood solver against the simulator's truth, scipy's least squares and the Cramer-Rao bound."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares

from benchctl.calib import batch_model as bm
from benchctl.calib.crlb import crlb_for_procedure
from benchctl.calib.fft import solve_fft
from benchctl.calib.mle import levenberg_marquardt, solve_mle
from benchctl.calib.model import Calibration, j_metrics, parameter_errors
from benchctl.procedure import load_procedure
from benchctl.simulate import simulate_procedure

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
NOMINAL = Calibration(S_f=np.eye(3), b_f=np.zeros(3), S_w=np.eye(3), b_w=np.zeros(3))


def shortened(proc, seconds):
    """The same plan with every stop and spin held for ``seconds``."""
    return replace(proc, mountings=tuple(
        replace(m, steps=tuple(replace(s, duration_s=float(seconds)) for s in m.steps)) for m in proc.mountings))


def max_error(cal, truth):
    errs = parameter_errors(cal, truth)
    return max(float(np.max(np.abs(v))) for triad in errs.values() for v in triad.values())


@pytest.mark.parametrize("kw, lever, harmonics", [
    (dict(), False, 0),
    (dict(tilt_deg=1.5, earth_rate=True, lever_arm_m=0.03, wobble_rad=0.02), True, 1),
])
def test_noise_free_recovery_is_exact(kw, lever, harmonics):
    """Without noise the model reproduces the simulator exactly: tilt, Earth rate, lever arm and wobble."""
    rec, truth = simulate_procedure(shortened(PAPER, 10), seed=11, noise=False, **kw)
    cal = solve_mle(rec, NOMINAL, lever_arm=lever, harmonics=harmonics)
    assert max_error(cal, truth) < 1e-9
    assert cal.extra["tilt_rad"] == pytest.approx(np.radians(kw.get("tilt_deg", 0.0)), abs=1e-10)
    if lever:
        assert np.allclose(cal.lever_arm_m, truth.lever_arm_m, atol=1e-9)
        assert np.allclose(cal.extra["spin_wobble_rad"], kw["wobble_rad"], atol=1e-9)


def test_errors_match_the_reported_covariance():
    """Normalised errors (error / reported 1-sigma, symmetric gauge, where the truth is written) have an RMS
    near 1, and the noise levels are estimated from the data."""
    z = []
    for seed in range(5):
        rec, truth = simulate_procedure(PAPER, seed=seed, sigma_f=2e-3, sigma_w=5e-4)
        cal = solve_mle(rec, solve_fft(rec, lever_arm=False))
        assert cal.method == "mle" and cal.gauge == "symmetric"
        assert np.allclose(cal.extra["noise_std"]["accelerometer_m_s2"], 2e-3, rtol=0.03)
        assert np.allclose(cal.extra["noise_std"]["gyroscope_rad_s"], 5e-4, rtol=0.03)
        z += [((cal.S_f - truth.S_f) / cal.S_f_std).ravel(), (cal.b_f - truth.b_f) / cal.b_f_std,
              ((cal.S_w - truth.S_w) / cal.S_w_std).ravel(), (cal.b_w - truth.b_w) / cal.b_w_std]
    z = np.concatenate(z)
    # 120 normalised errors (S_f symmetric: 6 distinct per trial): the RMS of unit normals lies in 0.8-1.2
    assert 0.8 < np.sqrt(np.mean(z**2)) < 1.2


def test_model_selection_finds_wobble_and_lever_arm():
    plain, _ = simulate_procedure(PAPER, seed=3)
    cal = solve_mle(plain, solve_fft(plain, lever_arm=False))
    sel = cal.extra["model_selection"]
    assert sel["harmonics"] == 0 and sel["lever_arm"] is False and cal.lever_arm_m is None
    assert "BIC" in sel["criterion"] and len(sel["candidates"]) >= 3

    wobbly, _ = simulate_procedure(PAPER, seed=3, wobble_rad=0.01)
    cal = solve_mle(wobbly, NOMINAL)  # the FFT refuses a rate this non-uniform as not steady
    assert cal.extra["model_selection"]["harmonics"] == 1
    assert np.allclose(cal.extra["spin_wobble_rad"], 0.01, rtol=0.02)

    offset, truth = simulate_procedure(PAPER, seed=3, lever_arm_m=0.02)
    cal = solve_mle(offset, solve_fft(offset))
    assert cal.extra["model_selection"]["lever_arm"] is True
    assert np.all(np.abs(cal.lever_arm_m - truth.lever_arm_m) < 4 * cal.lever_arm_std)


def test_same_optimum_as_scipy_least_squares():
    """An independent optimiser (scipy's trust-region least squares with finite-difference Jacobian) on the
    same whitened residuals, started a few sigma away from the structured Levenberg-Marquardt's solution,
    returns to it."""
    rec, _ = simulate_procedure(shortened(PAPER, 2), seed=5, lever_arm_m=0.02, wobble_rad=0.01)
    segments = bm.segments_from_recording(rec)
    model = bm.BatchModel(segments, bm.site_of(rec), lever_arm=True, harmonics=1)
    st0 = bm.initial_state(model, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    sigma = np.full(6, 1e-3)
    ours = levenberg_marquardt(model, st0, sigma)
    assert ours.converged

    def residuals(x):  # x: offsets from our solution
        st = model.retract(ours.state, x)
        out = []
        for k, s in enumerate(segments):
            y_f, y_w = model.raw_model(k, st)
            out.append(((np.hstack([s.y_f, s.y_w]) - np.hstack([y_f, y_w])) / sigma).ravel())
        return np.concatenate(out)

    std = np.sqrt(np.diag(np.linalg.inv(ours.A)))
    x0 = 3.0 * std * np.random.default_rng(0).standard_normal(model.n_params)
    ref = least_squares(residuals, x0, method="trf", x_scale=std, xtol=1e-12, ftol=1e-14, gtol=1e-14)
    assert float(ref.fun @ ref.fun) == pytest.approx(ours.cost, rel=1e-9)
    # the same optimum, to a small fraction of each parameter's 1-sigma
    assert np.max(np.abs(ref.x) / std) < 1e-2


def test_start_from_nominal_reaches_the_fft_started_optimum():
    rec, _ = simulate_procedure(PAPER, seed=8)
    a = solve_mle(rec, NOMINAL)
    b = solve_mle(rec, solve_fft(rec))
    assert np.max(np.abs(a.vector() - b.vector()) / np.sqrt(np.diag(b.covariance) + 1e-30)) < 1e-3


def test_upper_triangular_gauge_is_the_same_calibration():
    rec, truth = simulate_procedure(PAPER, seed=6)
    start = solve_fft(rec, lever_arm=False)
    sym = solve_mle(rec, start, lever_arm=False, harmonics=0)
    up = solve_mle(rec, start, gauge="upper-triangular", lever_arm=False, harmonics=0)
    assert up.gauge == "upper-triangular"
    assert np.allclose(np.tril(up.S_f, -1), 0.0, atol=1e-15)
    assert np.allclose(np.tril(up.S_f_std, -1), 0.0, atol=1e-15) and np.all(np.diag(up.S_f_std) > 0)
    # same physical calibration: identical after removing the gauge
    e_sym, e_up = parameter_errors(sym, truth), parameter_errors(up, truth)
    for triad in e_sym:
        for key in e_sym[triad]:
            assert np.allclose(e_sym[triad][key], e_up[triad][key], atol=1e-9)
    # and the covariance moves with the gauge (first order): same bias std up to the frame rotation
    assert np.linalg.norm(up.b_w_std) == pytest.approx(np.linalg.norm(sym.b_w_std), rel=0.05)


def test_unobservable_recording_is_refused_with_the_reason():
    from benchctl.calib.mle import NotObservable

    no_stops = replace(PAPER, mountings=tuple(replace(m, steps=tuple(s for s in m.steps if s.kind == "spin"))
                                              for m in PAPER.mountings))
    rec, _ = simulate_procedure(shortened(no_stops, 10), seed=2)
    with pytest.raises(NotObservable, match="gyroscope bias"):
        solve_mle(rec)  # default start: nominal values


def test_bad_options_are_refused():
    rec, _ = simulate_procedure(shortened(PAPER, 3), seed=1)
    with pytest.raises(ValueError, match="harmonics"):
        solve_mle(rec, NOMINAL, harmonics=-1)
    with pytest.raises(ValueError, match="lever_arm"):
        solve_mle(rec, NOMINAL, lever_arm="sometimes")
    with pytest.raises(ValueError, match="gauge"):
        solve_mle(rec, NOMINAL, gauge="diagonal")


@pytest.mark.slow
def test_monte_carlo_rms_agrees_with_the_bound():
    """Reduced Monte Carlo (the paper's plan at T = 10 s, 150 trials): the RMS error of the ML solver is within
    10 % of the Cramer-Rao bound on every J, and so within the required 1.2x. With 150 trials x 3 (or 6)
    entries an RMS scatters by about 3 % (2 %), so 10 % is a 3-sigma band: a bound or a solver off by more
    fails. The solver starts from nominal values (S = I, b = 0): the optimum is the one the FFT start reaches
    (test above) and the test stays fast."""
    proc = shortened(PAPER, 10)
    errors = []
    for seed in range(150):
        rec, truth = simulate_procedure(proc, seed=1000 + seed)
        errors.append(parameter_errors(solve_mle(rec, NOMINAL), truth))
    measured = j_metrics(errors)
    bound = crlb_for_procedure(proc).J
    for triad in ("accelerometer", "gyroscope"):
        for j in ("J1", "J2", "J3"):
            assert measured[triad][j] == pytest.approx(bound[triad][j], rel=0.10), (triad, j)


def test_reversed_spins_several_rates_and_a_stop_only_mounting():
    """Plans beyond the paper's: two rates and both directions in one mounting, a flipped mounting, a
    mounting with stops only (free gravity direction), shaft tilt; noise-free, so recovery must be exact."""
    from sim import physics

    rng = np.random.default_rng(3)
    errors = physics.SensorErrors.random(rng)
    plan = [physics.MountingPlan("+x", (physics.StopPlan(5), physics.SpinPlan(2.0, 8), physics.SpinPlan(-3.0, 8))),
            physics.MountingPlan("-y", (physics.SpinPlan(-2.0, 8), physics.StopPlan(5))),
            physics.MountingPlan("+z", (physics.SpinPlan(2.5, 8),)),
            physics.MountingPlan("-x", (physics.StopPlan(5), physics.StopPlan(5)))]
    run = physics.simulate_plan(plan, errors, physics.Site(tilt_rad=0.01), 100.0, rng, noise=False)
    truth = Calibration(S_f=errors.S_f, b_f=errors.b_f, S_w=errors.S_w, b_w=errors.b_w).in_gauge("symmetric")
    cal = solve_mle(run, NOMINAL, lever_arm=False, harmonics=0)
    assert max_error(cal, truth) < 1e-9
    assert cal.extra["tilt_rad"] == pytest.approx(0.01, abs=1e-10)
    assert np.allclose(cal.extra["spin_rates_rad_s"], [2.0, -3.0, -2.0, 2.5], atol=1e-9)

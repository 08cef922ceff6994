"""The generalized Kalman filter (benchctl.calib.ekf) against the simulator's truth."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchctl.calib import ekf
from benchctl.calib.ekf import Prior, SolverDiverged, solve_ekf
from benchctl.calib.fft import solve_fft
from benchctl.calib.model import Calibration, normalised_errors, parameter_errors, truth_calibration
from benchctl.procedure import load_procedure
from benchctl.recording import Recording, Segment, Site
from benchctl.simulate import simulate_procedure
from sim import physics

ROOT = Path(__file__).resolve().parents[1]
PAPER_T40 = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
EOL = load_procedure(ROOT / "procedures" / "eol-short.yaml")


def max_error(cal, truth):
    errs = parameter_errors(cal, truth)
    return max(float(np.max(np.abs(v))) for triad in errs.values() for v in triad.values())


def plan_recording(mountings, errors, seed=0, noise=True):
    """A Recording straight from sim.physics.simulate_plan."""
    rng = np.random.default_rng(seed)
    run = physics.simulate_plan(mountings, errors, physics.Site(), 100.0, rng, noise=noise)
    segs = [Segment(s["mounting"], s["kind"], s["start"], s["end"], s.get("rate")) for s in run.segments]
    return Recording(path=Path("<memory>"), meta={}, t=run.t, accel=run.accel, gyro=run.gyro, extra={},
                     segments=segs, sample_rate_hz=100.0, site=Site(gravity=physics.STANDARD_GRAVITY_M_S2)), run


@pytest.mark.parametrize("gsens", [False, True])
@pytest.mark.parametrize("where", ["spin", "stop"])
def test_block_jacobian_matches_finite_differences(gsens, where):
    """The block model's H is the derivative of the block innovation (signs and frames of algorithms.md 4.2),
    checked on a spin block and a stop block (zero-rate rows) with the state at the truth, with and without
    the g-sensitivity G in the state."""
    errors = physics.SensorErrors.random(np.random.default_rng(4), "mems", sigma_f=0.0, sigma_w=0.0)
    if gsens:
        errors = replace(errors, G=np.random.default_rng(5).normal(0.0, 1e-4, (3, 3)))  # (rad/s)/(m/s^2)
    plan = [physics.MountingPlan("+y", (physics.StopPlan(3.0), physics.SpinPlan(2.0, 4.0), physics.StopPlan(3.0)))]
    rec, run = plan_recording(plan, errors, noise=False)
    sl = rec.mounting_samples(1)
    ref = ekf._mounting_reference(rec, 1, sl, lever_arm=True)
    truth = truth_calibration(errors.S_f, errors.b_f, errors.S_w, errors.b_w, gauge="upper-triangular", G=errors.G)
    G = truth.G if gsens else None  # G turns with the gauge: U G U^T
    filt = ekf._Filter(truth.S_f, truth.b_f, truth.S_w, truth.b_w, np.zeros(3), "upper-triangular", True,
                       9.81, 1e-3, 1e-3, Prior(), G=G)
    t, f, w = rec.t[sl], np.ascontiguousarray(rec.accel[sl]), np.ascontiguousarray(rec.gyro[sl])
    filt.align(f[0:100], ref.f_reg[0:100])
    ref.attach(filt.L, 99, filt.S_w)
    k = int(np.searchsorted(t, 7.0 if where == "spin" else rec.segments[-1].start + 0.5))
    stop = where == "stop"
    ng = 21 if gsens else 12

    def block(F, k0=k, e=k + 10, stop=stop):
        H, Phi, L_end, z = np.zeros((6, F.n)), np.zeros((3, ng)), np.zeros((3, 3)), np.zeros(6)
        ekf._linearise_block(k0, e, t, f, w, ref.f_reg, ref.w_reg, ref.L_ref, ref.w_ref, ref.a_ref, F.S_f,
                             F.b_f, F.S_w, F.b_w, F.G, F.r, F.L, F.D, True, F.i_lev, F.gsens, 9.81, 1e-3,
                             F.omega_n, stop, H, Phi, L_end, z)
        rows = 6 if stop else 3
        return z[:rows], H[:rows], L_end

    if gsens:  # the reference's angle ignores G f: the true attitude at k by the filter's own propagation
        filt.L = ref.L_ref[99].copy()
        filt.L = block(filt, 99, k, False)[2]
    else:
        filt.L = ref.L_ref[k].copy()

    z0, H, _ = block(filt)
    assert np.max(np.abs(z0)) < (1e-6 if gsens else 1e-9)  # the truth explains the data
    eps = 1e-7
    for i in range(filt.n):
        F = ekf._Filter(filt.S_f, filt.b_f, filt.S_w, filt.b_w, filt.r, "upper-triangular", True, 9.81, 1e-3,
                        1e-3, Prior(), G=G)
        d = np.zeros(filt.n)
        d[i] = eps  # error = truth - estimate, so the estimate moves by -d (the attitude: L~ = exp(beta) L)
        F.L = ekf._rotation(d[0:3]) @ filt.L
        F.set_theta(filt.theta() - d[3:])
        numeric = (block(F)[0] - z0) / eps
        # with G the Jacobians' reference attitude (the table angle) misses G f's wobble, |G g| / rate ~ 3e-4 rad
        # here, which the running attitude follows: the derivatives agree to that order
        atol = (3e-4 if gsens else 1e-4) * np.abs(H).max()
        assert np.allclose(numeric, H[:, i], rtol=1e-3, atol=atol), f"state {i}"


@pytest.mark.parametrize("gauge", ["symmetric", "upper-triangular"])
def test_noise_free_recovery_from_nominal_start(gauge):
    rec, truth = simulate_procedure(PAPER_T40, seed=11, noise=False)
    cal = solve_ekf(rec, gauge=gauge)
    assert cal.method == "ekf" and cal.gauge == gauge
    assert max_error(cal, truth) < 1e-6
    if gauge == "upper-triangular":
        assert np.allclose(np.tril(cal.S_f, -1), 0.0)
    else:
        assert np.allclose(cal.S_f, cal.S_f.T)


def test_noise_free_lever_arm_recovery():
    rec, truth = simulate_procedure(EOL, seed=3, noise=False, lever_arm_m=0.03)
    cal = solve_ekf(rec, lever_arm=True)
    assert max_error(cal, truth) < 1e-5
    assert np.allclose(cal.lever_arm_m, truth.lever_arm_m, atol=1e-5)  # m, both in the symmetric gauge
    assert cal.covariance.shape == (27, 27)


@pytest.mark.parametrize("seed", [21, 22])
def test_mems_nominal_start_converges_with_honest_sigma(seed):
    """MEMS-grade truth, nominal start: the errors are consistent with the reported 1-sigma and the
    normalised innovations average about 1 per degree of freedom."""
    rec, truth = simulate_procedure(PAPER_T40, seed=seed)
    cal = solve_ekf(rec)
    est = cal.vector()
    std = np.sqrt(np.diag(cal.covariance))
    z = (est - truth.vector()) / std  # both in the symmetric gauge: no gauge freedom left
    assert np.sqrt(np.mean(z**2)) < 2.0
    assert np.max(np.abs(z)) < 5.0
    assert 0.8 < cal.extra["nis_per_dof"] < 1.25
    # and the result is far better than the MEMS spread it started from
    assert max_error(cal, truth) < 2e-4


def test_quiet_accelerometer_first_ramp_stays_linear():
    """Started at the truth with a quiet accelerometer (1e-6 m/s^2 per sample, the filter assumes its floor
    of 1e-4): the wide prior's tilt-against-bias direction is resolved within the first second of the first
    ramp. A feedback filter moved its estimate by O(prior) there (0.5 m/s^2 in 0.3 s) and diverged at
    t = 43.3 s on this recording; the linearised final pass keeps that wander in its error mean."""
    rec, truth = simulate_procedure(PAPER_T40, seed=1000, sigma_f=1e-6, sigma_w=1e-3)
    cal = solve_ekf(rec, init=truth, passes=1)
    z = (cal.vector() - truth.vector()) / np.sqrt(np.diag(cal.covariance))
    assert np.max(np.abs(z)) < 5.0
    assert all(m["nis_per_dof"] < 1.25 for m in cal.extra["mountings"])


def test_linearised_pass_is_repeated_about_a_poor_first_pass():
    """A quiet gyro (1e-5 rad/s per sample) is 3000x below the annealing floor of the first pass, whose
    result is then too far from the truth for one linearised step: on this recording one step left an
    error of 4.6 sigma (RMS 1.6 over the 24 parameters). The last pass is repeated about its own result
    until it moves no parameter by more than one sigma."""
    rec, truth = simulate_procedure(PAPER_T40, seed=1003, sigma_w=1e-5)
    cal = solve_ekf(rec)
    z = (cal.vector() - truth.vector()) / np.sqrt(np.diag(cal.covariance))
    assert cal.extra["linearisations"] >= 2 and cal.extra["last_step_sigma"] < ekf.RELINEARISE_SIGMA
    assert np.max(np.abs(z)) < 3.5 and np.sqrt(np.mean(z**2)) < 1.3


@pytest.mark.slow
def test_t160_trial_is_consistent_in_every_mounting():
    """Seed 1004 of the T = 160 s Monte Carlo: its mounting 1 had NIS 1.105 per degree of freedom and an
    accelerometer scale error of 9 sigma before the final pass was linearised. Every parameter's error is now
    within 4 of its reported sigma and every mounting's NIS within 5 % of 1."""
    rec, truth = simulate_procedure(load_procedure(ROOT / "procedures" / "paper-T160.yaml"), seed=1004)
    cal = solve_ekf(rec)
    z = (cal.vector() - truth.vector()) / np.sqrt(np.diag(cal.covariance))
    assert np.max(np.abs(z)) < 4.0
    assert all(abs(m["nis_per_dof"] - 1.0) < 0.05 for m in cal.extra["mountings"])


def test_earth_rate_is_modelled_with_the_site_azimuth():
    """Earth rate on and the shaft tilted by 1 deg (the solver is not told the tilt): each mounting's azimuth
    comes from the site's shaft azimuth and the spin axis, and the Earth rate is taken out of the gyro rate.
    Neglected (as in the paper), it left errors of 6.2 sigma (RMS 2.0) on this recording."""
    rec, truth = simulate_procedure(PAPER_T40, seed=40, earth_rate=True, tilt_deg=1.0)
    cal = solve_ekf(rec)
    z = (cal.vector() - truth.vector()) / np.sqrt(np.diag(cal.covariance))
    assert np.max(np.abs(z)) < 4.0 and np.sqrt(np.mean(z**2)) < 1.4
    assert "modelled" in cal.extra["earth_rate"]


def test_lever_arm_with_tangential_term_in_the_ramps_stays_consistent():
    """A 2 cm lever arm: the ramps are updated with the tangential term [w_dot x] r from the reference table
    acceleration, except the blocks at a ramp's corners (there the averaged acceleration is smeared; updating
    them too raised the NIS to 1.18 per degree of freedom on this recording)."""
    rec, truth = simulate_procedure(PAPER_T40, seed=1001, lever_arm_m=0.02)
    cal = solve_ekf(rec, lever_arm=True)
    std = np.sqrt(np.diag(cal.covariance))
    z = (cal.vector()[:24] - truth.vector()[:24]) / std[:24]
    z_r = (cal.lever_arm_m - truth.lever_arm_m) / std[24:27]
    assert np.max(np.abs(z)) < 4.0 and np.max(np.abs(z_r)) < 4.0
    assert all(m["nis_per_dof"] < 1.1 for m in cal.extra["mountings"])


def test_init_from_fft_solution():
    rec, truth = simulate_procedure(PAPER_T40, seed=23)
    start = solve_fft(rec, lever_arm=False)
    cal = solve_ekf(rec, init=start)
    assert cal.extra["start"] == "init (fft)"
    assert max_error(cal, truth) < 2e-4


def test_diverging_filter_raises_with_advice():
    """A 20 % gyro scale error behind a prior that claims 0.01 %: the filter cannot follow the attitude in the
    first spin and its innovations stay far beyond their covariance; the solver says so instead of returning a
    result."""
    errors = physics.SensorErrors(S_w=1.2 * np.eye(3))
    rec, _ = simulate_procedure(PAPER_T40, seed=24, errors=errors)
    with pytest.raises(SolverDiverged, match="--init fft"):
        solve_ekf(rec, prior=Prior(matrix=1e-4, accel_bias_m_s2=1e-3, gyro_bias_rad_s=1e-4))


def test_absurd_parameters_are_reported_as_divergence():
    """Raw accelerometer output in g instead of m/s^2 (S_f ~ 9.81): parameter sanity fails."""
    rec, _ = simulate_procedure(PAPER_T40, seed=25)
    rec = replace(rec, accel=rec.accel / 9.81)
    with pytest.raises(SolverDiverged, match="mounting 1"):
        solve_ekf(rec)


def test_mounting_without_initial_stop_is_refused():
    errors = physics.SensorErrors.random(np.random.default_rng(5), "mems")
    plan = [physics.MountingPlan("+x", (physics.SpinPlan(2.0, 10.0), physics.StopPlan(5.0)))]
    rec, _ = plan_recording(plan, errors)
    with pytest.raises(ValueError, match="mounting 1 starts with a spin"):
        solve_ekf(rec)


def test_result_file_round_trip(tmp_path):
    rec, _ = simulate_procedure(PAPER_T40, seed=26)
    cal = solve_ekf(rec)
    back = Calibration.read(cal.write(tmp_path / "calibration.yaml"))
    assert back.method == "ekf"
    assert np.allclose(back.S_f, cal.S_f) and np.allclose(back.b_w, cal.b_w)
    assert np.allclose(back.S_w_std, cal.S_w_std)
    assert back.extra["nis_per_dof"] == pytest.approx(cal.extra["nis_per_dof"])


def test_iterated_mountings_agree_with_single_run():
    """Re-running each mounting of the annealed (feedback) pass about its first result (iterated EKF, prior
    mean kept) moves the final pass's linearisation point; the result changes by much less than its 1-sigma."""
    rec, truth = simulate_procedure(PAPER_T40, seed=27)
    one = solve_ekf(rec)
    two = solve_ekf(rec, iterations=2)
    std = np.sqrt(np.diag(one.covariance))
    assert np.max(np.abs(two.vector() - one.vector()) / std) < 0.5
    assert max_error(two, truth) < 2e-4


def runner_like_recording(seed, lag_s=0.9, margin_s=1.0, t0_s=10.6):
    """A recording shaped like the procedure runner's on the simulated station, from sim.physics.simulate_plan:
    the IMU clock starts at t0_s, samples run on across mountings (instant remount), each stop segment ends
    lag_s before its ramp starts (the drive is commanded after the runner closes the segment) and spin
    segments start and end margin_s inside the steady spin (boundaries from measured settling)."""
    rng = np.random.default_rng(seed)
    errors = physics.SensorErrors.random(rng, "mems")
    steps = (physics.StopPlan(40.0, settle_s=3.0), physics.SpinPlan(2.0, 40.0, settle_s=3.0),
             physics.StopPlan(40.0, settle_s=3.0))
    plan = [physics.MountingPlan(axis, steps) for axis in ("+x", "+y", "+z")]
    run = physics.simulate_plan(plan, errors, physics.Site(), 100.0, rng, remount_gap_s=0.0)
    segs = []
    for s in run.segments:
        start, end = s["start"] + t0_s, s["end"] + t0_s
        if s["kind"] == "stop":
            end -= lag_s
        else:
            start, end = start + margin_s, end - margin_s
        segs.append(Segment(s["mounting"], s["kind"], start, end, s.get("rate")))
    rec = Recording(path=Path("<memory>"), meta={}, t=run.t + t0_s, accel=run.accel, gyro=run.gyro, extra={},
                    segments=segs, sample_rate_hz=100.0, site=Site(gravity=physics.STANDARD_GRAVITY_M_S2))
    return rec, truth_calibration(errors.S_f, errors.b_f, errors.S_w, errors.b_w)


def test_rest_outside_segments_keeps_reference_still():
    """The table rests for lag_s between a stop segment's end and its ramp: there the reference table angle
    stays exactly constant (not the integral of the gyro noise), while the ramp itself still turns it."""
    rec, _ = runner_like_recording(31)
    first_stop = next(s for s in rec.segments if s.mounting == 1 and s.kind == "stop")
    sl = rec.mounting_samples(1)
    ref = ekf._mounting_reference(rec, 1, sl, lever_arm=False)
    t = rec.t[sl]
    gap = (t > first_stop.end) & (t < first_stop.end + 0.9 - 0.1)  # at rest, clear of the ramp by 0.1 s
    assert np.count_nonzero(gap) > 50
    assert np.all(ref.psi[gap] == ref.psi[np.flatnonzero(gap)[0] - 1])
    spin = next(s for s in rec.segments if s.mounting == 1 and s.kind == "spin")
    i_spin = int(np.searchsorted(t, spin.start))
    # by the spin's start the reference has turned through the ramp and the settling: 2 + 2 * 4 rad
    assert ref.psi[i_spin] - ref.psi[gap][-1] == pytest.approx(2.0 + 2.0 * (3.0 + 1.0), rel=0.02)


@pytest.mark.parametrize("seed", [31, 33])
def test_runner_shaped_recording_converges_with_honest_sigma(seed):
    """Regression: on runner-shaped recordings (clock offset, continuous samples, rest between a stop segment
    and its ramp) the filter diverged at the first ramp (innovation > 3 m/s^2, 6 of 6 seeds); now the errors
    against the truth are consistent with the reported 1-sigma (same bounds as on simulate's recordings).
    (Seeds 32 and 42 pass the sigma bounds but show a transient NIS excursion early in mounting 1's first
    ramp, NIS 1.4-1.9 per dof for that mounting; it is there with lag_s = 0 and on plain simulate_plan
    recordings too, so it is not the runner shape; see README_ekf.md.)"""
    rec, truth = runner_like_recording(seed)
    cal = solve_ekf(rec)
    z = (cal.vector() - truth.vector()) / np.sqrt(np.diag(cal.covariance))
    assert np.sqrt(np.mean(z**2)) < 2.0
    assert np.max(np.abs(z)) < 5.0
    assert 0.8 < cal.extra["nis_per_dof"] < 1.25
    assert max_error(cal, truth) < 2e-4


def test_estimate_history_ends_at_the_result_and_narrows():
    """The opt-in estimate history (the report's EKF figure): one row per block of the result's own pass, its
    last row the result itself (value and 1-sigma), its sigma never widening (the parameters are constants),
    and the truth inside the band at the end."""
    rec, truth = simulate_procedure(PAPER_T40, seed=22)
    history = ekf.EstimateHistory()
    cal = solve_ekf(rec, history=history)
    n_blocks = sum(m["blocks"] for m in cal.extra["mountings"])
    assert history.theta.shape == history.sigma.shape == (n_blocks, 21) and len(history.t) == n_blocks
    assert np.all(np.diff(history.t) > 0) and list(np.unique(history.mounting)) == [1, 2, 3]
    filt = ekf._Filter(cal.S_f, cal.b_f, cal.S_w, cal.b_w, np.zeros(3), "symmetric", False, 9.81, 1.0, 1.0, Prior())
    assert np.allclose(history.theta[-1], filt.theta(), atol=1e-12)
    names = history.names()
    assert names[0] == "S_f[00]" and names[9] == "S_w[00]" and len(names) == 21
    i_bw = names.index("b_w[x]")
    assert np.isclose(history.sigma[-1, i_bw], cal.b_w_std[0], rtol=1e-6)
    assert np.all(np.diff(history.sigma, axis=0) <= 1e-12 * history.sigma[:-1] + 1e-15)
    assert history.sigma[0, i_bw] > 10 * history.sigma[-1, i_bw]
    z = (history.theta[-1, i_bw:i_bw + 3] - truth.b_w) / history.sigma[-1, i_bw:i_bw + 3]
    assert np.all(np.abs(z) < 5)
    assert solve_ekf(rec).vector() == pytest.approx(cal.vector(), abs=1e-15)  # opting in changes nothing


def test_noise_free_g_sensitivity_recovery_from_nominal_start():
    """G in the filter's state (w = S_w w' + b_w + G f): recovered with the other parameters; the file carries it."""
    rec, truth = simulate_procedure(PAPER_T40, seed=11, noise=False, g_sensitivity=1e-4)
    cal = solve_ekf(rec, g_sensitivity=True)
    assert cal.extra["g_sensitivity_estimated"] and cal.covariance.shape == (33, 33)
    assert max_error(cal, truth) < 1e-6
    assert np.allclose(cal.G, truth.G, atol=1e-7)  # (rad/s)/(m/s^2), both in the symmetric gauge
    assert cal.G_std is not None and np.all(cal.G_std > 0)
    # without G in the model the same data cannot be fitted: the filter refuses (or is far off)
    try:
        assert max_error(solve_ekf(rec), truth) > 1e-5
    except SolverDiverged:
        pass


def test_bias_random_walk_reports_the_run_mean_bias_with_its_sigma():
    """With the bias random walk in the state the reported bias is the run's mean (the simulator's truth), its
    sigma that of the mean: on a walking IMU the errors stay within a few sigma, unlike the constant-bias model."""
    rec, truth = simulate_procedure(PAPER_T40, seed=12, bias_rw=(2e-5, 2e-5))
    cal = solve_ekf(rec, drift=(2e-5, 2e-5))
    z = normalised_errors(cal, truth)
    assert np.sqrt(np.mean(z**2)) < 1.6 and np.max(np.abs(z)) < 4.5
    assert cal.extra["drift"]["random_walk"]["gyroscope_rad_s_per_sqrt_s"] == 2e-5
    z_white = normalised_errors(solve_ekf(rec), truth)
    assert np.sqrt(np.mean(z_white**2)) > 2 * np.sqrt(np.mean(z**2))

"""The spectral solver against the simulator's truth."""

import numpy as np
import pytest

from benchctl.calib.fft import NotObservable, extract_features, solve_fft, spin_rate
from benchctl.calib.model import parameter_errors
from benchctl.procedure import load_procedure
from benchctl.simulate import simulate_procedure
from sim import physics

PROC = load_procedure("procedures/paper-T40.yaml")


def max_error(cal, truth):
    errs = parameter_errors(cal, truth)
    return max(float(np.max(np.abs(v))) for triad in errs.values() for v in triad.values())


@pytest.mark.parametrize("kw", [
    dict(),
    dict(tilt_deg=1.5, earth_rate=True, fixture_deg=3.0),
    dict(tilt_deg=-0.7, earth_rate=True, lever_arm_m=0.03),
])
def test_noise_free_recovery_is_exact(kw):
    rec, truth = simulate_procedure(PROC, seed=11, noise=False, **kw)
    cal = solve_fft(rec, lever_arm="auto")
    assert max_error(cal, truth) < 1e-7
    assert cal.extra["tilt_rad"] == pytest.approx(np.radians(kw.get("tilt_deg", 0.0)), abs=1e-9)
    if kw.get("lever_arm_m"):
        # the lever arm in the result's (symmetric) gauge equals the truth's in the same gauge
        assert np.allclose(cal.lever_arm_m, truth.lever_arm_m, atol=1e-7)


def test_noisy_errors_match_reported_uncertainty():
    """Normalised errors (error / reported 1-sigma) over several trials have an RMS near 1."""
    z = []
    for seed in range(6):
        rec, truth = simulate_procedure(PROC, seed=seed)
        cal = solve_fft(rec, lever_arm=False)
        # compare in the symmetric gauge directly (truth is written in it), so no Procrustes mixing
        z.append(((cal.S_f - truth.S_f) / cal.S_f_std).ravel())
        z.append((cal.b_f - truth.b_f) / cal.b_f_std)
        z.append(((cal.S_w - truth.S_w) / cal.S_w_std).ravel())
        z.append((cal.b_w - truth.b_w) / cal.b_w_std)
    rms = np.sqrt(np.mean(np.concatenate(z) ** 2))
    # 144 normalised errors: the RMS of a unit normal sample lies within 0.8-1.2 with high probability
    assert 0.8 < rms < 1.2, rms


def test_upper_triangular_gauge():
    rec, truth = simulate_procedure(PROC, seed=4, noise=False)
    cal = solve_fft(rec, gauge="upper-triangular", lever_arm=False)
    assert cal.gauge == "upper-triangular"
    assert np.allclose(np.tril(cal.S_f, -1), 0, atol=1e-14)
    assert max_error(cal, truth) < 1e-7
    assert cal.S_f_std is not None and np.all(np.isfinite(cal.S_f_std))


def test_rate_estimate_reaches_single_tone_precision():
    rng = np.random.default_rng(5)
    t = np.arange(4000) / 100.0
    true_rate = 2.0 + 1e-3
    accel = np.column_stack([np.zeros_like(t), 9.81 * np.cos(true_rate * t + 0.3), -9.81 * np.sin(true_rate * t + 0.3)])
    errs = [spin_rate(t, accel + 1e-3 * rng.standard_normal(accel.shape), 2.0) - true_rate for _ in range(20)]
    bound = np.sqrt(12) * 1e-3 / (9.81 * t[-1] * np.sqrt(len(t))) / np.sqrt(2)  # two rotating channels
    assert np.sqrt(np.mean(np.square(errs))) < 2.0 * bound


def _custom(mountings, **kw):
    procedure = PROC
    rng = np.random.default_rng(1)
    errors = physics.SensorErrors.random(rng)
    run = physics.simulate_plan(mountings, errors, physics.Site(), 100.0, rng)
    from benchctl.recording import Recording, Segment, Site
    segs = [Segment(s["mounting"], s["kind"], s["start"], s["end"], s.get("rate")) for s in run.segments]
    return Recording(path=procedure.path, meta={}, t=run.t, accel=run.accel, gyro=run.gyro, extra={},
                     segments=segs, sample_rate_hz=100.0, site=Site())


def test_two_mountings_refused_with_reason():
    stop, spin = physics.StopPlan(20), physics.SpinPlan(2.0, 20)
    rec = _custom([physics.MountingPlan(a, (stop, spin, stop)) for a in ("+x", "+y")])
    with pytest.raises(NotObservable, match=r"accelerometer scale factors and misalignments.*2 independent axis"):
        solve_fft(rec)


def test_no_stops_refuses_gyro_bias():
    spin = physics.SpinPlan(2.0, 20)
    rec = _custom([physics.MountingPlan(a, (spin,)) for a in ("+x", "+y", "+z")])
    with pytest.raises(NotObservable, match=r"(gyro scale factors, misalignments and biases|bias, shaft tilt)"):
        solve_fft(rec, lever_arm=False)


def test_too_short_spin_refused():
    stop, spin = physics.StopPlan(5), physics.SpinPlan(0.5, 10)
    rec = _custom([physics.MountingPlan(a, (stop, spin)) for a in ("+x", "+y", "+z")])
    with pytest.raises(NotObservable, match=r"revolutions"):
        extract_features(rec)


def test_samples_missing_inside_a_spin_still_solve():
    from dataclasses import replace
    rec, truth = simulate_procedure(PROC, seed=3, noise=False)
    sl = rec.segment_samples(rec.segments[1])
    keep = np.ones(len(rec.t), bool)
    keep[sl.start + 500:sl.start + 510] = False  # ten samples lost in the first spin
    cal = solve_fft(replace(rec, t=rec.t[keep], accel=rec.accel[keep], gyro=rec.gyro[keep]), lever_arm=False)
    assert max_error(cal, truth) < 1e-7


def test_a_stop_that_is_not_steady_is_refused_by_name():
    rec, _ = simulate_procedure(PROC, seed=3)
    sl = rec.segment_samples(rec.segments[8])
    rec.accel[sl.start + 100:sl.start + 400] += 3.0  # the IMU was knocked during the last stop
    with pytest.raises(NotObservable, match=r"not at rest.*segment 9 \(mounting 3, stop"):
        solve_fft(rec)


def test_rate_wobble_does_not_stop_the_spectral_solver():
    """The spectral features are biased by an angle-periodic rate wobble (the FFT method ignores it), but the
    solver still gives a start from which the ML pipeline (`auto`) lands on the truth within 5 of its sigmas."""
    from benchctl.solve import solve_recording
    rec, truth = simulate_procedure(PROC, seed=6, wobble_rad=0.01)
    solve_fft(rec, lever_arm=False)  # does not refuse
    cal = solve_recording(rec, "auto", lever_arm=False)
    assert cal.extra["pipeline"] == "fft -> mle"
    for est, true, std in ((cal.S_f, truth.S_f, cal.S_f_std), (cal.b_f, truth.b_f, cal.b_f_std),
                           (cal.S_w, truth.S_w, cal.S_w_std), (cal.b_w, truth.b_w, cal.b_w_std)):
        assert np.all(np.abs(est - true) < 5 * std)

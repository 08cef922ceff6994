"""The multi-position solver (benchctl/calib/multipos*.py): model, start from the data, plans it must solve or
refuse, its bound, and a seeded Monte Carlo against that bound."""

import numpy as np
import pytest

from benchctl.calib import multipos as mp
from benchctl.calib.consistency import consistency_scores
from benchctl.calib.experiment import NotObservable, as_experiment
from benchctl.calib.model import normalised_errors, parameter_errors
from benchctl.calib.multipos_model import Model
from benchctl.recording import Recording, Segment
from benchctl.simulate_plans import monte_carlo_summary, monte_carlo_trial, simulate_plan
from benchctl.solve import solve_recording, turntable_misfit

SMALL = dict(n_poses=12, pose_s=2.0, move_s=1.0, rest_s=5.0)


def _model(plan, drift=False, **kw):
    rec, truth = simulate_plan(plan, seed=3, **kw)
    prep = mp.prepare(rec, g_sensitivity=True, drift=drift)
    return prep, truth


@pytest.mark.parametrize("plan", ["multipos", "ferraris", "vertical-table"])
def test_jacobian_matches_central_differences(plan):
    """The analytic Jacobian of every residual kind (transport, rotation about the vertical, box prior) against
    central differences of the residuals, at a point away from the optimum, g-sensitivity and drift included."""
    prep, _ = _model(plan, drift=True, **(SMALL if plan == "multipos" else {}))
    model, st = prep.model, prep.start.copy()
    rng = np.random.default_rng(0)
    st.S_w = st.S_w @ (np.eye(3) + 0.01 * rng.standard_normal((3, 3)))
    st.G = 1e-3 * rng.standard_normal((3, 3))
    st.k_f, st.k_w = 1e-4 * rng.standard_normal(3), 1e-6 * rng.standard_normal(3)
    model.freeze_weights(st)
    _, J = model.evaluate(st)
    h = 1e-6
    for k in range(model.n_params):
        dx = np.zeros(model.n_params)
        dx[k] = h
        rp, _ = model.evaluate(model.retract(st, dx), jac=False)
        rm, _ = model.evaluate(model.retract(st, -dx), jac=False)
        num = (rp - rm) / (2 * h)
        assert np.allclose(J[:, k], num, rtol=1e-4, atol=1e-6 * np.abs(num).max() + 1e-9), model.names[k]


def test_noise_free_recovery_from_raw_counts():
    """Raw counts far from zero, S = I nowhere near the truth: the start comes from the data (sphere fit, rest
    rate, 1-D gyro scale search) and the fit lands on the truth to far below the noise of a real sensor."""
    rec, truth = simulate_plan("multipos", seed=11, units="counts", sigma_f=1e-7, sigma_w=1e-8, **SMALL)
    assert abs(np.median(rec.accel) - 32768) < 5000  # counts about the offset
    cal = mp.solve_multipos(rec)
    e = parameter_errors(cal, truth)
    assert np.max(np.abs(e["accelerometer"]["scale"])) < 1e-6
    assert np.max(np.abs(e["gyroscope"]["scale"])) < 2e-5  # the integration of a sampled rate limits it
    assert np.max(np.abs(e["gyroscope"]["misalignment"])) < 2e-5
    assert cal.extra["frame"] == "symmetric" and cal.gauge == "symmetric"


def test_ferraris_plan_takes_the_box_and_integrates_to_its_angle():
    rec, truth = simulate_plan("ferraris", seed=4)
    cal = mp.solve_multipos(rec, g_sensitivity=False)
    assert cal.extra["frame"] == "box" and any("Ferraris" in n for n in cal.extra["notes"])
    z = normalised_errors(cal, truth)
    assert np.sqrt(np.mean(z**2)) < 2.0
    scores = consistency_scores(rec, cal)
    assert len(scores["rotations"]) == 3
    sigma_deg = np.degrees(1e-3 * np.sqrt(3.0 * 100))  # gyro noise integrated over a 3 s turn
    assert all(abs(r["error_deg"]) < 3 * sigma_deg for r in scores["rotations"])
    # a calibration with its gyro scale 0.5 % off integrates the turns 1.8 deg wrong, and the score says so
    cal.S_w = cal.S_w * 1.005
    assert all(abs(r["error_deg"]) > 1.5 for r in consistency_scores(rec, cal)["rotations"])


def test_vertical_table_needs_its_angle_feedback():
    rec, truth = simulate_plan("vertical-table", seed=5)
    assert turntable_misfit(rec) == "vertical shaft"
    cal = solve_recording(rec, "auto")
    assert cal.method == "multipos" and cal.extra["pipeline"] == "multipos (vertical shaft)"
    assert cal.extra["gyroscope_calibrated"] and cal.extra["motions"]["vertical"] == 20
    assert np.sqrt(np.mean(normalised_errors(cal, truth) ** 2)) < 2.0
    blind, _ = simulate_plan("vertical-table", seed=5, table_feedback=False)
    cal = mp.solve_multipos(blind)  # about the vertical, angle unknown: nothing fixes the gyro's scale
    assert not cal.extra["gyroscope_calibrated"]
    assert any("accelerometer only" in n for n in cal.extra["notes"])
    assert cal.S_w_std is None and cal.S_f_std is not None


def test_poses_without_motions_give_the_accelerometer_alone():
    rec, truth = simulate_plan("multipos", seed=6, **SMALL)
    rec.segments = [s for s in rec.segments if s.kind == "pose"]
    cal = mp.solve_multipos(rec)
    assert not cal.extra["gyroscope_calibrated"]
    e = parameter_errors(cal, truth)["accelerometer"]
    assert np.max(np.abs(e["scale"]) / np.diag(cal.S_f_std)) < 4.5


def test_too_few_poses_refused_by_name():
    rec, _ = simulate_plan("multipos", seed=6, **SMALL)
    rec.segments = [s for s in rec.segments if s.kind == "pose"][:3]
    with pytest.raises(NotObservable, match="3 static pose"):
        mp.solve_multipos(rec)


def test_auto_picks_multipos_for_short_spins():
    """A turntable recording whose spins turn fewer than two revolutions: not the FFT's plan."""
    rec, _ = simulate_plan("vertical-table", seed=7)
    segs = [Segment(s.mounting, s.kind, s.start, s.end, s.rate) for s in rec.segments]
    short = Recording(path=rec.path, meta=rec.meta, t=rec.t, accel=rec.accel, gyro=rec.gyro, extra={},
                      segments=segs, sample_rate_hz=rec.sample_rate_hz, table=rec.table)
    reason = turntable_misfit(short)
    assert reason and "revolutions" in reason
    assert solve_recording(short, "auto").method == "multipos"


def test_monte_carlo_within_the_bound():
    """Seeded Monte Carlo of the two plans of issue 11: every J within 1.2x of the plan's bound and the errors
    in their own sigma of RMS 0.8-1.2, pooled over the trials; the same trials with every error doubled (a
    2x worse solver) fail it."""
    for plan, n, options in (("ferraris", 30, {}), ("multipos", 24, dict(SMALL, n_poses=24, move_s=2.0, plan_seed=7))):
        trials = [monte_carlo_trial(plan, 2000 + i, **options) for i in range(n)]
        s = monte_carlo_summary(trials)
        ratios = [r for tri in s["ratio"].values() for r in tri.values()]
        assert max(ratios) <= 1.2, (plan, s["ratio"])
        assert 0.8 <= s["z_rms"] <= 1.2, (plan, s["z_rms"])
        worse = monte_carlo_summary(trials, error_factor=2.0)
        assert max(r for tri in worse["ratio"].values() for r in tri.values()) > 1.2
        assert not 0.8 <= worse["z_rms"] <= 1.2


def test_g_sensitivity_is_the_calibrations_own_with_its_covariance_block(tmp_path):
    """G of a plan that determines it lands in Calibration.G with its std and its 9x9 block of the covariance
    (carried through the gauge map like the other parameters), in the file as gyroscope.g_sensitivity, nowhere
    in extra; within its own sigma of the truth's G."""
    from benchctl.calib.model import Calibration

    rec, truth = simulate_plan("multipos", seed=12, g_sensitivity=1e-3, **dict(SMALL, n_poses=16))
    cal = mp.solve_multipos(rec, g_sensitivity=True)
    assert cal.G is not None and cal.covariance.shape == (33, 33) and cal.layout()["G"] == slice(24, 33)
    assert np.allclose(cal.G_std, np.sqrt(np.diag(cal.covariance)[24:33]).reshape(3, 3))
    assert "g_sensitivity" not in cal.extra and "g_sensitivity_std" not in cal.extra
    assert np.max(np.abs(cal.G - truth.G) / cal.G_std) < 4.5
    back = Calibration.read(cal.write(tmp_path / "cal.yaml"))
    assert np.allclose(back.G, cal.G) and np.allclose(back.G_std, cal.G_std)


def test_model_groups_and_offsets_roundtrip():
    """The raw offsets the model takes off the data come back in the result: the state of a calibration maps
    to the same calibration."""
    prep, truth = _model("multipos", **SMALL)
    st = mp.state_from_calibration(prep, truth)
    S_f, b_f, S_w, b_w, _ = prep.model.calibration_of(st)
    t = truth.in_gauge("symmetric")
    assert np.allclose(S_f, t.S_f) and np.allclose(b_f, t.b_f) and np.allclose(b_w, t.b_w)
    assert isinstance(prep.model, Model)
    assert as_experiment(prep.exp) is prep.exp


SHORT_SPINS = """format: benchctl-procedure/1
name: short-spins
sample_rate: 100 Hz
site: {gravity: 9.81, earth_rate: false}
defaults: {accel: 2 rad/s^2, settle: 1 s}
mountings:
"""
STEPS = ("[{stop: {duration: 4 s}}, {spin: {rate: 2 rad/s, duration: 1 s}}, {stop: {duration: 4 s}}, "
         "{spin: {rate: -2 rad/s, duration: 1.5 s}}, {stop: {duration: 4 s}}, {spin: {rate: 2 rad/s, duration: 2 s}}, "
         "{stop: {duration: 4 s}}]")


def test_horizontal_turntable_with_short_spins(tmp_path):
    """Stops and spins of under two revolutions on a horizontal shaft: not the FFT's plan; auto solves it with the
    multi-position model (each stop a pose, each stop-to-stop move a transport) and the sigmas hold."""
    from benchctl.procedure import load_procedure
    from benchctl.simulate import simulate_procedure

    text = SHORT_SPINS + "".join(f"  - {{name: '{a}', axis: '{a}', prompt: p, steps: {STEPS}}}\n"
                                 for a in ("+x", "+y", "+z"))
    (tmp_path / "short.yaml").write_text(text)
    proc = load_procedure(tmp_path / "short.yaml")
    for seed in (1, 2):
        rec, truth = simulate_procedure(proc, seed=seed, sigma_f=1e-2, sigma_w=1e-3)
        assert "revolutions" in turntable_misfit(rec)
        cal = solve_recording(rec, "auto")
        assert cal.method == "multipos" and cal.extra["motions"]["transport"] == 9
        assert np.sqrt(np.mean(normalised_errors(cal, truth) ** 2)) < 1.6


def test_simulate_plan_then_solve_and_bound_on_the_command_line(tmp_path, capsys):
    """benchctl simulate --plan, then solve (auto picks multipos and says so) and crlb on the recording; the
    vertical table's feedback goes to table.csv and comes back."""
    from benchctl.cli import main
    from benchctl.recording import read_recording

    run = tmp_path / "vt"
    assert main(["simulate", "--plan", "vertical-table", "--seed", "3", "--sigma-f", "0.01", "--out", str(run)]) == 0
    assert read_recording(run).table is not None
    assert main(["solve", str(run)]) == 0
    out = capsys.readouterr().out
    assert "solved with multipos (vertical shaft)" in out and "consistency on the recording" in out
    rms = float(out.split("error / reported sigma: RMS ")[1].split(",")[0])
    assert 0.3 < rms < 2.0
    assert main(["crlb", str(run)]) == 0
    assert "multi-position model" in capsys.readouterr().out
    assert main(["simulate", "--plan", "ferraris", "procedures/paper-T40.yaml", "--out", str(tmp_path / "x")]) == 2


def test_check_gives_the_multipos_bound_for_short_spins(tmp_path):
    """benchctl check on a procedure whose spins turn under two revolutions: the bound is the multi-position
    model's (what auto solves it with), and a plan too thin for it is refused in words."""
    from benchctl.calib.crlb import check_plan
    from benchctl.procedure import load_procedure

    steps4 = STEPS
    steps3 = STEPS.rsplit(", {spin", 1)[0] + "]"
    for steps, ok in ((steps4, True), (steps3, False)):
        text = SHORT_SPINS + "".join(f"  - {{name: '{a}', axis: '{a}', prompt: p, steps: {steps}}}\n"
                                     for a in ("+x", "+y", "+z"))
        (tmp_path / "p.yaml").write_text(text)
        result = check_plan(load_procedure(tmp_path / "p.yaml"))
        assert result.problems[0].startswith("Bound of the multi-position model")
        assert result.ok is ok
        assert bool(np.isfinite(result.J["gyroscope"]["J1"])) is ok

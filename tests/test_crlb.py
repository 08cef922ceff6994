"""The Cramer-Rao bound: against closed-form limits, the model's symmetries, degenerate plans and the CLI."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchctl.calib import batch_model as bm
from benchctl.calib.crlb import check_plan, crlb_for_procedure, crlb_for_recording, procrustes_projection
from benchctl.calib.model import Calibration, parameter_errors
from benchctl.cli import main
from benchctl.procedure import TriadLimits, load_procedure
from benchctl.simulate import simulate_procedure

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
SIGMA = 1e-3


def without_stops(proc):
    return replace(proc, mountings=tuple(replace(m, steps=tuple(s for s in m.steps if s.kind == "spin"))
                                         for m in proc.mountings))


def test_gyro_bounds_match_closed_form():
    """With stops, the gyro bias is the mean of the stop samples (sigma/sqrt(N_stop)); the scale factor of
    axis i comes from the one spin about i, sigma/(w sqrt N_spin), plus the bias uncertainty divided by w."""
    res = crlb_for_procedure(PAPER, sigma_f=SIGMA, sigma_w=SIGMA)
    n_stop, n_spin, w = 6 * 4000, 4000, 2.0
    bias = SIGMA / np.sqrt(n_stop)
    assert res.J["gyroscope"]["J3"] == pytest.approx(bias, rel=0.01)
    assert res.J["gyroscope"]["J1"] == pytest.approx(np.hypot(SIGMA / (w * np.sqrt(n_spin)), bias / w), rel=0.01)


def test_bound_scales_with_noise_and_duration():
    base = crlb_for_procedure(PAPER)
    double = crlb_for_procedure(PAPER, sigma_f=2 * SIGMA, sigma_w=2 * SIGMA)
    longer = crlb_for_procedure(load_procedure(ROOT / "procedures" / "paper-T160.yaml"))
    for triad in ("accelerometer", "gyroscope"):
        for j in ("J1", "J2", "J3"):
            assert double.J[triad][j] == pytest.approx(2 * base.J[triad][j], rel=1e-6)
            # four times the samples: about half the error (the stop-angle draws differ a little)
            assert 0.4 < longer.J[triad][j] / base.J[triad][j] < 0.6


def test_paper_plan_is_fully_observable():
    res = crlb_for_procedure(PAPER)
    assert res.ok and res.rank == res.n_params and not res.problems
    assert all(np.isfinite(v) for t in res.J.values() for v in t.values())


def test_extended_models_cost_accuracy_but_stay_observable():
    base, lever, harm = crlb_for_procedure(PAPER), crlb_for_procedure(PAPER, lever_arm=True), \
        crlb_for_procedure(PAPER, harmonics=2)
    for res in (lever, harm):
        assert res.ok
        assert res.J["accelerometer"]["J3"] > base.J["accelerometer"]["J3"]
    # the lever arm trades against the accelerometer bias: a clear loss, not a rounding effect
    assert lever.J["accelerometer"]["J3"] > 1.3 * base.J["accelerometer"]["J3"]


@pytest.mark.parametrize("plan, words", [
    (replace(PAPER, mountings=PAPER.mountings[:1]), ["accelerometer", "three independent"]),
    (replace(PAPER, mountings=PAPER.mountings[:2]), ["accelerometer misalignment", "gyroscope"]),
    (without_stops(PAPER), ["gyroscope bias", "stops"]),
])
def test_degenerate_plans_are_flagged(plan, words):
    res = crlb_for_procedure(plan)
    assert not res.ok
    assert res.rank < res.n_params
    text = " ".join(res.problems)
    for w in words:
        assert w in text, text
    assert not check_plan(plan).ok


def test_no_stops_only_the_gyro_is_lost():
    res = crlb_for_procedure(without_stops(PAPER))
    assert all(np.isfinite(v) for v in res.J["accelerometer"].values())
    assert all(np.isinf(v) for v in res.J["gyroscope"].values())
    assert all(name.startswith("gyroscope") for name in res.unobservable)
    assert res.n_params - res.rank == 3  # S_w W_k + b_w = w e_k: 12 unknowns, 9 equations


def test_lever_arm_without_stops_is_confounded_with_bias_and_tilt():
    res = crlb_for_procedure(without_stops(PAPER), lever_arm=True)
    assert any("lever arm" in p for p in res.problems)
    assert np.isinf(res.J["accelerometer"]["J3"])


def test_check_plan_applies_the_procedure_bias_std_limits():
    assert check_plan(PAPER).ok  # 1e-3 m/s^2 and 1e-4 rad/s limits are far above the bound
    strict = replace(PAPER, limits=replace(PAPER.limits, gyroscope=TriadLimits(bias_std=1e-6)))
    res = check_plan(strict)
    assert not res.ok and res.limit_failures == ["gyroscope.bias_std"]
    assert any("gyroscope bias 1-sigma" in p for p in res.problems)


def test_per_mounting_rotation_about_the_shaft_is_a_null_direction():
    """Rotating a mounting frame about the shaft while shifting its segment angles leaves every sample
    unchanged: the reason the model has no rotation about e1 (algorithms.md 6.2)."""
    from benchctl.calib.crlb import plan_geometry

    segments, st = plan_geometry(PAPER)
    model = bm.BatchModel(segments, bm.Site(earth_rate=True, latitude_deg=50.0, shaft_azimuth_deg=20.0),
                          lever_arm=True, harmonics=1)
    st = model.adapt_state(st)
    st.r = np.array([0.02, -0.01, 0.03])
    for k in st.harm:
        st.harm[k] = np.array([[0.01, -0.02]])
    delta = 0.3
    moved = st.copy()
    c, s = np.cos(delta), np.sin(delta)
    Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    moved.C[0] = st.C[0] @ Rx  # f = C Rx(theta)^T v: C Rx(delta) Rx(theta + delta)^T = C Rx(theta)^T
    for k, seg in enumerate(segments):
        if seg.mounting == 0:
            if seg.kind == "spin":
                moved.phi[k] = st.phi[k] + delta
                # harmonics are of the nominal angle: shifting it rotates their phase
                a, b = st.harm[k][0]
                moved.harm[k] = np.array([[a * c - b * s, a * s + b * c]])
            else:
                moved.theta[k] = st.theta[k] + delta
    for k, seg in enumerate(segments):
        y0 = np.hstack(model.raw_model(k, st))
        y1 = np.hstack(model.raw_model(k, moved))
        assert np.max(np.abs(y1 - y0)) < 1e-12, (k, seg.kind)


def test_procrustes_projection_matches_gauge_free_errors_to_first_order():
    rng = np.random.default_rng(3)
    truth = Calibration(S_f=np.eye(3) + 0.01 * rng.standard_normal((3, 3)), b_f=0.05 * rng.standard_normal(3),
                        S_w=np.eye(3) + 0.01 * rng.standard_normal((3, 3)), b_w=0.002 * rng.standard_normal(3))
    L = procrustes_projection(truth.S_f, truth.b_f, truth.S_w, truth.b_w)
    for rotate in (False, True):
        e = 1e-6 * rng.standard_normal(24)
        est = Calibration(S_f=truth.S_f + e[:9].reshape(3, 3), b_f=truth.b_f + e[9:12],
                          S_w=truth.S_w + e[12:21].reshape(3, 3), b_w=truth.b_w + e[21:24])
        if rotate:  # a gauge rotation of the estimate changes nothing after alignment
            from scipy.spatial.transform import Rotation
            est = est.rotated(Rotation.from_rotvec([1e-3, -2e-3, 5e-4]).as_matrix())
        pe = parameter_errors(est, truth)
        got = np.concatenate([v for t in ("accelerometer", "gyroscope") for v in pe[t].values()])
        Le = L @ e
        off = ~np.eye(3, dtype=bool)
        want = np.concatenate([np.diag(Le[:9].reshape(3, 3)), Le[:9].reshape(3, 3)[off], Le[9:12],
                               np.diag(Le[12:21].reshape(3, 3)), Le[12:21].reshape(3, 3)[off], Le[21:24]])
        assert np.allclose(got, want, atol=1e-9), np.max(np.abs(got - want))


def test_recording_bound_agrees_with_the_plan_bound():
    rec, _ = simulate_procedure(PAPER, seed=21)
    res_rec = crlb_for_recording(rec, sigma_f=SIGMA, sigma_w=SIGMA)
    res_plan = crlb_for_procedure(PAPER)
    assert res_rec.ok
    for triad in ("accelerometer", "gyroscope"):
        for j in ("J1", "J2", "J3"):
            # one recording's stop angles differ from the plan's mean over start angles
            assert res_rec.J[triad][j] == pytest.approx(res_plan.J[triad][j], rel=0.25)
    # noise estimated from the data when not given
    est = crlb_for_recording(rec)
    assert np.allclose(est.sigma_f, SIGMA, rtol=0.05) and np.allclose(est.sigma_w, SIGMA, rtol=0.05)


def test_cli_json_and_exit_codes(tmp_path, capsys):
    assert main(["crlb", str(ROOT / "procedures" / "paper-T40.yaml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["accelerometer"]) == {"J1", "J2", "J3"} and set(out["gyroscope"]) == {"J1", "J2", "J3"}
    assert out["gyroscope"]["J3"] == pytest.approx(SIGMA / np.sqrt(24000), rel=0.01)

    text = (ROOT / "procedures" / "paper-T40.yaml").read_text()
    one = text.split("  - name: y-along-shaft")[0] + text[text.index("solve:"):]
    path = tmp_path / "one.yaml"
    path.write_text(one)
    assert main(["crlb", str(path)]) == 2  # bad input for a plan: not a DUT's verdict
    printed = capsys.readouterr().out
    assert "unobservable" in printed and "accelerometer" in printed

    assert main(["crlb", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err
    assert main(["crlb", str(ROOT / "procedures" / "paper-T40.yaml"), "--sigma-f", "-1"]) == 2

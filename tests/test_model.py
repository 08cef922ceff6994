"""The calibration model: gauges, file, apply, gauge-free comparison."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchctl.calib.model import (Calibration, CalibrationFileError, j_metrics, parameter_errors,
                                  truth_calibration)


def random_cal(seed=0, cov=True):
    rng = np.random.default_rng(seed)
    return Calibration(S_f=np.eye(3) + 0.01 * rng.standard_normal((3, 3)), b_f=0.05 * rng.standard_normal(3),
                       S_w=np.eye(3) + 0.01 * rng.standard_normal((3, 3)), b_w=1e-3 * rng.standard_normal(3),
                       covariance=np.diag(rng.uniform(1e-12, 1e-10, 24)) if cov else None)


def test_gauges_and_conversion_keep_the_calibrated_output_up_to_rotation():
    cal = random_cal()
    sym, tri = cal.in_gauge("symmetric"), cal.in_gauge("upper-triangular")
    assert np.allclose(sym.S_f, sym.S_f.T) and np.all(np.linalg.eigvalsh(sym.S_f) > 0)
    assert np.allclose(np.tril(tri.S_f, -1), 0) and np.all(np.diag(tri.S_f) > 0)
    back = tri.in_gauge("symmetric")
    assert np.allclose(back.S_f, sym.S_f) and np.allclose(back.b_w, sym.b_w)
    # the norm of the calibrated specific force does not depend on the gauge
    f = np.random.default_rng(1).standard_normal((5, 3))
    assert np.allclose(np.linalg.norm(sym.apply(f, f)[0], axis=1), np.linalg.norm(tri.apply(f, f)[0], axis=1))


def test_gauge_free_errors_ignore_a_common_rotation():
    truth = random_cal(1, cov=False)
    U = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    errs = parameter_errors(truth.rotated(U), truth)
    assert all(np.allclose(v, 0, atol=1e-12) for triad in errs.values() for v in triad.values())
    J = j_metrics(parameter_errors(truth.rotated(U).in_gauge("upper-triangular"), truth))
    assert all(v < 1e-12 for triad in J.values() for v in triad.values())


def test_j_metrics_are_rms_over_entries():
    truth = random_cal(2, cov=False)
    est = Calibration(S_f=truth.S_f + np.diag([1e-6, -1e-6, 1e-6]), b_f=truth.b_f + [2e-5, 0, 0],
                      S_w=truth.S_w, b_w=truth.b_w)
    J = j_metrics(parameter_errors(est, truth))
    assert J["accelerometer"]["J1"] == pytest.approx(1e-6, rel=0.05)
    assert J["accelerometer"]["J3"] == pytest.approx(2e-5 / np.sqrt(3), rel=0.01)


def test_file_round_trip(tmp_path):
    cal = random_cal(3).in_gauge("symmetric")
    cal.lever_arm_m = np.array([0.01, 0.02, -0.03])
    cal.imu = {"serial": "SIM-0001"}
    cal.residuals = {"accel_rms": 1e-3}
    path = cal.write(tmp_path / "calibration.yaml")
    back = Calibration.read(path)
    assert np.array_equal(back.S_f, cal.S_f) and np.array_equal(back.b_w, cal.b_w)
    assert np.array_equal(back.S_f_std, cal.S_f_std) and np.array_equal(back.lever_arm_m, cal.lever_arm_m)
    assert back.imu["serial"] == "SIM-0001" and back.gauge == "symmetric"


def test_bad_file_names_the_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("format: benchctl-calibration/1\naccelerometer: {matrix: [[1,0],[0,1]], bias: [0,0,0]}\n")
    with pytest.raises(CalibrationFileError, match=r"c.yaml: accelerometer.matrix: expected finite numbers"):
        Calibration.read(p)
    p.write_text("format: other/1\n")
    with pytest.raises(CalibrationFileError, match=r"format: expected 'benchctl-calibration/1'"):
        Calibration.read(p)


def test_truth_in_symmetric_gauge():
    rng = np.random.default_rng(4)
    S = np.eye(3) + 0.02 * rng.standard_normal((3, 3))
    t = truth_calibration(S, np.ones(3), np.eye(3), np.zeros(3))
    assert np.allclose(t.S_f, t.S_f.T)
    assert np.allclose(t.S_f.T @ t.S_f, S.T @ S)  # same ellipsoid


def test_normalised_errors_measure_the_error_in_reported_sigma():
    """An estimate off the truth by exactly 2 sigma in one parameter and exact elsewhere."""
    from benchctl.calib.model import normalised_errors

    truth = truth_calibration(np.eye(3) * 1.001, np.array([0.01, 0.0, 0.0]), np.eye(3), np.zeros(3))
    cov = np.diag(np.full(24, 1e-6**2))
    est = replace(truth, covariance=cov, method="fft")
    est.b_f = truth.b_f + np.array([2e-6, 0.0, 0.0])
    z = normalised_errors(est, truth)
    assert z.shape == (24,) and z[9] == pytest.approx(2.0) and np.count_nonzero(np.abs(z) > 1e-6) == 1
    assert normalised_errors(replace(truth, covariance=None), truth) is None

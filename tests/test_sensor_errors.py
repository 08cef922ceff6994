"""Real sensor errors (issue 16): the simulator's G, drift, temperature and range; the noise analysis of the stops;
the ML solver's extended model against the simulator's truth; the result file's new sections."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchctl.calib.model import Calibration
from benchctl.calib.noise import allan_sums, analyse_noise, pooled_allan_deviation
from benchctl.procedure import load_procedure
from benchctl.simulate import simulate_procedure
from sim import physics

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_procedure(ROOT / "procedures" / "paper-T40.yaml")


def shortened(proc, seconds):
    return replace(proc, mountings=tuple(
        replace(m, steps=tuple(replace(s, duration_s=float(seconds)) for s in m.steps)) for m in proc.mountings))


# ----------------------------------------------------------------------------------------------- simulator
def test_the_simulated_gyro_sees_G_times_the_calibrated_specific_force():
    G = 1e-3 * np.arange(9).reshape(3, 3)
    errors = physics.SensorErrors(S_w=np.diag([1.01, 0.99, 1.0]), G=G)
    f = np.array([[0.0, 0.0, 9.81], [9.81, 0.0, 0.0]])
    w = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]])
    f_raw, w_raw = errors.raw(f, w, None)
    cal = Calibration(S_f=errors.S_f, b_f=errors.b_f, S_w=errors.S_w, b_w=errors.b_w, G=G)
    f_cal, w_cal = cal.apply(f_raw, w_raw)  # apply inverts the simulator exactly, G included
    assert np.allclose(f_cal, f) and np.allclose(w_cal, w)
    assert not np.allclose(w_raw @ errors.S_w.T, w)  # without G it would not


def test_range_saturates_and_sets_the_status_clipping_bits():
    errors = physics.SensorErrors(accel_range_m_s2=5.0, gyro_range_rad_s=1.0)
    f, w, status = errors.saturate(np.array([[6.0, 0.0, -7.0], [1.0, 1.0, 1.0]]),
                                   np.array([[0.0, 1.5, 0.0], [0.1, 0.1, 0.1]]))
    assert f[0, 0] == 5.0 and f[0, 2] == -5.0 and w[0, 1] == 1.0
    assert status[0] == (1 << 8) | (1 << 10) | (1 << 12) and status[1] == 0


def test_self_heating_drift_and_the_truth_as_the_runs_mean_bias():
    rec, truth = simulate_procedure(shortened(PAPER, 10), seed=3, self_heating_k=10.0, bias_rw=(2e-5, 2e-5))
    temp = rec.extra["temp"]
    assert temp[0] == pytest.approx(25.0) and np.all(np.diff(temp) >= 0) and np.ptp(temp) > 2.0
    assert truth.temp_coeff_f is not None and truth.temp_ref_c == pytest.approx(temp.mean(), abs=0.5)
    # the ideal sensor's recording of a seed is what it always was (the extra errors draw from their own stream)
    plain, _ = simulate_procedure(shortened(PAPER, 10), seed=3)
    again, _ = simulate_procedure(shortened(PAPER, 10), seed=3, g_sensitivity=0.0)
    assert np.array_equal(plain.accel, again.accel)


# ----------------------------------------------------------------------------------------------- noise
def test_pooled_allan_deviation_matches_allantools_and_recovers_the_noise():
    allantools = pytest.importorskip("allantools")
    rng = np.random.default_rng(0)
    fs, sigma = 100.0, 1e-3
    y = sigma * rng.standard_normal((4000, 1))
    ms = np.array([1, 2, 4, 8, 16, 32, 64])
    ours, _ = pooled_allan_deviation([y], fs, ms)
    taus, ref, _, _ = allantools.oadev(y[:, 0], rate=fs, data_type="freq", taus=ms / fs)
    assert np.allclose(ours[:, 0], ref, rtol=1e-9)
    # pooling two pieces = the sums of each (no difference across the gap)
    s1, n1 = allan_sums(y[:2000], 4)
    s2, n2 = allan_sums(y[2000:], 4)
    pooled, _ = pooled_allan_deviation([y[:2000], y[2000:]], fs, np.array([4]))
    assert pooled[0, 0] == pytest.approx(np.sqrt((s1 + s2)[0] / (2 * 16 * (n1 + n2))))
    # white noise: sigma(tau) = N / sqrt(tau)
    assert np.allclose(ours[:, 0] * np.sqrt(ms / fs), sigma / np.sqrt(fs), rtol=0.15)


def test_the_stops_noise_analysis_finds_a_random_walk_only_where_there_is_one():
    plain, _ = simulate_procedure(PAPER, seed=7, sigma_f=2e-3, sigma_w=5e-4)
    na = analyse_noise(plain)
    assert np.allclose(na.white_density, np.repeat([2e-3, 5e-4], 3) / 10.0, rtol=0.05)  # per sqrt(Hz), 100 Hz
    assert not any(d["significant"] for d in na.drift.values())
    drifting, _ = simulate_procedure(PAPER, seed=7, bias_rw=(2e-5, 2e-5))
    na = analyse_noise(drifting)
    for triad in ("accelerometer", "gyroscope"):
        d = na.drift[triad]
        assert d["significant"] and d["p_value"] < 1e-3
        assert d["intensity"] == pytest.approx(2e-5, rel=0.35)
    section = na.to_dict()
    assert set(section["gyroscope"]) >= {"white_density", "bias_instability", "random_walk"}


# ----------------------------------------------------------------------------------------------- ML extended
def z_of(est, true, std):
    return np.ravel((np.asarray(est) - np.asarray(true)) / np.asarray(std))


def test_mle_estimates_G_and_the_result_file_carries_it(tmp_path):
    from benchctl.solve import solve_recording

    rec, truth = simulate_procedure(PAPER, seed=11, g_sensitivity=1e-4)
    cal = solve_recording(rec, "auto")
    sel = cal.extra["model_selection"]
    assert sel["g_sensitivity"] and sel["g_sensitivity_test"]["lr"] > sel["g_sensitivity_test"]["critical"]
    assert np.all(np.abs(z_of(cal.G, truth.G, cal.G_std)) < 4)
    for est, true, std in ((cal.S_w, truth.S_w, cal.S_w_std), (cal.b_w, truth.b_w, cal.b_w_std)):
        assert np.all(np.abs(z_of(est, true, std)) < 4)
    path = cal.write(tmp_path / "calibration.yaml")
    back = Calibration.read(path)
    assert np.allclose(back.G, cal.G) and np.allclose(back.G_std, cal.G_std)
    assert back.to_dict()["model"].endswith("+ G f")
    assert "white_density" in back.noise["gyroscope"]
    # the ideal sensor: no G
    plain, _ = simulate_procedure(PAPER, seed=11)
    assert solve_recording(plain, "auto").G is None


def test_mle_with_drift_reports_the_runs_mean_bias_and_the_path_beside_it():
    from benchctl.solve import solve_recording

    rec, truth = simulate_procedure(PAPER, seed=12, bias_rw=(2e-5, 2e-5))
    cal = solve_recording(rec, "auto")
    path = cal.bias_path
    assert path is not None and len(path["t"]) == len(rec.segments)
    assert np.shape(path["gyroscope"]) == (len(rec.segments), 3) and "gyroscope_std" in path
    for est, true, std in ((cal.b_f, truth.b_f, cal.b_f_std), (cal.b_w, truth.b_w, cal.b_w_std)):
        assert np.all(np.abs(z_of(est, true, std)) < 4)
    # the white-noise model on the same run claims a sigma several times too small (gyro scale: the spins'
    # DC against the stops' biases, which the walk has moved by then)
    plain = solve_recording(rec, "mle", drift="off")
    assert np.max(np.diag(cal.S_w_std) / np.diag(plain.S_w_std)) > 2


def test_mle_estimates_bias_temperature_coefficients_when_the_run_warms_by_2K():
    from benchctl.solve import solve_recording

    rec, truth = simulate_procedure(PAPER, seed=13, self_heating_k=5.0)
    cal = solve_recording(rec, "auto")
    assert cal.temp_coeff_f is not None and cal.temp_ref_c == pytest.approx(truth.temp_ref_c, abs=0.01)
    for est, true, std in ((cal.temp_coeff_f, truth.temp_coeff_f, cal.temp_coeff_f_std),
                           (cal.temp_coeff_w, truth.temp_coeff_w, cal.temp_coeff_w_std),
                           (cal.b_f, truth.b_f, cal.b_f_std), (cal.b_w, truth.b_w, cal.b_w_std)):
        assert np.all(np.abs(z_of(est, true, std)) < 4)
    assert "temperature" in cal.to_dict()
    # applying it at another temperature moves the biases by k dT
    f0, w0 = cal.apply(np.zeros((1, 3)), np.zeros((1, 3)), temperature_c=cal.temp_ref_c)
    f1, w1 = cal.apply(np.zeros((1, 3)), np.zeros((1, 3)), temperature_c=cal.temp_ref_c + 1.0)
    G = cal.G if cal.G is not None else np.zeros((3, 3))
    assert np.allclose(f1 - f0, cal.temp_coeff_f) and np.allclose(w1 - w0, cal.temp_coeff_w + G @ cal.temp_coeff_f)
    # a run at constant temperature gets no coefficients
    flat, _ = simulate_procedure(PAPER, seed=13)
    assert solve_recording(flat, "auto").temp_coeff_f is None

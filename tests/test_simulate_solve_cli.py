"""The vertical slice as a user runs it: benchctl simulate, then benchctl solve."""

import numpy as np

from benchctl.calib.model import Calibration, j_metrics, parameter_errors
from benchctl.cli import main
from benchctl.recording import read_recording
from benchctl.simulate import simulate_procedure
from benchctl.procedure import load_procedure


def test_simulate_then_solve(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["simulate", "procedures/paper-T40.yaml", "--seed", "5", "--out", str(run), "--tilt-deg", "0.5"]) == 0
    assert main(["solve", str(run), "--method", "fft"]) == 0
    out = capsys.readouterr().out
    assert "ppm" in out and "deg/h" in out and "mg" in out
    # a simulated run: the result against its truth, in the result's own sigma
    rms = float(out.split("error / reported sigma: RMS ")[1].split(",")[0])
    assert 0.3 < rms < 2.0
    cal = Calibration.read(run / "calibration.yaml")
    truth = Calibration.read(run / "sim-truth.yaml")
    assert cal.imu["serial"] == "SIM-0005" and cal.source["procedure"]["name"] == "paper-T40"
    J = j_metrics(parameter_errors(cal, truth))
    # paper noise, T = 40 s: scale ~1e-6 (acc) and ~1e-5 (gyro); allow 5x
    assert J["accelerometer"]["J1"] < 5e-6 and J["gyroscope"]["J1"] < 5e-5
    assert J["accelerometer"]["J3"] < 1e-4 and J["gyroscope"]["J3"] < 5e-5


def test_written_recording_reads_back_identical(tmp_path):
    run = tmp_path / "run"
    assert main(["simulate", "procedures/paper-T40.yaml", "--seed", "9", "--out", str(run)]) == 0
    rec = read_recording(run)
    mem, _ = simulate_procedure(load_procedure("procedures/paper-T40.yaml"), seed=9)
    assert np.array_equal(rec.t, mem.t) and np.array_equal(rec.accel, mem.accel) and np.array_equal(rec.gyro, mem.gyro)
    assert rec.segments == mem.segments


def test_solve_reports_bad_run_directory(tmp_path, capsys):
    assert main(["solve", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err


def test_second_solve_keeps_the_runs_result(tmp_path, capsys):
    """Re-solving a run with another method writes calibration-METHOD.yaml beside the run's calibration.yaml
    (the runner's result, with its verdict) instead of replacing it."""
    run = tmp_path / "run"
    assert main(["simulate", "procedures/paper-T40.yaml", "--seed", "6", "--out", str(run)]) == 0
    assert main(["solve", str(run), "--method", "fft"]) == 0
    first = (run / "calibration.yaml").read_bytes()
    assert main(["solve", str(run), "--method", "ekf"]) == 0
    assert "writing calibration-ekf.yaml beside it" in capsys.readouterr().err
    assert (run / "calibration.yaml").read_bytes() == first
    assert Calibration.read(run / "calibration-ekf.yaml").method == "ekf"
    assert (run / "calibration-ekf.html").exists() and (run / "report.html").exists()


def test_ekf_noise_given_on_the_command_line(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["simulate", "procedures/paper-T40.yaml", "--seed", "7", "--out", str(run)]) == 0
    assert main(["solve", str(run), "--method", "ekf", "--noise", "1e-3,1e-3"]) == 0
    cal = Calibration.read(run / "calibration.yaml")
    assert cal.extra["noise"] == {"sigma_f_m_s2": 1e-3, "sigma_w_rad_s": 1e-3, "source": "given"}
    assert main(["solve", str(run), "--method", "fft", "--noise", "1e-3,1e-3"]) == 2
    assert "--noise applies to --method ekf only" in capsys.readouterr().err

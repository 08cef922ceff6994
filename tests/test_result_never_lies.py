"""A result that never lies (issue 16): clipped spins, wrong units, a fit that does not match, no motion.

Each case goes through ``benchctl solve`` as a user would and must end with a non-zero exit code, a message that
names the cause, and no calibration file written.
"""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchctl.cli import main
from benchctl.errors import EXIT_ABORTED
from benchctl.procedure import load_procedure
from benchctl.recording import Segment, read_recording, write_recording
from benchctl.simulate import simulate_procedure

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
IMUCAL = ROOT / "tests" / "data" / "imucal"


def shortened(proc, seconds):
    return replace(proc, mountings=tuple(
        replace(m, steps=tuple(replace(s, duration_s=float(seconds)) for s in m.steps)) for m in proc.mountings))


def write(tmp_path, recording, name="run", accel=None, gyro=None):
    out = tmp_path / name
    write_recording(out, recording.meta, recording.t, recording.accel if accel is None else accel,
                    recording.gyro if gyro is None else gyro, recording.segments, extra=recording.extra)
    return out


def solve(run, capsys, *args):
    code = main(["solve", str(run), *args])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_a_spin_faster_than_the_gyro_range_is_refused_by_name(tmp_path, capsys):
    rec, _ = simulate_procedure(shortened(PAPER, 10), seed=2, gyro_range=1.5)  # spins at 2 rad/s
    run = write(tmp_path, rec)
    assert read_recording(run).extra["status"].max() > 0  # the IMU flagged the clipping
    code, text = solve(run, capsys)
    assert code == EXIT_ABORTED
    assert "faster than the gyroscope's range" in text and "segment 2 (mounting 1, spin" in text
    assert not (run / "calibration.yaml").exists()


def test_a_saturated_gyro_without_range_or_status_word_is_refused_as_beyond_its_range(tmp_path, capsys):
    # an IMU that states no range and flags nothing: its gyro holds the full-scale value through the spin
    rec, _ = simulate_procedure(shortened(PAPER, 10), seed=2, gyro_range=1.5)  # spins at 2 rad/s
    meta = {**rec.meta, "imu": {k: v for k, v in rec.meta["imu"].items() if k != "range"}}
    run = write(tmp_path, replace(rec, meta=meta, extra={k: v for k, v in rec.extra.items() if k != "status"}))
    for method in ("auto", "ekf"):
        code, text = solve(run, capsys, "--method", method)
        assert code == EXIT_ABORTED, text
        assert "segment 2 (mounting 1, spin at 2 rad/s" in text and "beyond the gyroscope's range" in text
        assert "not steady" not in text
    assert not (run / "calibration.yaml").exists()


def test_check_refuses_a_spin_beyond_the_stated_gyro_range_before_the_run(tmp_path, capsys):
    text = (ROOT / "procedures" / "paper-T40.yaml").read_text()
    fast = tmp_path / "fast.yaml"
    fast.write_text(text.replace("\nmountings:", "\nimu: {gyro_range: 100 deg/s}\nmountings:", 1))  # 1.75 rad/s
    assert main(["check", str(fast)]) == EXIT_ABORTED
    out = capsys.readouterr()
    assert "the plan cannot calibrate" in out.err
    assert "mounting 1 (x-along-shaft) step 2: the spin at 2 rad/s is at or beyond the gyroscope's range" in out.out
    wide = tmp_path / "wide.yaml"
    wide.write_text(text.replace("\nmountings:", "\nimu: {gyro_range: 500 deg/s}\nmountings:", 1))
    assert main(["check", str(wide)]) == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("\nmountings:", "\nimu: {gyro_range: 3 m/s}\nmountings:", 1))
    assert main(["check", str(bad)]) == EXIT_ABORTED
    assert "imu.gyro_range: expected a rate" in capsys.readouterr().err


def test_a_segment_ruined_by_clipping_is_named_and_a_few_clipped_samples_are_left_out(tmp_path, capsys):
    # the accelerometer range at 9.5 m/s^2 clips the peaks of every axis that turns through gravity
    rec, _ = simulate_procedure(shortened(PAPER, 10), seed=2, accel_range=9.5)
    code, text = solve(write(tmp_path, rec), capsys)
    assert code == EXIT_ABORTED and "samples clipped" in text and "ruined" in text and "segment 2 (mounting 1, spin" in text
    # a handful of flagged samples (a vibration spike) are dropped, counted and reported, the solve goes on
    rec, truth = simulate_procedure(shortened(PAPER, 10), seed=2)
    status = np.zeros(len(rec.t), np.int64)
    spin = rec.segment_samples(rec.segments[1])
    status[spin.start + 100:spin.start + 110] = 1 << 11  # gyro x clipped
    rec.extra["status"] = status
    run = write(tmp_path, rec, "spike")
    code, text = solve(run, capsys)
    assert code == 0, text
    assert "10 clipped samples left out" in text
    from benchctl.calib.model import Calibration

    cal = Calibration.read(run / "calibration.yaml")
    assert cal.extra["clipping"]["samples"] == 10
    assert cal.extra["clipping"]["segments"][0]["segment"] == 2


@pytest.mark.parametrize("what, scale, unit", [("accel", 1 / 9.80665, "in g"), ("gyro", np.degrees(1), "deg/s")])
def test_recordings_in_g_or_deg_per_s_are_refused_naming_the_unit(tmp_path, capsys, what, scale, unit):
    rec, _ = simulate_procedure(shortened(PAPER, 10), seed=4)
    run = write(tmp_path, rec, accel=rec.accel * scale if what == "accel" else None,
                gyro=rec.gyro * scale if what == "gyro" else None)
    for method in ("auto", "fft", "ekf"):
        code, text = solve(run, capsys, "--method", method)
        assert code == EXIT_ABORTED and unit in text, (method, text)
        assert not (run / "calibration.yaml").exists()


def test_the_ekf_refuses_a_motionless_recording(tmp_path, capsys):
    # a recording whose spins never turned: the table stood still throughout
    rec, _ = simulate_procedure(shortened(PAPER, 10), seed=5)
    stops_only = [s for s in rec.segments if s.kind == "stop"]
    still = replace(rec, segments=stops_only)
    run = write(tmp_path, still, "stops")
    code, text = solve(run, capsys, "--method", "ekf")
    assert code == EXIT_ABORTED and "no spin" in text and "prior" in text
    # spins recorded while the table did not move
    gyro = rec.gyro.copy()
    for s in rec.segments:
        if s.kind == "spin":
            sl = rec.segment_samples(s)
            gyro[sl] = gyro[sl] - gyro[sl].mean(axis=0)
    run = write(tmp_path, rec, "still", gyro=gyro)
    code, text = solve(run, capsys, "--method", "ekf")
    assert code == EXIT_ABORTED and "did not turn" in text
    assert not (run / "calibration.yaml").exists()


def imucal_as_turntable_run(tmp_path, unit_rad: bool = True) -> Path:
    """imucal's Ferraris session laid out as a turntable run: per axis a mounting with the axis-up pose as a
    stop, the rotation about the vertical as a spin (2 pi over its duration) and the axis-down pose as a stop."""
    data = np.loadtxt(IMUCAL / "example_ferraris_session.csv", delimiter=",", skiprows=1)
    sections = json.loads((IMUCAL / "example_ferraris_session_list.json").read_text())
    fs = 102.4
    t = data[:, 0] / fs
    gyro = np.radians(data[:, 1:4]) if unit_rad else data[:, 1:4]
    accel = data[:, 4:7]
    segments = []
    for m, axis in enumerate("xyz", start=1):
        for name, kind in ((f"{axis}_p", "stop"), (f"{axis}_rot", "spin"), (f"{axis}_a", "stop")):
            sec = sections[name]
            start, end = t[sec["start"]], t[sec["end"] - 1]
            rate = 2 * np.pi / (end - start) if kind == "spin" else None
            segments.append(Segment(mounting=m, kind=kind, start=float(start), end=float(end), rate=rate))
    segments.sort(key=lambda s: s.start)
    meta = {"format": "benchctl-recording/1", "sample_rate_hz": fs, "imu": {"serial": "imucal-example"},
            "site": {"gravity": 9.81}}
    out = tmp_path / "imucal"
    write_recording(out, meta, t, accel, gyro, segments)
    return out


def test_a_fit_that_does_not_match_the_noise_is_never_written(tmp_path, capsys):
    """imucal's real Ferraris session, laid out as a turntable run, is not a turntable run: the fallback fit
    used to write an accelerometer scale of +13 980 565 ppm and exit 0. ``auto`` now takes it to the
    multi-position solver (its spins are single turns); the turntable model, asked for by name, refuses it."""
    run = imucal_as_turntable_run(tmp_path)
    code, text = solve(run, capsys, "--method", "mle")
    assert code == EXIT_ABORTED
    assert "falling back to maximum likelihood" in text  # the fallback says so on the console
    assert "failed too" in text and ("residuals do not match the noise" in text or "did not converge" in text)
    assert not (run / "calibration.yaml").exists()
    code, text = solve(run, capsys)
    assert code == 0 and "multipos" in (run / "calibration.yaml").read_text()
    # as recorded (gyro in deg/s), the unit is named first
    raw = imucal_as_turntable_run(tmp_path / "degrees", unit_rad=False)
    code, text = solve(raw, capsys)
    assert code == EXIT_ABORTED and "deg/s" in text


def test_a_non_converged_fit_is_never_written(tmp_path, capsys, monkeypatch):
    from benchctl.calib import mle

    rec, _ = simulate_procedure(shortened(PAPER, 10), seed=6)
    run = write(tmp_path, rec)
    real = mle.levenberg_marquardt

    def stalls(*args, **kwargs):
        kwargs["max_iter"] = 1  # one step: the decrement test is not met
        return real(*args, **kwargs)

    monkeypatch.setattr(mle, "levenberg_marquardt", stalls)
    code, text = solve(run, capsys, "--method", "mle")
    assert code == EXIT_ABORTED and "did not converge" in text and "no calibration written" in text
    assert not (run / "calibration.yaml").exists()

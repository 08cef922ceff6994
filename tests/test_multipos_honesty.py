"""A multi-position result never lies: its residuals are judged against the noise of the recording's own poses
(calib.multipos.check_result), and it carries that noise in SI (the ``noise`` section kalibr's export reads)."""

import dataclasses

import numpy as np
import pytest
import yaml

from benchctl.calib.sanity import RESIDUAL_RATIO_MAX, ResultRejected
from benchctl.exporters import export, load_calibration
from benchctl.simulate_plans import simulate_plan
from benchctl.solve import solve_recording

SMALL = dict(n_poses=12, pose_s=2.0, move_s=1.0, rest_s=5.0)


def _with_segment(rec, index, **change):
    segs = [dataclasses.replace(s, **change) if i == index else s for i, s in enumerate(rec.segments)]
    return dataclasses.replace(rec, segments=segs)


def test_residuals_match_the_poses_noise_and_a_pose_not_at_rest_is_refused():
    rec, _ = simulate_plan("multipos", seed=21, units="counts", **SMALL)
    check = solve_recording(rec, "auto").extra["result_check"]
    assert all(0.85 < r < 1.2 for r in check["ratio"]), check  # white noise: residual RMS = noise
    assert 0.5 < check["motion_ratio"]["transport"] < 1.5 and not check["untested"]
    assert str(RESIDUAL_RATIO_MAX) in check["test"]
    poses = [i for i, s in enumerate(rec.segments) if s.kind == "pose"]
    late = _with_segment(rec, poses[3], end=rec.segments[poses[3]].end + 0.3)  # 0.3 s into the next motion
    with pytest.raises(ResultRejected, match=r"residuals do not match the noise the poses show \(gyroscope"):
        solve_recording(late, "multipos")


def test_a_rotation_that_is_not_what_its_feedback_says_is_refused():
    """A vertical table whose angle feedback slips 2 deg during one of its 20 turns: the rotation residuals
    exceed the integrated gyro noise and nothing is written. The clean recording passes."""
    rec, _ = simulate_plan("vertical-table", seed=5)
    check = solve_recording(rec, "auto").extra["result_check"]
    assert check["motion_ratio"]["rotation"] < 2.0
    spin = [s for s in rec.segments if s.kind == "spin"][7]
    table = rec.table.copy()
    table[table[:, 0] > 0.5 * (spin.start + spin.end), 1] += np.radians(2.0)
    with pytest.raises(ResultRejected, match="rotation residuals disagree with the gyro noise"):
        solve_recording(dataclasses.replace(rec, table=table), "auto")


def test_ferraris_rotations_have_no_redundancy_and_say_so():
    rec, _ = simulate_plan("ferraris", seed=4)
    check = solve_recording(rec, "auto").extra["result_check"]
    assert check["untested"] == ["rotation: no redundancy (the fit matches it exactly)"]
    assert all(r < 1.2 for r in check["ratio"])


def test_noise_section_in_si_from_the_poses_and_kalibr_export(tmp_path):
    """Raw counts (400 per m/s^2, 6000 per rad/s): the noise section is the simulator's white noise in SI
    (sigma / sqrt(fs)), which kalibr's YAML then carries; a gyro the plan does not calibrate gets no figures."""
    sigma_f, sigma_w, fs = 1e-2, 1e-3, 100.0
    rec, _ = simulate_plan("multipos", seed=22, units="counts", sigma_f=sigma_f, sigma_w=sigma_w, **SMALL)
    cal = solve_recording(rec, "auto")
    assert "static intervals (stop, pose)" in cal.noise["source"]
    acc, gyr = (np.array(cal.noise[t]["white_density"]) for t in ("accelerometer", "gyroscope"))
    assert np.allclose(acc, sigma_f / np.sqrt(fs), rtol=0.1) and np.allclose(gyr, sigma_w / np.sqrt(fs), rtol=0.1)
    path = cal.write(tmp_path / "calibration.yaml")
    text, _ = export(load_calibration(path), "kalibr", rate_hz=fs)
    k = yaml.safe_load(text)
    assert k["accelerometer_noise_density"] == pytest.approx(acc.max())
    assert k["gyroscope_noise_density"] == pytest.approx(gyr.max())
    assert k["gyroscope_random_walk"] >= 0 and k["update_rate"] == fs

    blind, _ = simulate_plan("vertical-table", seed=5, table_feedback=False)
    cal = solve_recording(blind, "multipos")
    assert "gyroscope" not in cal.noise and "accelerometer" in cal.noise
    path = cal.write(tmp_path / "blind.yaml")
    with pytest.raises(Exception, match="noise.gyroscope.white_density: not in the calibration"):
        export(load_calibration(path), "kalibr", rate_hz=fs)

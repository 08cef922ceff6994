"""The static-interval detector: poses and rotations of hand-made multi-position data, thresholds from the rest."""

from __future__ import annotations

import numpy as np
import pytest
from multipos_data import multi_position  # same directory (pytest puts it on sys.path)

from benchctl.segmentation import SegmentationError, detect_segments


def _check_poses_inside(detection, static, window_s=1.0, min_cover=0.7):
    poses = detection.poses
    assert len(poses) == len(static)
    for pose, (a, b) in zip(poses, static):
        assert a - 1e-9 <= pose.start and pose.end <= b + 1e-9  # never a moving sample in a pose
        assert (pose.end - pose.start) >= min_cover * (b - a) - window_s  # most of the hold, less the window
    rotations = detection.rotations
    assert len(rotations) == len(static) - 1
    for rot, prev, nxt in zip(rotations, poses, poses[1:]):
        assert rot.start == prev.end and rot.end == nxt.start and rot.angle is None and rot.axis is None


def test_poses_and_rotations_of_a_multi_position_recording():
    t, f, w, static = multi_position()
    detection = detect_segments(t, f, w)
    _check_poses_inside(detection, static)
    assert detection.rest.start == 0.0 and 9.0 <= detection.rest.end <= 10.0  # found, not given
    assert np.allclose(detection.rest.accel_std, 0.01, rtol=0.1)
    assert [s.kind for s in detection.segments[:3]] == ["pose", "rotation", "pose"]


def test_any_units_same_segments():
    """The thresholds are relative to the rest's own noise: raw counts with an offset segment alike."""
    t, f, w, static = multi_position(seed=3)
    si = detect_segments(t, f, w)
    counts = detect_segments(t, 32768 + 380.0 * f, 32768 + 6258.0 * w)
    assert counts.segments == si.segments


def test_a_steady_turn_about_gravity_is_not_a_pose():
    """Turning about the vertical leaves the accelerometer as it was; the gyro's mean square sees the turn."""
    t, f, w, static = multi_position(seed=1, n_poses=3, spin_about_gravity=True, move_s=3.0)
    detection = detect_segments(t, f, w)
    _check_poses_inside(detection, static)


def test_given_rest_and_the_threshold_sweep():
    t, f, w, static = multi_position(seed=2, n_poses=14)
    detection = detect_segments(t, f, w, rest_s=8.0, sweep=True)
    assert detection.rest.given and detection.rest.end == pytest.approx(8.0, abs=0.011)
    assert set(detection.swept) == set(range(2, 11)) and detection.threshold in detection.swept
    assert detection.swept[detection.threshold] == min(v for v in detection.swept.values() if v is not None)
    assert detection.swept[detection.threshold] < 0.01  # m/s^2: the poses fit |f| = g to the noise's level
    _check_poses_inside(detection, static)


def test_no_rotation_across_a_gap_in_time():
    t, f, w, static = multi_position(seed=4, n_poses=3)
    cut = (t > static[2][1] + 0.5) & (t < static[3][0] - 0.5)  # samples lost in the middle of a motion
    detection = detect_segments(t[~cut], f[~cut], w[~cut])
    assert len(detection.poses) == 4
    kinds = [s.kind for s in detection.segments]
    assert kinds == ["pose", "rotation", "pose", "rotation", "pose", "pose"]


def test_refusals_say_why():
    t, f, w, _ = multi_position(seed=5, n_poses=2, rest_s=0.5)
    with pytest.raises(SegmentationError, match=r"does not start with a rest of at least 2.02 s .*--rest SECONDS"):
        detect_segments(t, f, w)
    with pytest.raises(SegmentationError, match="an initial rest of 0.001 s holds 1 samples"):
        detect_segments(t, f, w, rest_s=0.001)
    with pytest.raises(SegmentationError, match="threshold must be > 1"):
        detect_segments(t, f, w, threshold=0.5)
    with pytest.raises(SegmentationError, match=r"150 samples are too few: the detector needs an initial rest of at "
                                                r"least two windows \(202 samples, 2.02 s\)"):
        detect_segments(t[:150], f[:150], w[:150])
    t, f, w, _ = multi_position(seed=5, n_poses=3)
    drifting = f + np.sin(t / 3.0)[:, None]  # a slow sway from the start: not a rest
    with pytest.raises(SegmentationError, match=r"initial rest \(0-5 s\) is not still: its accelerometer changes"):
        detect_segments(t, drifting, w, rest_s=5.0)
    with pytest.raises(SegmentationError, match="no threshold in 2-10 gives 12 poses"):
        detect_segments(t, f, w, sweep=True)


# ------------------------------------------------------------------------------------------ benchctl segment RUN
def test_segment_command_writes_the_poses_into_run_yaml(tmp_path, capsys):
    import yaml

    from benchctl.cli import main
    from benchctl.recording import read_recording, write_recording

    t, f, w, static = multi_position(seed=9, n_poses=4)
    run = write_recording(tmp_path / "run", {"sample_rate_hz": 100.0}, t, f, w, [])
    path = run / "run.yaml"
    meta = yaml.safe_load(path.read_text())
    del meta["segments"]  # another bench's recording that has no segments at all
    path.write_text(yaml.safe_dump(meta))

    assert main(["segment", str(run), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "found 5 poses and 4 rotations" in out and "dry run: nothing written" in out
    assert "segments" not in yaml.safe_load(path.read_text())

    assert main(["segment", str(run)]) == 0
    out = capsys.readouterr().out
    assert f"wrote 9 segments into {path}" in out and "initial rest 0.00-" in out
    assert out.count(" pose ") == 5 and out.count(" rotation ") == 4
    rec = read_recording(run)
    assert [s.kind for s in rec.segments] == ["pose", "rotation"] * 4 + ["pose"]
    assert rec.meta["segmentation"]["threshold"] == 5.0 and rec.meta["segmentation"]["poses"] == 5
    assert rec.t.size == t.size  # the samples untouched

    assert main(["segment", str(run)]) == 2
    assert "already has 9 segments; --replace to replace them" in capsys.readouterr().err
    assert main(["segment", str(run), "--replace", "--sweep"]) == 2  # 5 poses are too few for the sweep
    assert "no threshold in 2-10 gives 12 poses; give --threshold" in capsys.readouterr().err
    assert main(["segment", str(run), "--replace", "--threshold", "8"]) == 0
    assert read_recording(run).meta["segmentation"]["threshold"] == 8.0

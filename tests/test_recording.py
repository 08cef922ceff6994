"""benchctl-recording/1: round trip, the writer's guarantees, and one test per malformed case."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from benchctl.recording import (FORMAT, Recording, RecordingError, RecordingWriter, Segment, Site,
                                read_recording, write_recording)

SEGMENTS = [Segment(1, "stop", 0.5, 3.0), Segment(1, "spin", 4.0, 7.0, 2.0), Segment(2, "stop", 10.0, 12.0),
            Segment(2, "spin", 13.0, 15.5, -2.0)]


def _signals(n=1600, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 100.0
    accel = np.array([0.3, -0.2, 9.81]) + rng.standard_normal((n, 3)) * 1e-3
    gyro = rng.standard_normal((n, 3)) * 1e-3
    return t, accel, gyro


@pytest.fixture
def run(tmp_path):
    t, accel, gyro = _signals()
    meta = {"sample_rate_hz": 100.0, "site": {"gravity": 9.8156, "latitude_deg": 55.7, "shaft_azimuth_deg": 10.0,
                                              "earth_rate": True}, "imu": {"serial": "SIM-0001"}}
    extra = {"temp": 25.0 + 0.01 * np.arange(t.size), "counter": np.arange(t.size) % 65536}
    return write_recording(tmp_path / "run", meta, t, accel, gyro, SEGMENTS, extra)


def _edit_yaml(run, fn):
    path = run / "run.yaml"
    data = yaml.safe_load(path.read_text())
    fn(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _edit_csv_line(run, lineno, new_line):
    path = run / "imu.csv"
    lines = path.read_text().splitlines(keepends=True)
    lines[lineno - 1] = new_line + "\n"
    path.write_text("".join(lines))
    return path


# ------------------------------------------------------------------------------------------ round trip
def test_round_trip_is_bit_identical_including_awkward_floats(tmp_path):
    rng = np.random.default_rng(7)
    n = 500
    t = np.cumsum(rng.uniform(1e-3, 2e-2, n)) + 1e6 / 3  # large offset: needs all 17 digits
    accel = rng.standard_normal((n, 3)) * np.array([1e-300, 1.0, 1e300])
    gyro = rng.standard_normal((n, 3)) / 3.0
    gyro[0] = [5e-324, -0.0, 2.0**-1074 * 3]  # subnormals and a negative zero
    segs = [Segment(1, "stop", float(t[10]), float(t[100])), Segment(1, "spin", float(t[200]), float(t[400]), 0.1 + 0.2)]
    extra = {"temp": rng.uniform(20, 30, n), "counter": np.arange(n, dtype=np.int64), "status": np.zeros(n, int)}
    write_recording(tmp_path / "r", {"sample_rate_hz": 100.0 / 3}, t, accel, gyro, segs, extra)

    rec = read_recording(tmp_path / "r")
    assert rec.t.tobytes() == t.tobytes()
    assert rec.accel.tobytes() == accel.tobytes()
    assert rec.gyro.tobytes() == gyro.tobytes()
    assert np.signbit(rec.gyro[0, 1])
    assert rec.extra["temp"].tobytes() == extra["temp"].tobytes()
    assert rec.extra["counter"].dtype == np.int64 and np.array_equal(rec.extra["counter"], extra["counter"])
    assert np.array_equal(rec.extra["status"], extra["status"])
    assert rec.segments == segs
    assert rec.segments[1].rate == 0.1 + 0.2
    assert rec.sample_rate_hz == 100.0 / 3


def test_reader_loads_meta_site_and_sample_windows(run):
    rec = read_recording(run / "run.yaml")  # the run.yaml path works as well as the directory
    assert isinstance(rec, Recording) and rec.path == run
    assert rec.meta["format"] == FORMAT and rec.meta["imu"] == {"serial": "SIM-0001"}
    assert rec.site == Site(gravity=9.8156, latitude_deg=55.7, shaft_azimuth_deg=10.0, earth_rate=True)
    sl = rec.segment_samples(SEGMENTS[1])
    assert rec.t[sl][0] == 4.0 and rec.t[sl][-1] == 7.0 and sl.stop - sl.start == 301
    m2 = rec.mounting_samples(2)
    assert rec.t[m2][0] == 10.0 and rec.t[m2][-1] == 15.5
    assert rec.mountings == [1, 2]
    with pytest.raises(KeyError, match="no segments of mounting 3"):
        rec.mounting_samples(3)


def test_missing_optional_keys_and_unknown_extras_are_accepted(run):
    _edit_yaml(run, lambda d: (d.pop("site"), d.pop("imu"), d.pop("created"), d.update(future_key={"a": 1}),
                               d["segments"][0].update(note="operator sneezed")))
    path = run / "imu.csv"
    lines = path.read_text().splitlines()
    lines[0] += ",label"
    lines[1:] = [line + f",row{i}" for i, line in enumerate(lines[1:])]
    path.write_text("\n".join(lines) + "\n")
    rec = read_recording(run)
    assert rec.site == Site(gravity=9.81, latitude_deg=None, shaft_azimuth_deg=None, earth_rate=False)
    assert rec.meta["future_key"] == {"a": 1}
    assert rec.extra["label"][3] == "row3"  # an unknown non-numeric column is kept as text
    assert rec.accel.shape == (1600, 3) and rec.extra["counter"][5] == 5


# ------------------------------------------------------------------------------------------ writer
def test_writer_flushes_while_open_and_replaces_run_yaml_atomically(tmp_path):
    t, accel, gyro = _signals(400)
    w = RecordingWriter(tmp_path / "live", {"sample_rate_hz": 100.0, "operator": "ann"}, extra_columns=("temp",))
    w.append_imu(t[:200], accel[:200], gyro[:200], temp=np.full(200, 24.5))
    w.append_imu(t[200], accel[200], gyro[200])  # a single sample; temp missing -> nan
    w.append_table([0.0, 0.5], [0.0, 0.25], [0.0, 0.5])
    w.add_segment(Segment(1, "stop", 0.1, 1.5))
    w.update_meta(imu={"serial": "X1"})
    w.journal("step_end", step=0, samples=np.int64(201))
    # Everything is on disk before close: a crash now loses nothing written.
    rec = read_recording(tmp_path / "live")
    assert rec.t.size == 201 and np.isnan(rec.extra["temp"][200]) and rec.extra["temp"][0] == 24.5
    assert rec.segments == [Segment(1, "stop", 0.1, 1.5)] and rec.meta["imu"] == {"serial": "X1"}
    assert rec.table.tolist() == [[0.0, 0.0, 0.0], [0.5, 0.25, 0.5]]
    entry = json.loads((tmp_path / "live" / "journal.jsonl").read_text().splitlines()[-1])
    assert entry["event"] == "step_end" and entry["samples"] == 201 and entry["wall"].endswith("Z")
    assert not (tmp_path / "live" / "run.yaml.tmp").exists()
    w.close()
    w.close()


def test_writer_refuses_what_the_reader_would_refuse(tmp_path):
    t, accel, gyro = _signals(10)
    with RecordingWriter(tmp_path / "w", {"sample_rate_hz": 100.0}) as w:
        w.append_imu(t[:5], accel[:5], gyro[:5])
        with pytest.raises(ValueError, match="increase strictly"):
            w.append_imu(t[4:], accel[4:], gyro[4:])
        with pytest.raises(ValueError, match="finite"):
            w.append_imu(t[5], [np.nan, 0, 0], gyro[5])
        with pytest.raises(ValueError, match="needs its commanded rate"):
            w.add_segment(Segment(1, "spin", 0.0, 0.02))
        w.add_segment(Segment(1, "stop", 0.0, 0.02))
        with pytest.raises(ValueError, match="overlaps"):
            w.add_segment(Segment(1, "stop", 0.01, 0.03))
        with pytest.raises(ValueError, match="unknown extra column"):
            w.append_imu(t[6], accel[6], gyro[6], temp=1.0)
    with pytest.raises(FileExistsError):
        RecordingWriter(tmp_path / "w", {"sample_rate_hz": 100.0})
    with pytest.raises(ValueError, match="sample_rate_hz"):
        RecordingWriter(tmp_path / "w2", {})


def test_reopen_drops_a_line_cut_by_a_crash_and_continues(tmp_path):
    t, accel, gyro = _signals(100)
    w = RecordingWriter(tmp_path / "c", {"sample_rate_hz": 100.0})
    w.append_imu(t[:50], accel[:50], gyro[:50])
    w.add_segment(Segment(1, "stop", 0.0, 0.4))
    w.close()
    with open(tmp_path / "c" / "imu.csv", "a") as fh:
        fh.write("0.5,9.8,0.1")  # a row half written when the power went
    w = RecordingWriter.reopen(tmp_path / "c")
    assert w.last_t == t[49] and w.segments == [Segment(1, "stop", 0.0, 0.4)]
    w.append_imu(t[50:], accel[50:], gyro[50:])
    w.add_segment(Segment(2, "stop", 0.6, 0.9))
    w.close()
    rec = read_recording(tmp_path / "c")
    assert rec.t.tobytes() == t.tobytes() and len(rec.segments) == 2


# ------------------------------------------------------------------------------------------ malformed
def test_missing_column(run):
    path = _edit_csv_line(run, 1, "t,ax,ay,az,gx,gy")
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:1: missing column 'gz' (column 7); expected the columns "
                              "t, ax, ay, az, gx, gy, gz first, in this order")


def test_misordered_columns(run):
    path = _edit_csv_line(run, 1, "t,ay,ax,az,gx,gy,gz,temp,counter")
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:1, column 2: misordered column: expected 'ax', got 'ay' "
                              "(required columns: t, ax, ay, az, gx, gy, gz, in this order)")


def test_unknown_column_in_a_required_place(run):
    path = _edit_csv_line(run, 1, "time,ax,ay,az,gx,gy,gz,temp,counter")
    with pytest.raises(RecordingError, match=r"imu.csv:1, column 1: missing column: expected 't', got 'time'"):
        read_recording(run)
    assert path.exists()


def test_non_number(run):
    path = _edit_csv_line(run, 7, "0.05,9.81,abc,0.1,0.0,0.0,0.0,25.0,5")
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == f"{path}:7, column 3 (ay): expected a number, got 'abc'"


def test_nan(run):
    path = _edit_csv_line(run, 12, "0.1,0.3,-0.2,9.81,nan,0.0,0.0,25.0,10")
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == f"{path}:12, column 5 (gx): expected a finite number, got nan"


def test_wrong_number_of_values(run):
    path = _edit_csv_line(run, 20, "0.18,0.3,-0.2,9.81,0.0,0.0")
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:20: expected 9 comma-separated values (as in the header: "
                              "t, ax, ay, az, gx, gy, gz, temp, counter), got 6")


def test_time_not_increasing(run):
    path = _edit_csv_line(run, 31, "0.28,0.3,-0.2,9.81,0.0,0.0,0.0,25.0,29")  # row 31 holds t = 0.29
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:31, column 1 (t): t = 0.28 s is not after the previous sample's "
                              "t = 0.28 s; expected t strictly increasing (the IMU's sample clock)")


def test_segment_after_the_data(run):
    path = _edit_yaml(run, lambda d: d["segments"][3].update(end=16.5))
    line = path.read_text().splitlines().index("  end: 16.5") + 1
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:{line}: segments[3].end: end = 16.5 s is after the last sample "
                              "(t = 15.99 s in imu.csv); expected segments within the data")


def test_segment_before_the_data(tmp_path):
    t, accel, gyro = _signals(300)
    run = write_recording(tmp_path / "r", {"sample_rate_hz": 100.0}, t + 1.0, accel, gyro,
                          [Segment(1, "stop", 1.5, 2.0)])
    path = _edit_yaml(run, lambda d: d["segments"][0].update(start=0.5))
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value).endswith("segments[0].start: start = 0.5 s is before the first sample (t = 1.0 s in "
                                   "imu.csv); expected segments within the data")
    assert str(exc.value).startswith(f"{path}:")


def test_overlapping_segments(run):
    path = _edit_yaml(run, lambda d: d["segments"][2].update(start=6.0))
    line = path.read_text().splitlines().index("  start: 6.0") + 1
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:{line}: segments[2].start: segment starting at 6.0 s overlaps segments[1] "
                              "(4.0 to 7.0 s); expected disjoint segments")


def test_segment_end_before_start(run):
    path = _edit_yaml(run, lambda d: d["segments"][0].update(end=0.2))
    with pytest.raises(RecordingError, match=r"run.yaml:\d+: segments\[0\].end: end = 0.2 s is not after "
                                             r"start = 0.5 s; expected end > start"):
        read_recording(run)
    assert path.exists()


def test_unknown_format(run):
    path = _edit_yaml(run, lambda d: d.update(format="benchctl-recording/2"))
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == (f"{path}:1: format: unknown format 'benchctl-recording/2'; "
                              "expected 'benchctl-recording/1'")


def test_spin_without_rate(run):
    path = _edit_yaml(run, lambda d: d["segments"][1].pop("rate"))
    lines = path.read_text().splitlines()
    line = [i for i, s in enumerate(lines, 1) if s == "- mounting: 1"][1]
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == f"{path}:{line}: segments[1]: a spin needs 'rate' (the commanded table rate, rad/s)"


@pytest.mark.parametrize("key, message", [
    ("format", "missing required key 'format' (expected 'benchctl-recording/1')"),
    ("sample_rate_hz", "missing required key 'sample_rate_hz' (a number)"),
    ("segments", "missing required key 'segments' (a list of {mounting, kind, start, end[, rate]})"),
])
def test_missing_required_key(run, key, message):
    path = _edit_yaml(run, lambda d: d.pop(key))
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value) == f"{path}:1: {message}"


def test_segment_missing_key_and_bad_kind(run):
    path = _edit_yaml(run, lambda d: d["segments"][2].pop("mounting"))
    with pytest.raises(RecordingError, match=r"segments\[2\]: missing required key 'mounting'"):
        read_recording(run)
    _edit_yaml(run, lambda d: d["segments"][2].update(mounting=2, kind="spinning"))
    with pytest.raises(RecordingError, match=r"segments\[2\].kind: unknown kind 'spinning'; expected stop, spin, "
                                             r"pose or rotation"):
        read_recording(run)
    assert path.exists()


def test_bad_sample_rate_and_site(run):
    _edit_yaml(run, lambda d: d.update(sample_rate_hz="fast"))
    with pytest.raises(RecordingError, match=r"run.yaml:\d+: sample_rate_hz: expected a finite number, got 'fast'"):
        read_recording(run)
    _edit_yaml(run, lambda d: (d.update(sample_rate_hz=100.0), d["site"].pop("latitude_deg")))
    with pytest.raises(RecordingError, match="site: earth_rate is true but 'latitude_deg' is missing"):
        read_recording(run)


def test_yaml_syntax_error_and_missing_files(run, tmp_path):
    (run / "run.yaml").write_text("format: benchctl-recording/1\nsegments: [{mounting: 1\n")
    with pytest.raises(RecordingError, match=r"run.yaml:3:1: not valid YAML"):
        read_recording(run)
    with pytest.raises(RecordingError, match="no such file; expected a benchctl-recording/1 run directory"):
        read_recording(tmp_path / "nowhere")


def test_one_writer_per_run_directory(tmp_path):
    import os

    first = RecordingWriter(tmp_path / "run", {"sample_rate_hz": 100.0})
    with pytest.raises(RecordingError) as exc:
        RecordingWriter.reopen(tmp_path / "run")
    assert str(exc.value) == (f"{tmp_path / 'run'}: is being written by another process (pid {os.getpid()}); "
                              "wait for it to end or stop it first")
    first.close()
    RecordingWriter.reopen(tmp_path / "run").close()  # free again once the first writer is closed


# ------------------------------------------------------------------ pose/rotation segments, vertical shaft (DESIGN 8)
ANY_BENCH = [Segment(None, "pose", 0.5, 3.0), Segment(None, "rotation", 3.0, 4.5, angle=2 * np.pi, axis=(0, 0, 1)),
             Segment(3, "pose", 4.5, 6.0), Segment(3, "rotation", 6.0, 7.0), Segment(None, "pose", 7.0, 9.0),
             Segment(4, "stop", 10.0, 12.0), Segment(4, "spin", 13.0, 15.5, -2.0)]


def test_pose_and_rotation_segments_and_vertical_shaft_round_trip(tmp_path):
    t, accel, gyro = _signals()
    meta = {"sample_rate_hz": 100.0, "site": {"gravity": 9.81744, "shaft": "vertical"}}
    run = write_recording(tmp_path / "run", meta, t, accel, gyro, ANY_BENCH)
    text = (run / "run.yaml").read_text()
    assert "- {kind: pose, start: 0.5, end: 3.0}" in text  # one per line; no mounting when it has none
    assert "- {kind: rotation, start: 3.0, end: 4.5, angle: 6.283185307179586, axis: [0.0, 0.0, 1.0]}" in text
    rec = read_recording(run)
    assert rec.segments == ANY_BENCH
    assert rec.site == Site(gravity=9.81744, shaft="vertical")
    assert rec.mountings == [3, 4]  # poses and rotations without a mounting are not a mounting
    assert read_recording(write_recording(tmp_path / "old", {"sample_rate_hz": 100.0}, t, accel, gyro,
                                          SEGMENTS)).site.shaft == "horizontal"


def test_rotation_axis_by_name_or_vector_and_angle_optional(tmp_path):
    t, accel, gyro = _signals()
    run = write_recording(tmp_path / "run", {"sample_rate_hz": 100.0}, t, accel, gyro, [])
    _edit_yaml(run, lambda d: d.update(segments=[
        {"kind": "pose", "start": 0.5, "end": 2.0}, {"kind": "rotation", "start": 2.0, "end": 3.0, "axis": "-y",
                                                     "angle": -1.5},
        {"kind": "pose", "start": 3.0, "end": 4.0}, {"kind": "rotation", "start": 4.0, "end": 5.0, "axis": [3, 0, 4]},
        {"kind": "pose", "start": 5.0, "end": 6.0, "angle": 7.0}]))  # angle on a pose: an extra key, ignored
    rec = read_recording(run)
    assert rec.segments[1] == Segment(None, "rotation", 2.0, 3.0, angle=-1.5, axis=(0.0, -1.0, 0.0))
    assert rec.segments[3].axis == (0.6, 0.0, 0.8) and rec.segments[3].angle is None
    assert rec.segments[4].angle is None


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["segments"][3].update(kind="wiggle"),
     "segments[3].kind: unknown kind 'wiggle'; expected stop, spin, pose or rotation"),
    (lambda d: d["segments"][1].update(axis="up"),
     "segments[1].axis: expected one of +x, -x, +y, -y, +z, -z or a 3-vector, got 'up'"),
    (lambda d: d["segments"][1].update(axis=[0, 0, 0]),
     "segments[1].axis: expected one of +x, -x, +y, -y, +z, -z or a non-zero 3-vector [x, y, z] in the IMU frame, "
     "got [0, 0, 0]"),
    (lambda d: d["segments"][1].update(angle="360 deg"), "segments[1].angle: expected a finite number, got '360 deg'"),
    (lambda d: d["segments"][2].update(mounting="a"), "segments[2].mounting: expected an integer mounting number"),
    (lambda d: d["segments"][5].pop("mounting"), "segments[5]: missing required key 'mounting'"),
    (lambda d: d["segments"][0].pop("end"), "segments[0]: missing required key 'end'"),
    (lambda d: d["site"].update(shaft="tilted"), "site.shaft: expected 'horizontal' or 'vertical', got 'tilted'"),
])
def test_any_bench_segments_refused_with_their_place(tmp_path, edit, message):
    t, accel, gyro = _signals()
    run = write_recording(tmp_path / "run", {"sample_rate_hz": 100.0, "site": {"shaft": "vertical"}}, t, accel,
                          gyro, ANY_BENCH)
    path = _edit_yaml(run, edit)
    with pytest.raises(RecordingError) as exc:
        read_recording(run)
    assert str(exc.value).startswith(f"{path}:")
    assert message in str(exc.value)


def test_writer_refuses_any_bench_segments_the_reader_would_refuse(tmp_path):
    with RecordingWriter(tmp_path / "run", {"sample_rate_hz": 100.0}) as writer:
        with pytest.raises(ValueError, match="unknown segment kind 'wiggle'"):
            writer.add_segment(Segment(None, "wiggle", 0.0, 1.0))
        with pytest.raises(ValueError, match="a stop segment needs its integer mounting number"):
            writer.add_segment(Segment(None, "stop", 0.0, 1.0))
        with pytest.raises(ValueError, match="only a rotation has an angle or axis, not a pose"):
            writer.add_segment(Segment(None, "pose", 0.0, 1.0, angle=1.0))
        with pytest.raises(ValueError, match="non-zero 3-vector"):
            Segment(None, "rotation", 0.0, 1.0, axis=(0, 0, 0))
        writer.replace_segments(ANY_BENCH[:3])
        with pytest.raises(ValueError, match="overlaps"):
            writer.replace_segments([ANY_BENCH[0], Segment(None, "rotation", 2.0, 4.0)])
        assert writer.segments == ANY_BENCH[:3]  # a refused replacement leaves the segments as they were
    reopened = RecordingWriter.reopen(tmp_path / "run")
    assert reopened.segments == ANY_BENCH[:3]
    reopened.close()

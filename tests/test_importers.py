"""Importers: the peers' public data (tests/data/peers) import cleanly; any logger's CSV and ROS bags; bad input
gets a located error and exit 2, never a traceback."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from multipos_data import multi_position  # same directory (pytest puts it on sys.path)

from benchctl.cli import main
from benchctl.errors import InputError
from benchctl.importers.generic_csv import read_csv_samples
from benchctl.importers.imu_tk import read_imu_tk
from benchctl.importers.imucal import read_imucal
from benchctl.recording import read_recording
from benchctl.segmentation import accel_fit_rms

PEERS = Path(__file__).parent / "data" / "peers"
SESSION, SECTIONS = PEERS / "example_ferraris_session.csv", PEERS / "example_ferraris_session_list.json"
ACC, GYRO = PEERS / "xsens_acc.mat", PEERS / "xsens_gyro.mat"


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, out, err


# ------------------------------------------------------------------------------------------- imucal
def test_imucal_example_session_imports_with_its_sections_and_the_detected_poses(tmp_path, capsys):
    code, out, err = _cli(capsys, "import", "imucal", str(SESSION), "--sections", str(SECTIONS), "--rate", "102.4",
                          "--detect", "--out", str(tmp_path / "run"))
    assert code == 0, err
    assert "units: accelerometer m/s^2, gyroscope rad/s" in out and "deg/s -> rad/s (x pi/180)" in out
    rec = read_recording(tmp_path / "run")
    assert rec.t.size == 10376 and rec.sample_rate_hz == 102.4 and rec.t[1] == 1 / 102.4
    raw = np.loadtxt(SESSION, delimiter=",", skiprows=1)
    assert np.array_equal(rec.accel, raw[:, 4:7]) and np.allclose(rec.gyro, np.radians(raw[:, 1:4]), rtol=1e-15)
    assert rec.meta["units"] == {"time": "s", "accelerometer": "m/s^2", "gyroscope": "rad/s"}
    sections = rec.meta["import"]["sections"]
    assert list(sections) == ["x_p", "x_a", "y_p", "y_a", "z_p", "z_a", "x_rot", "y_rot", "z_rot"]
    for name, (axis, sign) in {"x_p": (0, 1), "x_a": (0, -1), "y_p": (1, 1), "y_a": (1, -1), "z_p": (2, 1),
                               "z_a": (2, -1)}.items():
        seg = rec.segments[sections[name]["segment"]]
        assert seg.kind == "pose"  # exactly the listed samples
        assert (seg.start, seg.end) == (sections[name]["start_sample"] / 102.4, (sections[name]["end_sample"] - 1) / 102.4)
        assert sign * rec.accel[rec.segment_samples(seg), axis].mean() > 9.0
    for name, axis in (("x_rot", 0), ("y_rot", 1), ("z_rot", 2)):
        seg = rec.segments[sections[name]["segment"]]
        assert seg.kind == "rotation" and seg.angle == -2 * math.pi and seg.axis == tuple(float(i == axis) for i in range(3))
        # widened from the pose before to the pose after: it holds the listed turn
        assert seg.start < sections[name]["start_sample"] / 102.4 and seg.end > (sections[name]["end_sample"] - 1) / 102.4
        before, after = rec.segments[sections[name]["segment"] - 1], rec.segments[sections[name]["segment"] + 1]
        assert before.kind == after.kind == "pose" and before.end == seg.start and after.start == seg.end
    kinds = [s.kind for s in rec.segments]
    assert kinds.count("pose") == 13 and kinds.count("rotation") == 12  # the chain pose, rotation, pose, ...
    assert all(a != b for a, b in zip(kinds, kinds[1:]))


def test_imucal_sections_only_by_default(tmp_path, capsys):
    code, out, err = _cli(capsys, "import", "imucal", str(SESSION), "--sections", str(SECTIONS), "--rate", "102.4",
                          "--out", str(tmp_path / "run"))
    assert code == 0, err
    assert "segments: 6 poses, 3 rotations (3 with a known angle), from the source" in out
    rec = read_recording(tmp_path / "run")
    assert [s.kind for s in rec.segments] == ["pose"] * 6 + ["rotation"] * 3 and "segmentation" not in rec.meta
    for name, section in rec.meta["import"]["sections"].items():
        seg = rec.segments[section["segment"]]
        assert (seg.start, seg.end) == (section["start_sample"] / 102.4, (section["end_sample"] - 1) / 102.4)
    assert read_imucal(SESSION, SECTIONS, 102.4).segments == rec.segments


def _section_list(tmp_path, edit):
    sections = json.loads(SECTIONS.read_text())
    edit(sections)
    path = tmp_path / "list.json"
    path.write_text(json.dumps(sections))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.update(x_p=s["x_a"], x_a=s["x_p"]),
     "x_p: the accelerometer reads [-9.24, -0.715, 0.24] there, gravity along -x; expected it along +x"),
    (lambda s: s.update(z_rot={"start": 9205, "end": 20000}), "z_rot: end = 20000 is beyond the session's 10376 samples"),
    (lambda s: s.update(w_p={"start": 1, "end": 2}), "unknown section 'w_p'; expected imucal's Ferraris sections"),
    (lambda s: s.update(y_a={"start": 5, "end": 5}), "y_a: expected 0 <= start < end"),
    (lambda s: s.update(y_a={"start": 3200, "end": 4152}), "y_a overlaps y_p"),
    (lambda s: s.update(x_rot=s["y_rot"]), "x_rot: the gyro turns [-2, -355, -3] deg there; expected about -360 deg "
                                           "about x"),
])
def test_imucal_section_list_that_does_not_match(tmp_path, capsys, edit, message):
    path = _section_list(tmp_path, edit)
    code, _, err = _cli(capsys, "import", "imucal", str(SESSION), "--sections", str(path), "--rate", "102.4",
                        "--out", str(tmp_path / "run"))
    assert code == 2 and err.startswith(f"benchctl import imucal: {path}: ") and message in err
    assert not (tmp_path / "run").exists()


def test_imucal_bad_session_and_list_files(tmp_path):
    bad = tmp_path / "session.csv"
    bad.write_text(SESSION.read_text().replace("acc_z", "acc_q", 1))
    with pytest.raises(InputError, match=r"session.csv:1: missing column 'acc_z'; expected imucal's columns gyr_x"):
        read_imucal(bad, SECTIONS, 102.4)
    lines = SESSION.read_text().splitlines()
    lines[100] = lines[100].replace(",", ",x", 1)
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"session.csv:101, column 2 \(gyr_x\): expected a number, got 'x-0.6"):
        read_imucal(bad, SECTIONS, 102.4)
    broken = tmp_path / "list.json"
    broken.write_text('{"x_p": {"start": 1,')
    with pytest.raises(InputError, match=r"list.json:1:\d+: not valid JSON"):
        read_imucal(SESSION, broken, 102.4)
    with pytest.raises(InputError, match=r"--units: expected QUANTITY=UNIT"):
        read_imucal(SESSION, SECTIONS, 102.4, units="deg/s")
    with pytest.raises(InputError, match=r"--units gyro: unknown gyroscope unit 'degrees'; expected one of rad/s"):
        read_imucal(SESSION, SECTIONS, 102.4, units="gyro=degrees")


# ------------------------------------------------------------------------------------------- imu_tk
def test_imu_tk_example_imports_as_raw_counts_with_its_38_poses(tmp_path, capsys):
    code, out, err = _cli(capsys, "import", "imu-tk", str(ACC), str(GYRO), "--rest", "50", "--gravity", "9.81744",
                          "--out", str(tmp_path / "run"))
    assert code == 0, err
    assert "units: accelerometer counts, gyroscope counts" in out and "38 poses, 37 rotations" in out
    rec = read_recording(tmp_path / "run")
    acc = np.loadtxt(ACC)
    assert rec.t.size == 51175 and np.array_equal(rec.t, acc[:, 0]) and np.array_equal(rec.accel, acc[:, 1:])
    assert np.array_equal(rec.gyro, np.loadtxt(GYRO)[:, 1:])
    assert rec.meta["units"]["accelerometer"] == rec.meta["units"]["gyroscope"] == "counts"
    assert rec.site.gravity == 9.81744 and rec.sample_rate_hz == 100.0
    poses = [s for s in rec.segments if s.kind == "pose"]
    assert len(poses) == 38 and poses[0].start == rec.t[0] and poses[0].end > 50.0  # the rest is the first pose
    assert rec.meta["segmentation"]["rest"]["given"] is True
    rest_std = np.array(rec.meta["segmentation"]["rest"]["accel_std"])
    assert max(np.max(rec.accel[rec.segment_samples(p)].std(0) / rest_std) for p in poses) < 2.0  # all static
    means = np.array([rec.accel[rec.segment_samples(p)].mean(0) for p in poses])
    assert accel_fit_rms(means, 9.81744) < 0.0015  # m/s^2: 38 poses of one ellipsoid |S (f' - b)| = g


def test_imu_tk_bad_files(tmp_path):
    short = tmp_path / "gyro.mat"
    short.write_text("\n".join(GYRO.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(InputError, match=r"gyro.mat: 51174 samples but .*xsens_acc.mat has 51175"):
        read_imu_tk(ACC, short)
    lines = GYRO.read_text().splitlines()
    lines[9] = "   9.0000000e-02   3.2786000e+04   3.2429000e+04   3.2499000e+04"
    shifted = tmp_path / "shifted.mat"
    shifted.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"shifted.mat:10: t = 0.09 s but .*xsens_acc.mat:10 has t = 0.119816 s"):
        read_imu_tk(ACC, shifted)
    lines[9] = "   9.0000000e-02   3.2786000e+04   3.2429000e+04"
    shifted.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"shifted.mat:10: expected 4 values \(as in the first line\), got 3"):
        read_imu_tk(ACC, shifted)
    with pytest.raises(InputError, match=r"nowhere.mat: no such file; expected imu_tk's gyroscope samples"):
        read_imu_tk(ACC, tmp_path / "nowhere.mat")


# ------------------------------------------------------------------------------------------- any CSV
def test_any_logger_csv_with_columns_and_units(tmp_path, capsys):
    t, f, w, static = multi_position(seed=7, n_poses=4)
    path = tmp_path / "log.csv"
    temp = 25 + 0.001 * np.arange(t.size)
    body = np.column_stack([np.arange(t.size), t * 1000, w[:, 0] * 180 / np.pi, f[:, 0] / 9.80665,
                            w[:, 1] * 180 / np.pi, f[:, 1] / 9.80665, w[:, 2] * 180 / np.pi, f[:, 2] / 9.80665, temp])
    np.savetxt(path, body, delimiter=";", header="idx;ms;wx;fx;wy;fy;wz;fz;temperature", comments="", fmt="%.17g")
    code, out, err = _cli(capsys, "import", "csv", str(path), "--columns",
                          "ms=t,wx=gx,fx=ax,wy=gy,fy=ay,wz=gz,fz=az,temperature=temp", "--units",
                          "acc=g,gyro=deg/s,t=ms", "--out", str(tmp_path / "run"))
    assert code == 0, err
    assert "g -> m/s^2 (x 9.80665 (standard gravity))" in out and "ms -> s (x 1e-3)" in out
    rec = read_recording(tmp_path / "run")
    assert np.allclose(rec.accel, f, rtol=1e-14, atol=1e-14) and np.allclose(rec.gyro, w, rtol=1e-14, atol=1e-14)
    assert np.allclose(rec.t, t, atol=1e-12) and rec.sample_rate_hz == 100.0
    assert np.array_equal(rec.extra["temp"], temp)
    assert sum(s.kind == "pose" for s in rec.segments) == 5
    # the same file by position (idx skipped), rate given instead of the time column
    data = read_csv_samples(path, rate_hz=100.0, columns="-,-,gx,ax,gy,ay,gz,az", units="acc=g,gyro=deg/s")
    assert np.allclose(data.accel, f, rtol=1e-14, atol=1e-14) and data.t[1] == 0.01


@pytest.mark.parametrize("columns, units, rate, message", [
    ("t,ax,ay,az,gx,gy", None, None, "--columns: no column for gz"),
    ("t,ax,ay,az,gx,gy,wobble", None, None, "--columns: unknown role 'wobble'"),
    ("t,ax,ay,az,gx,gy,gz,temp", None, None, "--columns: 8 roles, but .*log.csv has 7 columns"),
    ("t,ax,ay,az,gx,gx,gz", None, None, "--columns: role 'gx' is given twice"),
    ("time=t,ax,ay,az,gx,gy,gz", None, None, "--columns: 'time=t': .*log.csv has no column 'time' (its header: t, a1, a2, a3, w1, w2, w3)"),
    ("-,ax,ay,az,gx,gy,gz", None, None, "no time column; expected --rate HZ"),
    ("t,ax,ay,az,gx,gy,gz", "acc=furlongs", None, "unknown accelerometer unit 'furlongs'"),
    (None, None, None, "the header does not name the columns ax, ay, az, gx, gy, gz; expected --columns"),
])
def test_any_logger_csv_refusals(tmp_path, columns, units, rate, message):
    path = tmp_path / "log.csv"
    path.write_text("t,a1,a2,a3,w1,w2,w3\n0.0,0,0,9.8,0,0,0\n0.01,0,0,9.8,0,0,0\n")
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_csv_samples(path, rate_hz=rate, columns=columns, units=units)


def test_any_logger_csv_located_errors(tmp_path, capsys):
    path = tmp_path / "log.csv"
    path.write_text("t,ax,ay,az,gx,gy,gz\n0.0,0,0,9.8,0,0,0\n0.01,0,0,9.8,0,0\n")
    code, _, err = _cli(capsys, "import", "csv", str(path), "--out", str(tmp_path / "run"))
    assert code == 2 and f"{path}:3: expected 7 values (as in the header: t, ax, ay, az, gx, gy, gz), got 6" in err
    path.write_text("t,ax,ay,az,gx,gy,gz\n0.0,0,0,9.8,0,0,0\n0.0,0,0,9.8,0,0,0\n")
    code, _, err = _cli(capsys, "import", "csv", str(path), "--out", str(tmp_path / "run"))
    assert code == 2 and f"{path}:3, column 1: t = 0.0 is not after 0.0; expected increasing sample times" in err
    path.write_text("t,ax,ay,az,gx,gy,gz\n" + "".join(f"{i / 100},0,0,{9.8 + math.sin(i / 50)},0,0,0\n" for i in range(900)))
    code, _, err = _cli(capsys, "import", "csv", str(path), "--out", str(tmp_path / "run"))
    assert code == 2 and "finding the static poses: the initial rest (0-8.99 s) is not still: its accelerometer changes smoothly" in err
    assert not (tmp_path / "run" / "imu.csv").exists()


def test_import_refuses_a_directory_that_holds_a_recording(tmp_path, capsys):
    args = ("import", "imucal", str(SESSION), "--sections", str(SECTIONS), "--rate", "102.4",
            "--out", str(tmp_path / "run"))
    assert _cli(capsys, *args)[0] == 0
    code, _, err = _cli(capsys, *args)
    assert code == 2 and "already holds a recording (imu.csv); choose a new --out directory" in err


# ------------------------------------------------------------------------------------------- ROS bags
rosbags = pytest.importorskip("rosbags")


def _imu_messages(typestore, t, f, w, ros1):
    T = typestore.types
    for k in range(t.size):
        ns = 1_700_000_000_000_000_000 + int(round(t[k] * 1e9))
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        header = (T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="imu") if ros1
                  else T["std_msgs/msg/Header"](stamp=stamp, frame_id="imu"))
        vec = T["geometry_msgs/msg/Vector3"]
        yield ns, T["sensor_msgs/msg/Imu"](
            header=header, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.array([-1.0] + [0.0] * 8), angular_velocity=vec(x=w[k, 0], y=w[k, 1], z=w[k, 2]),
            angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(x=f[k, 0], y=f[k, 1], z=f[k, 2]),
            linear_acceleration_covariance=np.zeros(9))


def _write_bag(path, ros1, t, f, w, topic="/imu/data"):
    from rosbags.typesys import Stores, get_typestore

    imu = "sensor_msgs/msg/Imu"
    if ros1:
        from rosbags.rosbag1 import Writer

        typestore, writer = get_typestore(Stores.ROS1_NOETIC), Writer(path)
        serialize = typestore.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        typestore, writer = get_typestore(Stores.ROS2_HUMBLE), Writer(path, version=9)
        serialize = typestore.serialize_cdr
    with writer:
        conn = writer.add_connection(topic, imu, typestore=typestore)
        other = writer.add_connection("/status", "std_msgs/msg/String", typestore=typestore)
        writer.write(other, 1, serialize(typestore.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
        for ns, msg in _imu_messages(typestore, t, f, w, ros1):
            writer.write(conn, ns + 2_000_000, serialize(msg, imu))  # received 2 ms after the stamp


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_rosbag_written_with_rosbags_reads_back(tmp_path, capsys, ros1):
    t, f, w, static = multi_position(seed=8, n_poses=3, rest_s=4.0, hold_s=3.0)
    bag = tmp_path / ("imu.bag" if ros1 else "imu_bag")
    _write_bag(bag, ros1, t, f, w)
    code, out, err = _cli(capsys, "import", "rosbag", str(bag), "--topic", "/imu/data", "--out", str(tmp_path / "run"))
    assert code == 0, err
    rec = read_recording(tmp_path / "run")
    assert np.array_equal(rec.accel, f) and np.array_equal(rec.gyro, w)  # float64 in the bag, bit for bit
    assert np.allclose(rec.t, t - t[0], atol=1e-9) and rec.sample_rate_hz == 100.0
    assert rec.meta["import"]["time_origin_ns"] == 1_700_000_000_000_000_000
    assert rec.meta["import"]["source"] == f"rosbag (ROS {1 if ros1 else 2})"
    assert sum(s.kind == "pose" for s in rec.segments) == 4
    code, _, err = _cli(capsys, "import", "rosbag", str(bag), "--topic", "/imu", "--out", str(tmp_path / "r2"))
    assert code == 2 and "no topic '/imu'; the bag has /imu/data (sensor_msgs/msg/Imu), /status" in err
    code, _, err = _cli(capsys, "import", "rosbag", str(bag), "--topic", "/status", "--out", str(tmp_path / "r2"))
    assert code == 2 and "topic '/status' carries std_msgs/msg/String; expected sensor_msgs/msg/Imu" in err


def test_rosbag_not_a_bag(tmp_path, capsys):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    code, _, err = _cli(capsys, "import", "rosbag", str(junk), "--topic", "/imu/data", "--out", str(tmp_path / "r"))
    assert code == 2 and str(junk) in err and "bag" in err.split(":", 2)[-1]

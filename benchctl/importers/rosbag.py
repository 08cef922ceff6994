"""``sensor_msgs/Imu`` messages of one topic from a ROS 1 bag (``.bag``) or a ROS 2 bag (directory, sqlite3 or
mcap), read with the pure-Python ``rosbags`` library (extra ``rosbag``: ``pip install 'benchctl[rosbag]'``).

sensor_msgs/Imu is SI already (linear_acceleration m/s^2, angular_velocity rad/s). The time is the message
header's stamp (the sensor's clock; ``--time receive`` takes the bag's receive time instead), counted from the
first message (run.yaml keeps that origin in ns). Segments come from the static-interval detector.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.errors import InputError
from benchctl.importers import ImportedData

IMU_TYPE = "sensor_msgs/msg/Imu"
TIME_SOURCES = ("header", "receive")


def _reader(path: Path):
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("benchctl import rosbag needs the rosbags library: pip install 'benchctl[rosbag]'") from None
    if not path.exists():
        raise InputError(f"{path}: no such file or directory; expected a ROS 1 bag (.bag) or a ROS 2 bag directory")
    if path.is_file() and path.suffix in (".db3", ".mcap"):
        path = path.parent  # a ROS 2 bag is its directory (metadata.yaml beside the storage file)
    try:
        # ROS 2 bags recorded without their type definitions are read with the standard message types
        return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)), AnyReaderError
    except AnyReaderError as exc:
        raise InputError(f"{path}: not a readable ROS 1 or ROS 2 bag: {exc}") from None


def read_rosbag(path: str | Path, topic: str, *, time_source: str = "header") -> ImportedData:
    """The Imu messages of ``topic`` -> ImportedData in SI (segments: the detector's)."""
    path = Path(path)
    if time_source not in TIME_SOURCES:
        raise InputError(f"--time: expected one of {', '.join(TIME_SOURCES)}, got {time_source!r}")
    reader, reader_error = _reader(path)
    try:
        with reader:
            connections = [c for c in reader.connections if c.topic == topic]
            if not connections:
                have = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "no topics"
                raise InputError(f"{path}: no topic {topic!r}; the bag has {have}")
            wrong = [c.msgtype for c in connections if c.msgtype != IMU_TYPE]
            if wrong:
                raise InputError(f"{path}: topic {topic!r} carries {wrong[0]}; expected {IMU_TYPE}")
            stamps, received, accel, gyro = [], [], [], []
            for connection, timestamp, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                received.append(timestamp)
                a, w = msg.linear_acceleration, msg.angular_velocity
                accel.append((a.x, a.y, a.z))
                gyro.append((w.x, w.y, w.z))
            version = 2 if reader.is2 else 1
    except reader_error as exc:
        raise InputError(f"{path}: cannot read the bag: {exc}") from None
    if len(stamps) < 2:
        raise InputError(f"{path}: topic {topic!r} has {len(stamps)} message(s); expected a calibration recording")
    ns = np.asarray(stamps if time_source == "header" else received, dtype=np.int64)
    step = np.diff(ns)
    if np.any(step <= 0):
        i = int(np.flatnonzero(step <= 0)[0]) + 1
        other = "receive" if time_source == "header" else "header"
        raise InputError(f"{path}: {topic} message {i + 1}: {time_source} time {ns[i]} ns is not after the previous "
                         f"message's {ns[i - 1]} ns; expected increasing times (--time {other} uses the other clock)")
    t = (ns - ns[0]) * 1e-9
    return ImportedData(
        source=f"rosbag (ROS {version})", files=[path], t=t, accel=np.array(accel, float), gyro=np.array(gyro, float),
        sample_rate_hz=round(1.0 / float(np.median(np.diff(t))), 6),
        units={"accelerometer": "m/s^2", "gyroscope": "rad/s"},
        details={"topic": topic, "time": f"{time_source} stamp", "time_origin_ns": int(ns[0])})

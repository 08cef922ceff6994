"""``benchctl import imucal|imu-tk|csv|rosbag ... --out RUN``: other tools' IMU data into a run directory.

Units are converted to SI (raw counts are kept as counts) and stated in run.yaml and on the console; segments
come from the source (imucal's section list) or from the static-interval detector. Exit 0, or 2 for bad input
(the file, line or field named).
"""

from __future__ import annotations

import argparse

from benchctl.cli.common import add_detector_options, detector_options, number

RATE = number("--rate", low=0, low_open=True, high=100_000, unit="Hz")


def configure_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="source", metavar="SOURCE", required=True)

    s = sub.add_parser("imucal", help="imucal's Ferraris session CSV and section list",
                       description="imucal's session (n_samples, gyr_x.., acc_x..; gyro deg/s, accelerometer m/s^2) "
                       "with its section list (x_p .. z_a poses, x_rot .. z_rot full turns)")
    s.add_argument("session", metavar="SESSION.csv")
    s.add_argument("--sections", required=True, metavar="LIST.json", help="imucal's section list (JSON or CSV)")
    s.add_argument("--rate", type=RATE, required=True, metavar="HZ", help="sample rate, Hz")
    s.add_argument("--units", metavar="acc=U,gyro=U", help="the session's units (default acc=m/s^2,gyro=deg/s)")
    s.add_argument("--angle-deg", type=number("--angle-deg", low=-3600, high=3600, unit="deg"), default=-360.0,
                   help="the turn of x_rot, y_rot, z_rot about their "
                   "axis, deg (imucal's expected_angle; default -360: clockwise seen from above)")
    s.add_argument("--detect", action="store_true", help="also the detector's poses outside the listed sections, "
                   "the listed turns widened from the pose before to the pose after (default: the list's segments)")

    s = sub.add_parser("imu-tk", help="imu_tk's accelerometer and gyro files (raw counts)",
                       description="imu_tk's two ASCII files (time s and three raw counts per line); the counts are "
                       "kept (the calibration maps counts to SI)")
    s.add_argument("acc", metavar="ACC.mat")
    s.add_argument("gyro", metavar="GYRO.mat")
    s.add_argument("--rate", type=RATE, metavar="HZ", help="sample rate, Hz (default: from the times)")

    s = sub.add_parser("csv", help="any logger's CSV, its columns and units stated",
                       description="a CSV (or ; tab whitespace separated) file of IMU samples")
    s.add_argument("file", metavar="FILE")
    s.add_argument("--rate", type=RATE, metavar="HZ", help="sample rate, Hz (needed without a time column)")
    s.add_argument("--columns", metavar="ROLES", help="role of each column in file order (t,ax,ay,az,gx,gy,gz; - "
                   "skips; temp, counter, status kept) or NAME=ROLE by header name (default: the header's names)")
    s.add_argument("--units", metavar="acc=U,gyro=U,t=U", help="units of the file (acc: m/s^2 g mg counts; gyro: "
                   "rad/s deg/s mdeg/s rpm counts; t: s ms us ns; default SI)")

    s = sub.add_parser("rosbag", help="sensor_msgs/Imu from a ROS 1 or ROS 2 bag",
                       description="sensor_msgs/Imu messages of one topic (rosbags library: extra 'rosbag')")
    s.add_argument("bag", metavar="BAG", help="ROS 1 .bag file or ROS 2 bag directory")
    s.add_argument("--topic", required=True, help="the Imu topic, e.g. /imu/data")
    s.add_argument("--time", choices=("header", "receive"), default="header",
                   help="sample time from the message header's stamp (default) or the bag's receive time")

    for name, s in sub.choices.items():
        s.add_argument("--out", required=True, metavar="RUN", help="run directory to write (must not hold a recording)")
        s.add_argument("--gravity", type=number("--gravity", low=9.7, high=9.9, unit="m/s^2"), default=9.81,
                       metavar="G",
                       help="the site's gravity, m/s^2 (default 9.81; imu_tk's example used 9.81744)")
        s.add_argument("--serial", help="the IMU's serial number, for run.yaml")
        add_detector_options(s)


def error_prefix(args: argparse.Namespace) -> str:
    """What :func:`benchctl.cli.main` names in an error line: ``import imucal``."""
    return f"import {args.source}"


def _read(args: argparse.Namespace):
    detect = detector_options(args)
    if args.source == "imucal":
        from benchctl.importers.imucal import read_imucal

        return read_imucal(args.session, args.sections, args.rate, units=args.units, angle_deg=args.angle_deg,
                           detect=detect if args.detect else None, gravity=args.gravity)
    if args.source == "imu-tk":
        from benchctl.importers.imu_tk import read_imu_tk

        return read_imu_tk(args.acc, args.gyro, rate_hz=args.rate)
    if args.source == "csv":
        from benchctl.importers.generic_csv import read_csv_samples

        return read_csv_samples(args.file, rate_hz=args.rate, columns=args.columns, units=args.units)
    from benchctl.importers.rosbag import read_rosbag

    return read_rosbag(args.bag, args.topic, time_source=args.time)


def run(args: argparse.Namespace) -> int:
    from benchctl.importers import describe, write_run

    data = _read(args)  # errors: one line and their exit code from benchctl.cli.main
    if args.serial:
        data.imu["serial"] = args.serial
    out = write_run(data, args.out, gravity=args.gravity, detect=detector_options(args))
    print(describe(data, out))
    print(f"site gravity {args.gravity:g} m/s^2 (--gravity)")
    return 0

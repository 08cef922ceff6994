"""`benchctl imu info|record` through benchctl.cli.main, against the in-process emulators ('sim')."""

import numpy as np

from benchctl.cli import main
from benchctl.cli.imu import CSV_COLUMNS


def read_csv(path):
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def test_info_on_the_emulated_serial_imu(capsys):
    assert main(["imu", "info", "--port", "sim", "--sim-speed", "50"]) == 0
    out = capsys.readouterr().out
    assert "serial:   03700001" in out and "MTi-630-SIM" in out and "firmware: 1.12.0" in out


def test_record_serial_writes_imu_csv_columns_and_reports(tmp_path, capsys):
    out_file = tmp_path / "imu.csv"
    rc = main(["imu", "record", "--driver", "xsens-serial", "--port", "sim", "--baudrate", "921600", "--rate", "400",
               "--samples", "2000", "--out", str(out_file), "--sim-speed", "50"])
    assert rc == 0
    header, data = read_csv(out_file)
    assert tuple(header) == CSV_COLUMNS and header[:7] == ["t", "ax", "ay", "az", "gx", "gy", "gz"]
    assert data.shape == (2000, len(CSV_COLUMNS))
    assert np.all(np.round(np.diff(data[:, 0]) * 1e4) == 25)  # every 2.5 ms sample, none lost
    assert np.all(np.diff(data[:, 8]) == 1)  # counter
    assert np.all(data[:, 9].astype(int) & 1)  # status: SelfTestOk
    # an IMU at rest on the (simulated) table: |f'| ~ g
    assert np.allclose(np.linalg.norm(data[:, 1:4], axis=1), 9.81, rtol=0.1)
    report = capsys.readouterr().out
    assert "recorded 2000 samples" in report and "400.00 Hz" in report
    assert "gaps:     0 (0 samples lost" in report and "checksum errors: 0" in report


def test_record_can_on_the_emulated_bus(tmp_path, capsys):
    out_file = tmp_path / "imu.csv"
    rc = main(["imu", "record", "--driver", "xsens-can", "--channel", "sim", "--rate", "100", "--samples", "300",
               "--out", str(out_file), "--sim-speed", "20"])
    assert rc == 0
    header, data = read_csv(out_file)
    assert tuple(header) == CSV_COLUMNS and data.shape == (300, len(CSV_COLUMNS))
    assert np.all(np.round(np.diff(data[:, 0]) * 1e4) == 100)
    assert "SIM-0001" in capsys.readouterr().out


def test_missing_port_is_exit_3_naming_the_port(tmp_path, capsys):
    rc = main(["imu", "info", "--port", "/dev/no-such-imu-port"])
    assert rc == 3  # the bench's own fault (benchctl.errors.EXIT_BENCH_FAULT)
    assert "/dev/no-such-imu-port" in capsys.readouterr().err


def test_too_high_a_rate_for_the_baud_rate_is_refused_before_streaming(tmp_path, capsys):
    rc = main(["imu", "record", "--port", "sim", "--rate", "400", "--samples", "10", "--out",
               str(tmp_path / "x.csv"), "--sim-speed", "50", "--fixed-baudrate"])
    assert rc == 3  # a device fault: the bench's own
    assert "needs 244000 baud" in capsys.readouterr().err


def test_rate_alone_is_enough_the_baud_rate_is_found_and_switched(tmp_path, capsys):
    """The emulated MTi ships at 115 200 baud; 400 Hz needs 244 000: the driver switches it to 460 800."""
    rc = main(["imu", "record", "--port", "sim", "--rate", "400", "--samples", "800", "--out",
               str(tmp_path / "x.csv"), "--sim-speed", "50"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "at 115200 baud" in out and "baud rate: switched from 115200 to 460800 for 400 Hz" in out
    assert "recorded 800 samples" in out and "gaps:     0 (0 samples lost" in out
    _, data = read_csv(tmp_path / "x.csv")
    assert np.all(np.round(np.diff(data[:, 0]) * 1e4) == 25)


def test_info_over_can_reports_the_stream_rate(capsys):
    assert main(["imu", "info", "--driver", "xsens-can", "--channel", "sim", "--rate", "200", "--sim-speed", "10"]) == 0
    out = capsys.readouterr().out
    assert "SIM-0001" in out and "stream:   200.00 Hz" in out

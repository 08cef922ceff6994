"""`benchctl table` in-process against `--channel sim` (an emulated drive in the same process)."""

import re

import pytest

from benchctl.cli import main


@pytest.mark.parametrize("driver", ["odrive-can", "cia402"])
def test_spin_ends_at_rest_and_idle(driver, capsys):
    rc = main(["table", "spin", "--driver", driver, "--channel", "sim", "--rate", "1.5", "--accel", "6",
               "--seconds", "0.3"])
    out = capsys.readouterr().out
    assert rc == 0, out
    lines = out.strip().splitlines()
    assert lines[0] == "spinning at 1.5 rad/s (accel 6.0 rad/s^2) for 0.3 s"
    held = [float(x) for x in re.findall(r"rate=([-+.0-9]+) rad/s  closed loop", out)]
    assert held and all(abs(x - 1.5) <= 0.015 for x in held)  # printed while holding the rate (1 %)
    assert lines[-1].endswith("rate=+0.0000 rad/s  idle  fault=none")


@pytest.mark.parametrize("driver", ["odrive-can", "cia402"])
def test_status_and_stop_on_an_idle_drive(driver, capsys):
    assert main(["table", "status", "--driver", driver, "--channel", "sim"]) == 0
    assert "idle  fault=none" in capsys.readouterr().out
    assert main(["table", "stop", "--driver", driver, "--channel", "sim"]) == 0
    assert "rate=+0.0000 rad/s  idle" in capsys.readouterr().out


def test_spin_needs_rate_and_seconds(capsys):
    assert main(["table", "spin", "--channel", "sim", "--rate", "1"]) == 2
    assert "--rate RAD_S and --seconds S are required" in capsys.readouterr().err


def test_missing_drive_is_reported_with_the_bus(capsys):
    rc = main(["table", "status", "--interface", "virtual", "--channel", "nobody-here", "--node", "7"])
    assert rc == 3  # a drive fault: the bench's own (benchctl.errors.EXIT_BENCH_FAULT)
    assert "DriverTimeout: ODrive node 7 on virtual:nobody-here: no heartbeat" in capsys.readouterr().err


def test_bad_bus_option_is_refused(capsys):
    assert main(["table", "status", "--channel", "sim", "--bus-opt", "sleep_after_open"]) == 2
    assert "--bus-opt expects KEY=VALUE" in capsys.readouterr().err

"""Station table limits and the plans `check` and `run` refuse: beyond the table's rate, acceleration, step or run
length, a sample rate the IMU cannot stream, steps too short to record, a bound that cannot be computed."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from benchctl.cli import main
from benchctl.errors import EXIT_ABORTED
from benchctl.operators import AutoOperator
from benchctl.plan_check import plan_problems, station_plan_problems
from benchctl.procedure import load_procedure
from benchctl.runner import Runner
from benchctl.station import StationError, build_station, load_station, simulated_station_config
from drivers.base import TableLimits

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "procedures" / "paper-T40.yaml"

PLAN = """\
format: benchctl-procedure/1
name: plan
sample_rate: {rate}
defaults: {{accel: {accel}}}
mountings:
  - name: x
    axis: "+x"
    prompt: "x along the shaft"
    steps:
      - stop: {{duration: {stop}}}
      - spin: {{rate: {spin}, duration: 10 s}}
  - name: y
    axis: "+y"
    prompt: "y along the shaft"
    steps: [{{stop: {{duration: 10 s, settle: {settle}}}}}]
"""


def _plan(tmp_path, rate="100 Hz", accel="1 rad/s^2", stop="10 s", spin="2 rad/s", settle="2 s"):
    path = tmp_path / "plan.yaml"
    path.write_text(PLAN.format(rate=rate, accel=accel, stop=stop, spin=spin, settle=settle))
    return path


def _station(tmp_path, table: str, simulated=False):
    path = tmp_path / "station.yaml"
    body = ("simulated: {seed: 1}\n" + (f"table: {{{table}}}\n" if table else "") if simulated else
            "imu: {driver: xsens-serial, port: /dev/ttyUSB0}\n"
            f"table: {{driver: odrive-can, channel: can0{', ' + table if table else ''}}}\n")
    path.write_text("format: benchctl-station/1\nid: lab\n" + body)
    return path


# ------------------------------------------------------------------------------------------ station limits
def test_station_limits_with_units_and_defaults(tmp_path):
    cfg = load_station(_station(tmp_path, "max_rate: 120 deg/s, max_accel: 2 rad/s^2, max_segment: 10 min, "
                                          "max_run: 2 h"))
    assert cfg.table_limits == TableLimits(max_rate_rad_s=math.radians(120), max_accel_rad_s2=2.0,
                                           max_segment_s=600.0, max_run_s=7200.0)
    assert "max_rate" not in cfg.table.options  # limits are not driver options
    assert cfg.describe()["table_limits"]["max_run_s"] == 7200.0
    from drivers.odrive_can import ODriveCanTable
    from drivers.table_base import GYRO_RANGE_MARGIN

    assert load_station(_station(tmp_path, "")).table_limits == ODriveCanTable.default_limits  # the driver's own
    # the simulated station: from the emulated gyro's full scale (2000 deg/s)
    sim = simulated_station_config().table_limits
    assert sim.max_rate_rad_s == pytest.approx(GYRO_RANGE_MARGIN * math.radians(2000.0))
    assert load_station(_station(tmp_path, "max_rate: 3 rad/s", simulated=True)).table_limits.max_rate_rad_s == 3.0


@pytest.mark.parametrize("table, simulated, line, message", [
    ("max_rate: 5 m/s", False, 4, "table.max_rate: expected a rate such as"),
    ("max_rate: -1", False, 4, "table.max_rate: expected a limit > 0, got -1"),
    ("max_accel: .inf", False, 4, "table.max_accel: expected an angular acceleration"),
    ("min_accel: 3 rad/s^2, max_accel: 2 rad/s^2", False, 4, "table.min_accel: min_accel 3 rad/s^2 is above max_accel"),
    ("max_run: forever", False, 4, "table.max_run: expected a duration"),
    ("driver: odrive-can", True, 4, "table: a simulated station has no real drivers"),
])
def test_malformed_station_limits_are_located(tmp_path, table, simulated, line, message):
    path = _station(tmp_path, table, simulated)
    with pytest.raises(StationError) as exc:
        load_station(path)
    assert str(exc.value).startswith(f"{path}:{line}: {message}"), str(exc.value)


# ------------------------------------------------------------------------------------------ plan refusals
def _problems(path, limits=None):
    proc = load_procedure(path)
    if limits is None:
        return [str(p) for p in station_plan_problems(proc, simulated_station_config())]
    return [str(p) for p in plan_problems(proc, limits, station="lab")]


def test_a_plan_within_the_limits_passes(tmp_path):
    assert _problems(_plan(tmp_path)) == []
    for name in ("paper-T40", "paper-T80", "paper-T160", "eol-short"):
        assert _problems(ROOT / "procedures" / f"{name}.yaml") == []


@pytest.mark.parametrize("edit, line, message", [
    (dict(spin="2000 rad/s"), 11, "mountings[0].steps[1].spin.rate: 2000 rad/s is beyond the station's max_rate "
                                  "27.93 rad/s (station sim); expected |rate| <= 27.93 rad/s"),
    (dict(accel="1e-9 rad/s^2"), 4, "defaults.accel: mounting 1 step 2: a ramp at 1e-09 rad/s^2 is outside the "
                                    "station's acceleration limits (station sim) (min_accel)"),
    (dict(accel="500 rad/s^2"), 4, "defaults.accel: mounting 1 step 2: a ramp at 500 rad/s^2 is outside"),
    (dict(stop="1 ms"), 10, "mountings[0].steps[0].stop.duration: 0.001 s holds fewer than 20 samples at 100 Hz"),
    (dict(stop="1e9 s"), 10, "mountings[0].steps[0].stop.duration: mounting 1 step 1 takes 1e+09 s"),
    (dict(settle="1e12 s"), 15, "mountings[1].steps[0].stop.settle: mounting 2 step 1 takes 1e+12 s"),
    (dict(rate="100.5 Hz"), 3, "sample_rate: the IMU cannot stream at 100.5 Hz; expected a whole number of Hz"),
    (dict(rate="1e9 Hz"), 3, "sample_rate: the IMU cannot stream at 1e+09 Hz"),
])
def test_plans_beyond_the_station_are_refused_naming_the_step_and_the_limit(tmp_path, edit, line, message):
    path = _plan(tmp_path, **edit)
    problems = _problems(path)
    assert any(p.startswith(f"{path}:{line}: {message}") for p in problems), problems


def test_a_run_longer_than_max_run_is_refused(tmp_path):
    limits = TableLimits(max_run_s=30.0)
    problems = _problems(_plan(tmp_path), limits)
    assert problems == [f"{tmp_path / 'plan.yaml'}:6: mountings: the plan takes 40 s of bench time, beyond the "
                        "station's max_run 30 s (station lab); expected at most 30 s"]


def test_check_refuses_the_plan_for_its_station(tmp_path, capsys):
    station = _station(tmp_path, "max_rate: 1 rad/s", simulated=True)
    assert main(["check", str(PAPER), "--station", str(station)]) == 2
    out, err = capsys.readouterr()
    assert f"{PAPER}:17: mountings[0].steps[1].spin.rate: 2 rad/s is beyond the station's max_rate 1 rad/s " \
           f"(station lab, station.yaml)" in err
    assert "(and 2 more, marked ! above)" in err and out.count("    ! ") == 3
    assert main(["check", str(PAPER)]) == 0  # the simulated station can
    capsys.readouterr()


def test_run_refuses_before_anything_moves_or_is_written(tmp_path, capsys):
    path = _plan(tmp_path, spin="1e9 rad/s")
    t0 = time.monotonic()
    assert main(["run", str(path), "--yes", "--out", str(tmp_path / "run")]) == 2
    assert time.monotonic() - t0 < 10
    err = capsys.readouterr().err
    assert "mountings[0].steps[1].spin.rate: 1e+09 rad/s is beyond the station's max_rate" in err
    assert not (tmp_path / "run").exists()


def test_the_runner_refuses_too_when_used_as_a_library(tmp_path):
    proc = load_procedure(_plan(tmp_path, spin="50 rad/s"))
    with build_station(simulated_station_config(), proc.site) as station:
        result = Runner(proc, station, tmp_path / "run", operator=AutoOperator()).run()
        assert station.drive_emulator.snapshot().rate_rad_s == 0.0
    assert result.exit_code == EXIT_ABORTED and "beyond the station's max_rate" in result.message
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------------ the bound itself
def test_check_fails_when_its_bound_cannot_be_computed(tmp_path, capsys, monkeypatch):
    import benchctl.calib.crlb as crlb

    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(crlb, "check_plan", singular)
    assert main(["check", str(PAPER)]) == 2
    out, err = capsys.readouterr()
    assert "! the predicted accuracy could not be computed (LinAlgError: Singular matrix)" in out
    assert "the plan cannot calibrate as required" in err


def test_check_bounds_the_work_of_its_bound_before_allocating(tmp_path, capsys):
    station = _station(tmp_path, "max_segment: 3 h, max_run: 8 h", simulated=True)
    path = tmp_path / "long.yaml"
    path.write_text(PLAN.format(rate="2000 Hz", accel="1 rad/s^2", stop="10 s", spin="2 rad/s", settle="2 s")
                    .replace("spin: {rate: 2 rad/s, duration: 10 s}", "spin: {rate: 2 rad/s, duration: 2 h}"))
    t0 = time.monotonic()
    assert main(["check", str(path), "--station", str(station)]) == 2
    assert time.monotonic() - t0 < 10
    err = capsys.readouterr().err
    assert f"{path}:11: mountings[0].steps[1].spin.duration: the accuracy bound cannot be computed for this plan: " \
           "the spin holds 1.44e+07 samples" in err
    assert main(["crlb", str(path)]) == 2
    assert "the accuracy bound cannot be computed" in capsys.readouterr().err

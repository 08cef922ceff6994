"""benchctl plan: the convex duration program is the bound, the plan meets its spec in far less bench time than
the paper's shape, infeasible specs are refused by target, and check --json reads the plan back."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from benchctl.calib.crlb import crlb_for_procedure
from benchctl.cli import main
from benchctl.planner.information import (
    SPIN_NEG, SPIN_POS, STOP, DurationProgram, InformationModel, Motion, MountingShape, build_procedure,
    snap_stop_angles, target_weights,
)
from benchctl.planner.search import PlanInfeasible, plan
from benchctl.planner.spec import load_spec
from benchctl.procedure import load_procedure
from drivers.base import TableLimits

from test_plan_spec import ISSUE_SPEC, write

SITE = {"gravity": 9.81, "earth_rate": False}


def _achieved(spec, bound):
    return np.array([tg.achieved(bound.J, bound.std) for tg in spec.targets])


def _targets(spec):
    return np.array([tg.value for tg in spec.targets])


@pytest.fixture(scope="module")
def issue_spec(tmp_path_factory):
    return load_spec(write(tmp_path_factory.mktemp("spec"), ISSUE_SPEC, "eol.yaml"))


def test_the_duration_program_is_the_bound(issue_spec):
    """Per-second information times durations reproduces the exact bound of the written procedure, and the
    gradient the optimiser follows is the derivative of the constraints."""
    motion = Motion(6.0, 1.0, 2.0, 100.0)
    shape = (MountingShape("+x", (STOP, SPIN_POS, STOP)), MountingShape("-y", (SPIN_POS, SPIN_NEG)),
             MountingShape("+z", (STOP, SPIN_NEG, SPIN_POS)))
    model = InformationModel(motion, SITE, np.full(6, 1e-3))
    info = model.assemble(shape)
    prog = DurationProgram(info, target_weights(issue_spec.targets), np.ones(8), np.full(8, np.inf))
    t = snap_stop_angles(shape, [30.0, 45.0, 20.0, 25.0, 60.0, 15.0, 35.0, 50.0], motion)
    c, grad = prog.evaluate(t)
    exact = crlb_for_procedure(build_procedure(shape, t, motion, SITE))
    ratio = _achieved(issue_spec, exact) / (_targets(issue_spec) * np.sqrt(c))
    np.testing.assert_allclose(ratio, 1.0, atol=0.01)
    for k in (0, 1, 5):  # central differences of c along three durations
        h = np.zeros(8)
        h[k] = 1e-3 * t[k]
        prog._memo = (None, None)
        fd = (prog.evaluate(t + h)[0] - prog.evaluate(t - h)[0]) / (2 * h[k])
        np.testing.assert_allclose(grad[:, k], fd, rtol=1e-4)
    assert np.all(grad < 0)  # more data never hurts


def test_the_issue_spec_plan(tmp_path, capsys):
    spec_path, out = write(tmp_path, ISSUE_SPEC, "eol.yaml"), tmp_path / "eol-planned.yaml"
    code = main(["plan", str(spec_path), "--out", str(out), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0
    # the must-show: at most 1/5 of the shortest paper-shaped plan that meets the spec (T = 730 s per segment)
    paper = report["paper_shaped"]
    assert 725 <= paper["T_s"] <= 735
    assert report["bench_time_s"] <= paper["bench_time_s"] / 5
    assert report["plan_cpu_s"] < 60
    assert all(t["met"] for t in report["targets"])
    # the file on disk, read by the ordinary loader, has a bound that meets every target at the spec's noise
    spec = load_spec(spec_path)
    proc = load_procedure(out)
    bound = crlb_for_procedure(proc, sigma_f=1e-3, sigma_w=1e-3)
    assert np.all(_achieved(spec, bound) <= _targets(spec))
    assert proc.bench_time_s() + 60 * len(proc.mountings) == pytest.approx(report["bench_time_s"])
    assert all(abs(s.rate_rad_s) <= 8 for m in proc.mountings for s in m.steps if s.kind == "spin")
    # check --json reads back the bench time and the J's line software needs
    assert main(["check", str(out), "--json"]) == 0
    checked = json.loads(capsys.readouterr().out)
    assert checked["bench_time_s"] == pytest.approx(report["bench_time_s"])
    assert checked["remount_s"] == 60 and checked["meets_targets"] is True and checked["ok"] is True
    for t in report["targets"]:
        (mine,) = [c for c in checked["targets"] if c["key"] == t["key"]]
        assert mine["predicted"] == pytest.approx(t["bound"], rel=1e-9)
    assert checked["predicted"]["gyroscope"]["J1"] == pytest.approx(bound.J["gyroscope"]["J1"], rel=1e-9)
    # a procedure that misses its planned targets is refused by check, naming the target
    tight = out.read_text().replace('scale: "2e-06"', 'scale: "1e-07"')
    bad = out.with_name("tight.yaml")
    bad.write_text(tight)
    assert main(["check", str(bad), "--json"]) == 2
    checked = json.loads(capsys.readouterr().out)
    assert checked["ok"] is False and checked["meets_targets"] is False
    assert any("gyroscope scale J1" in p and "misses the planned target" in p for p in checked["problems"])


def test_check_json_of_an_ordinary_procedure(capsys):
    assert main(["check", "procedures/paper-T40.yaml", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    proc = load_procedure("procedures/paper-T40.yaml")
    assert report["bench_time_s"] == pytest.approx(proc.bench_time_s()) and report["remount_s"] is None
    assert report["noise"]["accelerometer"] == [1e-3] * 3 and report["targets"] == []
    bound = crlb_for_procedure(proc)
    assert report["predicted"]["accelerometer"]["J3"] == pytest.approx(bound.J["accelerometer"]["J3"], rel=1e-9)
    assert len(report["predicted_std"]["gyroscope"]["misalignment"]) == 6


def test_an_axis_the_fixture_cannot_hold_is_named(tmp_path, capsys):
    spec = write(tmp_path, ISSUE_SPEC.replace("sample_rate: 100 Hz}", "sample_rate: 100 Hz, orientations: [+x, -x, +y]}"))
    assert main(["plan", str(spec), "--out", str(tmp_path / "p.yaml")]) == 2
    err = capsys.readouterr().err
    assert "spec.yaml:4: targets.accelerometer.misalignment: accelerometer misalignment J2" in err
    assert "gyroscope scale J1" in err and "cannot be determined on this bench" in err
    assert "allow an orientation with the z axis along the shaft" in err
    assert not (tmp_path / "p.yaml").exists()


def test_a_run_too_short_for_the_targets_is_refused_with_what_would_meet_it(tmp_path):
    spec = load_spec(write(tmp_path, ISSUE_SPEC.replace("sample_rate: 100 Hz}", "sample_rate: 100 Hz, max_run: 300 s}")))
    with pytest.raises(PlanInfeasible) as info:
        plan(spec, compare=False)
    message = str(info.value)
    assert "cannot be met within the bench's max_run 300 s" in message
    needed = float(re.search(r"max_run of at least ([0-9.]+) s", message).group(1))
    assert 380 < needed < 450  # the unlimited plan's motion and settling time (about 410 s)
    reach = float(re.search(r"the closest plan reaches ([0-9.e+-]+)", message).group(1))
    (tg,) = [t for t in spec.targets if t.key == message.split(": ")[1]]
    assert tg.value < reach < 2 * tg.value
    assert f"a target of {reach:.3g}" in message


def test_station_limits_bound_the_plan(issue_spec):
    result = plan(issue_spec, TableLimits(max_rate_rad_s=4.0, max_accel_rad_s2=0.5), compare=False)
    spins = [s for m in result.procedure.mountings for s in m.steps if s.kind == "spin"]
    assert all(abs(s.rate_rad_s) <= 4.0 and s.accel_rad_s2 <= 0.5 for s in spins)
    assert np.all(np.array(result.achieved) <= _targets(issue_spec))

"""Procedure files: the shipped ones load with the right plan; malformed ones get an exact message."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from benchctl.procedure import (Limits, ProcedureError, SpinStep, StopStep, TriadLimits, load_procedure,
                                overall_verdict, parse_quantity)

ROOT = Path(__file__).resolve().parents[1]

BASE = """\
format: benchctl-procedure/1
name: test
sample_rate: 100 Hz
defaults: {accel: 1 rad/s^2, settle: 2 s}
mountings:
  - name: x
    axis: +x
    prompt: "x along the shaft"
    steps:
      - stop: {duration: 40 s}
      - spin: {rate: 2 rad/s, duration: 40 s}
      - stop: {duration: 40 s}
limits:
  accelerometer: {bias: 0.5 m/s^2}
"""


def _write(tmp_path, text, name="paper.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _error(tmp_path, text):
    path = _write(tmp_path, text)
    with pytest.raises(ProcedureError) as exc:
        load_procedure(path)
    return path, str(exc.value)


# ------------------------------------------------------------------------------------------ shipped files
@pytest.mark.parametrize("T", [40, 80, 160])
def test_paper_procedures_are_the_papers_experiment(T):
    path = ROOT / "procedures" / f"paper-T{T}.yaml"
    proc = load_procedure(path)
    assert proc.sample_rate_hz == 100.0 and proc.methods == ("auto", "fft", "ekf") and proc.gauge == "symmetric"
    assert [m.axis for m in proc.mountings] == ["+x", "+y", "+z"]
    for m in proc.mountings:
        assert m.steps == (StopStep(T, 2.0), SpinStep(2.0, T, 1.0, 2.0), StopStep(T, 2.0))
    # per mounting: 3 T + 3 settles (2 s) + ramp up and down (2 rad/s at 1 rad/s^2 = 2 s each)
    assert proc.bench_time_s() == pytest.approx(3 * (3 * T + 3 * 2 + 2 * 2))
    assert proc.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert proc.site["earth_rate"] is False and proc.site["gravity"] == 9.81


def test_eol_procedure_covers_six_mountings_at_30_rpm():
    proc = load_procedure(ROOT / "procedures" / "eol-short.yaml")
    assert sorted(m.axis for m in proc.mountings) == sorted(["+x", "-x", "+y", "-y", "+z", "-z"])
    spin = proc.mountings[0].steps[1]
    assert spin.rate_rad_s == pytest.approx(math.pi) and spin.accel_rad_s2 == 2.0 and spin.settle_s == 1.0
    ramp = math.pi / 2.0
    assert proc.bench_time_s() == pytest.approx(6 * (1 + 10 + ramp + 1 + 15 + ramp))
    assert proc.limits.accelerometer.bias_std is None


# ------------------------------------------------------------------------------------------ quantities
@pytest.mark.parametrize("value, kind, si", [
    ("40 s", "duration", 40.0), ("2 min", "duration", 120.0), ("500 ms", "duration", 0.5), (40, "duration", 40.0),
    ("120 deg/s", "rate", 120 * math.pi / 180), ("30 rpm", "rate", math.pi), ("-0.5 rev/s", "rate", -math.pi),
    ("2 rad/s", "rate", 2.0), ("60 deg/s^2", "accel", math.pi / 3), ("100 Hz", "frequency", 100.0),
    ("1e-3 m/s^2", "acceleration", 1e-3), ("50 mg", "acceleration", 0.05 * 9.80665), ("1e-3", "acceleration", 1e-3),
    ("100 deg/h", "angular_rate", 100 * math.pi / 180 / 3600), ("500 ppm", "ratio", 5e-4), ("5 %", "ratio", 0.05),
    ("2 mrad", "angle", 2e-3), ("1 deg", "angle", math.pi / 180),
])
def test_parse_quantity_converts_to_si(value, kind, si):
    assert parse_quantity(value, kind) == pytest.approx(si, rel=1e-15)


@pytest.mark.parametrize("value, kind, message", [
    ("2 m/s", "rate", "expected a rate such as '2 rad/s', '120 deg/s' or '30 rpm', got '2 m/s'"),
    ("fast", "duration", "expected a duration such as '40 s', '2 min' or '500 ms', got 'fast'"),
    (True, "duration", "expected a duration such as '40 s', '2 min' or '500 ms', got True"),
    ("5 rad/s", "acceleration", "expected an acceleration such as '0.5 m/s^2', '50 mg' or '0.05 g', got '5 rad/s'"),
])
def test_parse_quantity_refuses_wrong_units(value, kind, message):
    with pytest.raises(ValueError) as exc:
        parse_quantity(value, kind)
    assert str(exc.value) == message


# ------------------------------------------------------------------------------------------ malformed files
def test_wrong_unit_for_a_rate(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("rate: 2 rad/s", "rate: 2 m/s"))
    assert msg == (f"{path}:11: mountings[0].steps[1].spin.rate: expected a rate such as '2 rad/s', '120 deg/s' "
                   "or '30 rpm', got '2 m/s'")


def test_misspelt_key(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("- stop: {duration: 40 s}", "- stop: {duraton: 40 s}", 1))
    assert msg == f"{path}:10: mountings[0].steps[0].stop.duraton: unknown key 'duraton'; expected one of duration, settle"


def test_missing_duration(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("{rate: 2 rad/s, duration: 40 s}", "{rate: 2 rad/s}"))
    assert msg == f"{path}:11: mountings[0].steps[1].spin: missing required key 'duration'"


def test_unknown_step(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("- spin: {rate", "- rotate: {rate"))
    assert msg == f"{path}:11: mountings[0].steps[1].rotate: unknown step 'rotate'; expected 'stop' or 'spin'"


def test_step_with_two_kinds(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("- stop: {duration: 40 s}\n      - spin",
                                              "- stop: {duration: 40 s}\n        spin", 1))
    assert msg == (f"{path}:10: mountings[0].steps[0]: expected one of {{stop: {{duration: ...}}}} or "
                   "{spin: {rate: ..., duration: ...}}, got a mapping")


def test_bad_axis(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("axis: +x", "axis: x"))
    assert msg == (f"{path}:7: mountings[0].axis: expected one of +x, -x, +y, -y, +z, -z (the IMU axis along the "
                   "shaft), got 'x'")


def test_missing_prompt(tmp_path):
    path, msg = _error(tmp_path, BASE.replace('    prompt: "x along the shaft"\n', ""))
    assert msg == f"{path}:6: mountings[0]: missing required key 'prompt'"


def test_zero_spin_rate(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("rate: 2 rad/s", "rate: 0 rpm"))
    assert msg == f"{path}:11: mountings[0].steps[1].spin.rate: expected a non-zero rate (use a stop for zero), got '0 rpm'"


def test_negative_duration(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("- stop: {duration: 40 s}", "- stop: {duration: -40 s}", 1))
    assert msg == f"{path}:10: mountings[0].steps[0].stop.duration: expected a duration > 0 s, got '-40 s'"


def test_unknown_format(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("benchctl-procedure/1", "benchctl-procedure/9"))
    assert msg == f"{path}:1: format: unknown format 'benchctl-procedure/9'; expected 'benchctl-procedure/1'"


def test_missing_sample_rate(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("sample_rate: 100 Hz\n", ""))
    assert msg == f"{path}:1: missing required key 'sample_rate'"


def test_unknown_method(tmp_path):
    path, msg = _error(tmp_path, BASE + "solve: {methods: [fft, kalman]}\n")
    assert msg == f"{path}:15: solve.methods[1]: unknown method 'kalman'; expected one of auto, fft, ekf, mle, multipos"


def test_bias_limit_in_wrong_unit(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("bias: 0.5 m/s^2", "bias: 0.5 deg/h"))
    assert msg == (f"{path}:14: limits.accelerometer.bias: expected an acceleration such as '0.5 m/s^2', '50 mg' "
                   "or '0.05 g', got '0.5 deg/h'")


def test_duplicate_key(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("    axis: +x\n", "    axis: +x\n    axis: +y\n"))
    assert msg == f"{path}:8: mountings[0].axis: duplicate key 'axis'; expected each key once"


def test_duplicate_mounting_name(tmp_path):
    second = BASE.split("mountings:\n")[1].split("limits:")[0]
    path, msg = _error(tmp_path, BASE.replace("limits:", second + "limits:"))
    assert msg == (f"{path}:13: mountings[1].name: mounting name 'x' is already used by mountings[0]; "
                   "expected unique names")


def test_yaml_syntax_error(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("{rate: 2 rad/s, duration: 40 s}", "{rate: 2 rad/s, duration: 40 s"))
    assert msg.startswith(f"{path}:12:") and "not valid YAML" in msg


def test_earth_rate_without_latitude(tmp_path):
    path, msg = _error(tmp_path, BASE + "site: {earth_rate: true, shaft_azimuth_deg: 0}\n")
    assert msg == (f"{path}:15: site: earth_rate is true but 'latitude_deg' is missing; expected it (deg) to "
                   "model the Earth rate")


def test_empty_mountings(tmp_path):
    path, msg = _error(tmp_path, BASE.split("mountings:")[0] + "mountings: []\n")
    assert msg == f"{path}:5: mountings: expected a non-empty list of mountings, got a list"


def test_marginal_out_of_range(tmp_path):
    path, msg = _error(tmp_path, BASE.replace("limits:\n", "limits:\n  marginal: 1.5\n"))
    assert msg == f"{path}:14: limits.marginal: expected a fraction of the limit, 0 < marginal <= 1, got 1.5"


def test_not_a_mapping_and_unreadable(tmp_path):
    path, msg = _error(tmp_path, "- just\n- a list\n")
    assert msg.startswith(f"{path}:1: expected a mapping with keys format, name,")
    with pytest.raises(ProcedureError, match="cannot read the procedure file"):
        load_procedure(tmp_path / "missing.yaml")


# ------------------------------------------------------------------------------------------ limits
def test_limits_evaluate_pass_marginal_fail():
    limits = Limits(marginal=0.8, accelerometer=TriadLimits(scale_error=0.01, bias=0.1, bias_std=1e-3),
                    gyroscope=TriadLimits(misalignment=1e-3), gyro_rms=0.01)
    S_f = np.eye(3) + np.diag([0.005, -0.0085, 0.0])  # worst scale error -0.0085: above 0.8 * 0.01
    S_w = np.eye(3)
    S_w[0, 1] = 2e-3  # misalignment beyond its limit
    cal = SimpleNamespace(S_f=S_f, b_f=np.array([0.01, -0.05, 0.0]), b_f_std=np.full(3, 1e-4), S_w=S_w,
                          b_w=np.zeros(3), residuals={"accel_rms": 1e-3, "gyro_rms": 1e-3})
    verdicts = {v.name: (v.value, v.verdict) for v in limits.evaluate(cal)}
    assert verdicts == {
        "accelerometer.scale_error": (pytest.approx(-0.0085), "MARGINAL"),
        "accelerometer.bias": (-0.05, "PASS"),
        "accelerometer.bias_std": (1e-4, "PASS"),
        "gyroscope.misalignment": (2e-3, "FAIL"),
        "residual.gyro_rms": (1e-3, "PASS"),
    }
    assert overall_verdict(limits.evaluate(cal)) == "FAIL"
    cal.S_w = np.eye(3)
    assert overall_verdict(limits.evaluate(cal)) == "MARGINAL"

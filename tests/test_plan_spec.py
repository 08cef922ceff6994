"""The plan spec (benchctl-plan-spec/1): what it means, and located refusals of bad specs."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest

from benchctl.planner.spec import SpecError, load_spec, parse_density
from benchctl.procedure import ProcedureError, load_procedure

ISSUE_SPEC = """\
format: benchctl-plan-spec/1
noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}
targets:
  accelerometer: {scale: 1.0e-6, misalignment: 3.0e-6 rad, bias: 8.0e-6 m/s^2}
  gyroscope: {scale: 2.0e-6, misalignment: 2.0e-6 rad, bias: 6.0e-6 rad/s}
bench: {max_rate: 8 rad/s, max_accel: 1 rad/s^2, remount: 60 s, settle: 2 s, sample_rate: 100 Hz}
"""


def write(tmp_path, text, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def test_the_issue_spec_as_a_user_writes_it(tmp_path):
    spec = load_spec(write(tmp_path, ISSUE_SPEC, "eol.yaml"))
    assert spec.name == "eol"  # the file's stem
    sf, sw = spec.noise.per_sample(spec.bench.sample_rate_hz)
    np.testing.assert_allclose(sf, 1e-3)  # density * sqrt(100 Hz): the seed paper's noise per sample
    np.testing.assert_allclose(sw, 1e-3)
    by_key = {t.key: t.value for t in spec.targets}
    assert by_key == pytest.approx({
        "targets.accelerometer.scale": 1e-6, "targets.accelerometer.misalignment": 3e-6,
        "targets.accelerometer.bias": 8e-6, "targets.gyroscope.scale": 2e-6,
        "targets.gyroscope.misalignment": 2e-6, "targets.gyroscope.bias": 6e-6})
    b = spec.bench
    assert (b.max_rate_rad_s, b.max_accel_rad_s2, b.remount_s, b.settle_s, b.sample_rate_hz) == (8, 1, 60, 2, 100)
    assert b.orientations == ("+x", "-x", "+y", "-y", "+z", "-z") and math.isinf(b.max_run_s)
    assert not spec.model.lever_arm and not spec.site["earth_rate"]


def test_units_per_axis_targets_and_model(tmp_path):
    spec = load_spec(write(tmp_path, """\
        format: benchctl-plan-spec/1
        noise: {accelerometer: [25 ug/sqrt(Hz), 25 ug/sqrt(Hz), 50 ug/sqrt(Hz)], gyroscope: 0.3 deg/sqrt(h)}
        targets:
          accelerometer: {scale: 5 ppm}
          gyroscope: {bias: [1 deg/h, 1 deg/h, 2 deg/h]}
        model: {lever_arm: true, earth_rate: true}
        site: {latitude_deg: 55.7, shaft_azimuth_deg: 10}
        bench: {max_rate: 60 rpm, max_accel: 30 deg/s^2, remount: 1 min, settle: 500 ms, sample_rate: 0.2 kHz,
                orientations: [+x, +y, -z], max_run: 1 h}
    """))
    np.testing.assert_allclose(spec.noise.accelerometer, np.array([25, 25, 50]) * 1e-6 * 9.80665)
    arw = math.radians(0.3) / 60.0  # 0.3 deg/sqrt(h) in rad/s/sqrt(Hz)
    np.testing.assert_allclose(spec.noise.gyroscope, arw)
    (scale,), bias = [t for t in spec.targets if t.quantity == "scale"], [t for t in spec.targets if t.quantity == "bias"]
    assert scale.entry is None and scale.value == pytest.approx(5e-6)
    assert [t.entry for t in bias] == [0, 1, 2]
    assert bias[2].value == pytest.approx(math.radians(2) / 3600) and bias[2].label() == "gyroscope bias z"
    assert spec.model.lever_arm and spec.model.earth_rate and spec.site["earth_rate"]
    assert spec.bench.max_rate_rad_s == pytest.approx(2 * math.pi) and spec.bench.remount_s == 60
    assert spec.bench.orientations == ("+x", "+y", "-z") and spec.bench.max_run_s == 3600


@pytest.mark.parametrize("value, triad, expected", [
    (1e-4, "accelerometer", 1e-4), ("1e-4 m/s^2/sqrt(Hz)", "accelerometer", 1e-4),
    ("100 ug/√Hz", "accelerometer", 100e-6 * 9.80665), ("0.01 deg/s/sqrt(Hz)", "gyroscope", math.radians(0.01)),
    ("1e-4 rad/s/rtHz", "gyroscope", 1e-4), ("1 deg/sqrt(h)", "gyroscope", math.radians(1) / 60)])
def test_densities(value, triad, expected):
    assert parse_density(value, triad) == pytest.approx(expected)


@pytest.mark.parametrize("value, triad", [("1e-4 m/s^2", "accelerometer"), ("1e-4 rad/s/sqrt(Hz)", "accelerometer"),
                                          ("1 deg/sqrt(h)", "accelerometer"), ("-1e-4", "gyroscope"),
                                          ("fast", "gyroscope"), (True, "gyroscope")])
def test_bad_densities(value, triad):
    with pytest.raises(ValueError, match="expected a noise density"):
        parse_density(value, triad)


BAD = [
    # (replace this, with that, the message names)
    ("bias: 8.0e-6 m/s^2}", "bias: 8.0e-6 rad/s}", r"spec.yaml:4: targets.accelerometer.bias: expected an acceleration"),
    ("scale: 2.0e-6,", "scale: -2.0e-6,", r"spec.yaml:5: targets.gyroscope.scale: expected a 1-sigma target > 0"),
    ("scale: 2.0e-6,", "scale: [1e-6, 2e-6],", r"spec.yaml:5: targets.gyroscope.scale: expected one target .* a list of 3"),
    ("misalignment: 2.0e-6 rad", "misalignmnet: 2.0e-6 rad", r"spec.yaml:5: targets.gyroscope.misalignmnet: unknown key"),
    ("remount: 60 s, ", "", r"spec.yaml:6: bench: missing required key 'remount'"),
    ("max_rate: 8 rad/s", "max_rate: 8 m/s", r"spec.yaml:6: bench.max_rate: expected a rate"),
    ("sample_rate: 100 Hz}", "sample_rate: 100 Hz, orientations: [+x, +w]}", r"bench.orientations\[1\]: expected one of"),
    ("gyroscope: 1e-4 rad/s/sqrt(Hz)}", "gyroscope: 1e-4 rad/s}", r"spec.yaml:2: noise.gyroscope: expected a noise density"),
    ("format: benchctl-plan-spec/1", "format: benchctl-plan-spec/2", r"spec.yaml:1: format: unknown format"),
    ("bench: {", "model: {lever_arm: yes please}\nbench: {", r"model.lever_arm: expected true or false"),
    ("bench: {", "model: {earth_rate: true}\nbench: {", r"site: earth_rate is true but 'latitude_deg' is missing"),
    ("targets:\n", "targets:\n  magnetometer: {scale: 1e-6}\n", r"targets.magnetometer: unknown key"),
]


@pytest.mark.parametrize("old, new, message", BAD)
def test_bad_specs_are_refused_with_file_line_and_key(tmp_path, old, new, message):
    assert old in ISSUE_SPEC
    with pytest.raises(SpecError, match=message):
        load_spec(write(tmp_path, ISSUE_SPEC.replace(old, new, 1)))


def test_no_targets_and_unreadable_files(tmp_path):
    with pytest.raises(SpecError, match="targets: expected at least one target"):
        load_spec(write(tmp_path, ISSUE_SPEC.replace(
            "  accelerometer: {scale: 1.0e-6, misalignment: 3.0e-6 rad, bias: 8.0e-6 m/s^2}\n"
            "  gyroscope: {scale: 2.0e-6, misalignment: 2.0e-6 rad, bias: 6.0e-6 rad/s}\n", "  {}\n")))
    with pytest.raises(SpecError, match="cannot read the plan spec"):
        load_spec(tmp_path / "missing.yaml")
    with pytest.raises(SpecError, match=r"spec.yaml:3:\d+: not valid YAML"):
        load_spec(write(tmp_path, "format: benchctl-plan-spec/1\nnoise: {accelerometer: [\n"))
    with pytest.raises(SpecError, match="duplicate key 'noise'"):
        load_spec(write(tmp_path, ISSUE_SPEC + "noise: {accelerometer: 1, gyroscope: 1}\n"))


def test_noise_from_an_earlier_run(tmp_path):
    """`from: RUN` takes the white noise densities from the run's stops (sigma per sample / sqrt(rate))."""
    from benchctl.recording import write_recording
    from benchctl.simulate import simulate_procedure

    proc = load_procedure(write(tmp_path, """\
        format: benchctl-procedure/1
        name: short
        sample_rate: 100 Hz
        mountings:
          - {name: x, axis: +x, prompt: p, steps: [{stop: {duration: 60 s}}, {spin: {rate: 2 rad/s, duration: 10 s}},
                                                    {stop: {duration: 60 s}}]}
    """, "short.yaml"))
    rec, _ = simulate_procedure(proc, seed=3, sigma_f=2e-3, sigma_w=5e-4)
    write_recording(tmp_path / "run", rec.meta, rec.t, rec.accel, rec.gyro, rec.segments)
    spec = load_spec(write(tmp_path, ISSUE_SPEC.replace(
        "noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}", "noise: {from: run}")))
    assert spec.noise.source.startswith("run ")
    # 12000 stop samples per channel: the density estimate is within a few per cent
    np.testing.assert_allclose(spec.noise.accelerometer, 2e-4, rtol=0.05)
    np.testing.assert_allclose(spec.noise.gyroscope, 5e-5, rtol=0.05)
    with pytest.raises(SpecError, match=r"spec.yaml:2: noise.from: cannot take the noise from nowhere"):
        load_spec(write(tmp_path, ISSUE_SPEC.replace(
            "noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}", "noise: {from: nowhere}")))


def test_a_procedures_planned_section_is_validated(tmp_path):
    base = """\
        format: benchctl-procedure/1
        name: p
        sample_rate: 100 Hz
        mountings:
          - {name: x, axis: +x, prompt: p, steps: [{spin: {rate: 2 rad/s, duration: 10 s}}]}
        planned:
          noise: {accelerometer: 2e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}
          targets: {gyroscope: {scale: 2e-6}}
          remount: 1 min
    """
    proc = load_procedure(write(tmp_path, base, "p.yaml"))
    assert proc.planned.remount_s == 60 and proc.planned.targets[0].key == "targets.gyroscope.scale"
    np.testing.assert_allclose(proc.planned.noise.per_sample(100.0)[0], 2e-3)
    with pytest.raises(ProcedureError, match=r"p.yaml:8: planned.targets.gyroscope.scale: expected a ratio"):
        load_procedure(write(tmp_path, base.replace("scale: 2e-6", "scale: 2e-6 rad/s"), "p.yaml"))
    with pytest.raises(ProcedureError, match=r"p.yaml:7: planned.noise.from: unknown key 'from'"):
        load_procedure(write(tmp_path, base.replace("noise: {accelerometer", "noise: {from: r, accelerometer"),
                             "p.yaml"))

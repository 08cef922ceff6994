"""The experiment model (benchctl/calib/experiment.py): one description of a run or plan for every solver."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from benchctl.calib import experiment as ex
from benchctl.procedure import load_procedure
from benchctl.simulate import simulate_procedure

ROOT = Path(__file__).resolve().parents[1]


def test_recording_segments_samples_and_site():
    proc = load_procedure(ROOT / "procedures" / "eol-short.yaml")
    rec, _ = simulate_procedure(proc, seed=3, earth_rate=True)
    exp = ex.as_experiment(rec)
    assert ex.as_experiment(exp) is exp
    assert exp.mountings == rec.mountings
    assert [s.kind for s in exp.segments] == [s.kind for s in rec.segments]
    for seg, rseg in zip(exp.segments, rec.segments):
        sl = rec.segment_samples(rseg)
        assert seg.samples == sl and seg.n == sl.stop - sl.start
        t, f, w = exp.samples(seg)
        assert np.shares_memory(f, rec.accel) and np.array_equal(t, rec.t[sl])
    assert exp.mounting_samples(2) == rec.mounting_samples(2)
    assert exp.site.earth_rate and exp.site.shaft == "horizontal"
    # the Earth rate in ENU at the site's latitude, and in the stand frame consistent with it
    lat = np.radians(rec.site.latitude_deg)
    assert np.allclose(exp.site.earth_rate_nav(), ex.EARTH_RATE_RAD_S * np.array([0, np.cos(lat), np.sin(lat)]))
    C_ns = ex.stand_to_nav(exp.site.shaft_azimuth_deg, np.sin(0.01))
    assert np.allclose(C_ns.T @ C_ns, np.eye(3)) and np.isclose(np.linalg.det(C_ns), 1.0)
    assert np.allclose(exp.site.u_s(0.01), C_ns.T @ exp.site.earth_rate_nav())
    exp.require_turntable("test")  # stops and spins about a horizontal shaft: accepted


def test_site_defaults_and_mappings():
    assert ex.site_of(SimpleNamespace(site=None)) == ex.SiteGeometry()
    site = ex.site_of({"site": {"gravity_m_s2": 9.8, "shaft": "vertical"}})
    assert site.gravity == 9.8 and site.shaft == "vertical" and not site.earth_rate
    with pytest.raises(ValueError, match="site.shaft"):
        ex.site_of({"site": {"shaft": "diagonal"}})


def _duck(segments, shaft="horizontal", table=None):
    t = np.arange(0, 30, 0.01)
    return SimpleNamespace(t=t, accel=np.zeros((t.size, 3)), gyro=np.zeros((t.size, 3)), segments=segments,
                           site={"gravity": 9.81, "shaft": shaft}, sample_rate_hz=100.0, table=table)


def test_poses_rotations_and_refusals():
    segs = [{"kind": "pose", "start": 0.0, "end": 10.0},
            {"kind": "rotation", "start": 10.0, "end": 13.0, "angle": 2 * np.pi, "axis": (0.0, 0.0, 1.0)},
            {"kind": "pose", "start": 13.0, "end": 20.0}]
    exp = ex.as_experiment(_duck(segs))
    assert exp.mountings == []
    rot = exp.segments[1]
    assert rot.angle == 2 * np.pi and np.array_equal(rot.axis, [0, 0, 1]) and rot.mounting is None
    # the +-1e-9 s tolerance of a duck-typed recording: the boundary sample belongs to both neighbours
    assert exp.segments[0].samples.stop - 1 == rot.samples.start
    with pytest.raises(ex.NotObservable, match="segment 1 .*pose.*multipos"):
        exp.require_turntable("spectral (fft)")
    vertical = ex.as_experiment(_duck([{"mounting": 1, "kind": "stop", "start": 0.0, "end": 10.0}], "vertical"))
    with pytest.raises(ex.NotObservable, match="vertical"):
        vertical.require_turntable("spectral (fft)")


def test_table_feedback_angle_unwrapped():
    tt = np.arange(0, 30, 0.1)
    angle = np.mod(0.5 * tt, 2 * np.pi)  # a wrapped feedback angle
    table = np.column_stack([tt, angle, np.full(tt.size, 0.5)])
    exp = ex.as_experiment(_duck([{"mounting": 1, "kind": "stop", "start": 20.0, "end": 25.0}], table=table))
    assert np.isclose(exp.segments[0].table_angle, 0.5 * 20.0)
    assert exp.table_angle_at(np.array([40.0])) is None  # outside the feedback


def test_procedure_plan_timeline():
    proc = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
    exp = ex.experiment_from_procedure(proc)
    assert exp.planned and exp.mountings == [1, 2, 3]
    assert [exp.mounting_axes[m] for m in exp.mountings] == [m.axis for m in proc.mountings]
    steps = [s for m in proc.mountings for s in m.steps]
    assert [s.kind for s in exp.segments] == [s.kind for s in steps]
    for seg, step in zip(exp.segments, steps):
        assert seg.n == round(step.duration_s * proc.sample_rate_hz)
        assert np.isclose(seg.end - seg.start, step.duration_s)
        assert len(exp.sample_times(seg)) == seg.n
    # the table angle follows the ramps: a spin's hold starts after the ramp and settle turned the table
    spin = next(s for s in exp.segments if s.kind == "spin")
    step = steps[spin.index]
    ramp = 0.5 * step.rate_rad_s * step.rate_rad_s / step.accel_rad_s2
    assert np.isclose(spin.table_angle, ramp + step.rate_rad_s * step.settle_s)

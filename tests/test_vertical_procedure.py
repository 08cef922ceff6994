"""A procedure for a table turning about the vertical (``site: {shaft: vertical}``): check and crlb bound it
with the multi-position model (each stop a pose, the table's angle feedback giving every turn), a plan that
cannot calibrate is refused in words, and run refuses it by name (no station drives a vertical table yet)."""

import numpy as np

from benchctl.calib.crlb import check_plan
from benchctl.cli import main
from benchctl.procedure import ProcedureError, load_procedure

HEAD = """format: benchctl-procedure/1
name: vertical
sample_rate: 100 Hz
site: {gravity: 9.81, shaft: vertical}
defaults: {accel: 2 rad/s^2, settle: 1 s}
mountings:
"""
STEPS = ("[{stop: {duration: 4 s}}, {spin: {rate: 2 rad/s, duration: 3 s}}, {stop: {duration: 4 s}}, "
         "{spin: {rate: -2 rad/s, duration: 3 s}}, {stop: {duration: 4 s}}]")
ANY = (None,) * 6  # mountings without a nominal axis: the bound draws them (its seed), none along an IMU axis


def _procedure(tmp_path, axes, steps=STEPS, head=HEAD):
    text = head + "".join(f"  - {{name: 'm{i}', {f'axis: {a!r}, ' if a else ''}prompt: p, steps: {steps}}}\n"
                          for i, a in enumerate(axes))
    (tmp_path / "v.yaml").write_text(text)
    return tmp_path / "v.yaml"


def test_check_and_crlb_bound_a_vertical_table(tmp_path, capsys):
    path = _procedure(tmp_path, ANY)
    proc = load_procedure(path)
    assert proc.site["shaft"] == "vertical"
    result = check_plan(proc)
    assert result.problems[0].startswith("Bound of the multi-position model (vertical shaft")
    assert result.ok and all(np.isfinite(v) for tri in result.J.values() for v in tri.values())
    # the bound scales with the noise (a bound, not a constant), and is the one crlb prints
    loud = check_plan(proc, sigma_f=2e-3, sigma_w=2e-3)
    assert np.isclose(loud.J["gyroscope"]["J1"], 2 * result.J["gyroscope"]["J1"], rtol=1e-6)
    assert main(["crlb", str(path)]) == 0
    out = capsys.readouterr().out
    assert "multi-position model: vertical shaft" in out and "unobservable" not in out
    assert main(["check", str(path)]) == 0
    assert "vertical shaft" in capsys.readouterr().out


def test_a_vertical_plan_that_cannot_calibrate_is_refused_in_words(tmp_path, capsys):
    """Two mountings (+z and -z up): the accelerometer's x and y and the gyro's horizontal axes are not
    determined; check exits 2 naming what is missing, crlb exits 1."""
    path = _procedure(tmp_path, ("+z", "-z"))
    result = check_plan(load_procedure(path))
    assert not result.ok and "the poses do not determine the accelerometer" in result.problems[1]
    assert main(["check", str(path)]) == 2
    assert main(["crlb", str(path)]) == 2  # the plan cannot calibrate: refused as bad input
    capsys.readouterr()


def test_bad_shaft_refused_and_run_refuses_vertical_by_name(tmp_path, capsys):
    path = _procedure(tmp_path, ANY, head=HEAD.replace("shaft: vertical", "shaft: sideways"))
    try:
        load_procedure(path)
        raise AssertionError("accepted shaft: sideways")
    except ProcedureError as exc:
        assert "site.shaft" in str(exc) and "'horizontal' or 'vertical'" in str(exc)
    path = _procedure(tmp_path, ANY)
    assert main(["run", str(path), "--yes", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "site.shaft: vertical" in err and "benchctl import" in err

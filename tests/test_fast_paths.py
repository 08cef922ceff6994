"""The fast paths of issue 15 give what the slow ones gave: the bound's Halton draws, the recording reader."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from benchctl.calib.crlb import halton


@pytest.mark.parametrize("d", [1, 3, 6, 25])
def test_halton_is_scipys_unscrambled_sequence(d):
    from scipy.stats import qmc

    n = 1000
    assert np.array_equal(halton(n, d), qmc.Halton(d=d, scramble=False).random(n))


# ------------------------------------------------------------------------------------------ recording reader
def _adversarial_doubles(rng, n):
    """Finite doubles over every exponent (random bit patterns), subnormals, the extremes, and values written
    with 17 significant digits or fewer (shortest repr), so that every rounding path of a parser is taken."""
    bits = rng.integers(0, 2**63 - 1, size=n, dtype=np.int64, endpoint=False)
    x = bits.view(np.float64)
    x = x[np.isfinite(x)]
    tiny = np.array([5e-324, -5e-324, 2.2250738585072014e-308, 2.225073858507201e-308, 1.7976931348623157e308,
                     -1.7976931348623157e308, 0.0, -0.0, 0.1, 0.3, 1 / 3, 9007199254740993.0, 2.0**-1074 * 3])
    return np.concatenate([x, tiny, rng.standard_normal(n // 4) * 10.0 ** rng.integers(-30, 30, n // 4)])


def _write_run(tmp_path, cols: dict, fmt=repr):
    from benchctl.recording import FORMAT

    n = len(next(iter(cols.values())))
    t = np.arange(n) / 100.0
    (tmp_path / "run.yaml").write_text(f"format: {FORMAT}\nsample_rate_hz: 100\nsegments: []\n")
    names = ["t", "ax", "ay", "az", "gx", "gy", "gz", *cols]
    body = [t] + [np.zeros(n)] * 6 + list(cols.values())
    with open(tmp_path / "imu.csv", "w") as fh:
        fh.write(",".join(names) + "\n")
        fh.writelines(",".join(fmt(float(v)) for v in row) + "\n" for row in zip(*body))
    return tmp_path


@pytest.mark.parametrize("fmt", [repr, "{:.17g}".format])
def test_reader_is_bit_exact_with_and_without_pyarrow(tmp_path, monkeypatch, fmt):
    pytest.importorskip("pyarrow")
    from benchctl import recording

    rng = np.random.default_rng(15)
    x = _adversarial_doubles(rng, 20_000)
    run = _write_run(tmp_path, {"temp": x}, fmt)
    fast = recording.read_recording(run, segments_required=False)
    expected = np.array([float(fmt(float(v))) for v in x])
    assert np.array_equal(fast.extra["temp"].view(np.int64), expected.view(np.int64))
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if the extra were not installed: numpy's path
    assert recording._read_numbers_arrow(run / "imu.csv", 8) is None
    slow = recording.read_recording(run, segments_required=False)
    for name in ("t", "accel", "gyro"):
        assert np.array_equal(getattr(fast, name).view(np.int64), getattr(slow, name).view(np.int64))
    assert np.array_equal(fast.extra["temp"].view(np.int64), slow.extra["temp"].view(np.int64))


@pytest.mark.parametrize("line, message", [
    ("0.02,1,2,3,4,5,6,7\n", "imu.csv:4: expected 7 comma-separated values (as in the header: t, ax, ay, az, "
                             "gx, gy, gz), got 8"),
    ("0.02,1,2,3,4,5\n", "imu.csv:4: expected 7 comma-separated values (as in the header: t, ax, ay, az, gx, gy, "
                         "gz), got 6"),
    ('0.02,"1",2,3,4,5,6\n', "imu.csv:4, column 2 (ax): expected a number, got '\"1\"'"),
    ("0.02,,2,3,4,5,6\n", "imu.csv:4, column 2 (ax): expected a number, got ''"),
    ("0.02,nan,2,3,4,5,6\n", "imu.csv:4, column 2 (ax): expected a finite number, got nan"),
    ("0.02,1e999,2,3,4,5,6\n", "imu.csv:4, column 2 (ax): expected a finite number, got inf"),
    ("0.005,1,2,3,4,5,6\n", "imu.csv:4, column 1 (t): t = 0.005 s is not after"),
])
@pytest.mark.parametrize("arrow", [True, False])
def test_reader_errors_do_not_depend_on_pyarrow(tmp_path, monkeypatch, line, message, arrow):
    from benchctl.recording import FORMAT, RecordingError, read_recording

    if arrow:
        pytest.importorskip("pyarrow")
    else:
        monkeypatch.setitem(sys.modules, "pyarrow", None)
    (tmp_path / "run.yaml").write_text(f"format: {FORMAT}\nsample_rate_hz: 100\nsegments: []\n")
    (tmp_path / "imu.csv").write_text("t,ax,ay,az,gx,gy,gz\n0.0,1,2,3,4,5,6\n0.01,1,2,3,4,5,6\n" + line)
    with pytest.raises(RecordingError) as err:
        read_recording(tmp_path)
    assert message in str(err.value)


# ------------------------------------------------------------------------------------------ once per run
def test_a_runs_methods_share_the_fft_and_give_what_they_give_alone(monkeypatch):
    """The runner's auto + fft (SharedWork): the same bits as two separate solves, with one FFT feature
    extraction, one noise analysis and one G-free polish instead of two each."""
    from pathlib import Path

    from benchctl.calib import fft, noise
    from benchctl.procedure import load_procedure
    from benchctl.simulate import simulate_procedure
    from benchctl.solve import SharedWork, solve_recording

    proc = load_procedure(Path(__file__).resolve().parents[1] / "procedures" / "paper-T40.yaml")
    recording, _ = simulate_procedure(proc, seed=3)
    alone = [solve_recording(recording, m) for m in ("auto", "fft")]
    calls = {"polish": 0, "features": 0, "noise": 0}
    for name, module, attr in (("polish", fft, "_polish"), ("features", fft, "extract_features"),
                               ("noise", noise, "analyse_noise")):
        def counted(*a, _f=getattr(module, attr), _n=name, **k):
            calls[_n] += 1
            return _f(*a, **k)
        monkeypatch.setattr(module, attr, counted)
    shared = SharedWork()
    together = [solve_recording(recording, m, shared=shared) for m in ("auto", "fft")]
    assert calls == {"polish": 2, "features": 1, "noise": 1}  # alone: 3, 2 and 2
    for a, b in zip(alone, together):
        for name in ("S_f", "b_f", "S_w", "b_w", "covariance"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.extra["pipeline" if "pipeline" in a.extra else "feature_chi2"] == \
            b.extra["pipeline" if "pipeline" in b.extra else "feature_chi2"]

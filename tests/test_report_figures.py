"""report.html as an engineer reads it: every figure (record, residuals, spectra, EKF history, Allan deviation,
limits, earlier calibrations) with axes, units and a caption, inline so the page needs no network; the
residuals that the figures show are the noise for a right calibration and not for a wrong one; and without
matplotlib the page is still written, with a note."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from benchctl import report_figures
from benchctl.calib.ekf import EstimateHistory, estimate_noise, solve_ekf
from benchctl.calib.fft import solve_fft
from benchctl.procedure import load_procedure
from benchctl.report import render_report, write_report
from benchctl.simulate import simulate_procedure
from benchctl.store import ResultStore

ROOT = Path(__file__).resolve().parents[1]
PAPER_T40 = load_procedure(ROOT / "procedures" / "paper-T40.yaml")

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def solved():
    rec, truth = simulate_procedure(PAPER_T40, seed=31)
    rec.meta["imu"] = {"serial": "SN-REPORT"}
    cal = solve_fft(rec)
    cal.imu = {"serial": "SN-REPORT"}
    history = EstimateHistory()
    solve_ekf(rec, history=history)
    return rec, truth, cal, history


def _figures(page: str) -> dict[str, str]:
    return {m.group(1): m.group(0) for m in re.finditer(r"<figure><h3>(.*?)</h3>.*?</figure>", page, re.S)}


def test_every_figure_with_axes_units_and_caption_and_no_network(solved, tmp_path):
    rec, truth, cal, history = solved
    with ResultStore(tmp_path / "results.sqlite") as store:  # two earlier calibrations of the same DUT
        store.add(cal, "PASS", "run-a")
        store.add(truth, "PASS", "run-b")
        earlier = store.history("SN-REPORT")
    verdicts = PAPER_T40.limits.evaluate(cal)
    path = write_report(tmp_path / "report.html", cal, verdicts, "PASS", rec, {"run": "x"}, (), truth,
                        limits=PAPER_T40.limits, ekf_history=history, earlier=earlier)
    page = path.read_text(encoding="utf-8")
    figures = _figures(page)
    assert set(figures) == {"Record, mounting 1", "Record, mounting 2", "Record, mounting 3", "Residuals over time",
                            "Residuals against the noise", "Spin spectra", "EKF estimates over time",
                            "Allan deviation of the stops", "Parameters against their limits",
                            "Earlier calibrations of this DUT"}
    units = {"Record, mounting 1": ["(m/s²)", "(rad/s)", "time (s"], "Residuals over time": ["(mm/s²)", "(mrad/s)"],
             "Residuals against the noise": ["density", "noise N(0"], "Spin spectra": ["frequency (Hz)",
                                                                                  "amplitude (m/s²)"],
             "EKF estimates over time": ["(ppm)", "(mg)", "(deg/h)", "time (s"],
             "Allan deviation of the stops": ["averaging time τ (s)", "Allan deviation (m/s²)"],
             "Parameters against their limits": ["ppm", "mrad", "deg/h"],
             "Earlier calibrations of this DUT": ["stored (UTC)", "(ppm)"]}
    for title, html in figures.items():
        caption = re.search(r"<figcaption>(.*?)</figcaption>", html, re.S).group(1)
        assert len(caption) > 80, title
        assert html.count("<svg") == 1, title
        for text in units.get(title, []):
            assert text in html, (title, text)
    # self-contained: nothing is fetched when the file opens
    assert not re.search(r"<script|<link|<img|src=\"http|href=\"http|url\(http", page)
    ids = re.findall(r'id="([^"]+)"', page)
    assert len(ids) == len(set(ids))  # the figures' SVG ids do not collide
    assert path.stat().st_size < 2_000_000


def test_residuals_are_the_noise_for_a_right_calibration_and_not_for_a_wrong_one(solved):
    rec, truth, cal, _ = solved
    sigma_f, sigma_w = estimate_noise(rec)
    res = report_figures.segment_residuals(truth, rec)
    f = np.concatenate([r["accel"] for r in res])
    w = np.concatenate([r["gyro"] for r in res])
    assert 0.9 < np.sqrt(np.mean(f ** 2)) / sigma_f < 1.1
    assert 0.9 < np.sqrt(np.mean(w ** 2)) / sigma_w < 1.1
    wrong = solve_fft(rec)
    wrong.S_w = wrong.S_w * (1 + 2e-3)  # 2000 ppm of gyro scale error: 4 mrad/s at 2 rad/s
    spins = [r for r in report_figures.segment_residuals(wrong, rec) if r["segment"].kind == "spin"]
    offsets = np.array([r["gyro"].mean() for r in spins])
    assert np.allclose(offsets, 2e-3 * 2.0, rtol=0.1)  # each spin's residual shows the error, not the noise


def test_without_matplotlib_the_page_is_written_with_a_note(solved, tmp_path, monkeypatch):
    rec, truth, cal, history = solved
    monkeypatch.setattr(report_figures, "available", lambda: False)
    path = write_report(tmp_path / "report.html", cal, (), None, rec, ekf_history=history)
    page = path.read_text(encoding="utf-8")
    assert "need matplotlib" in page and "benchctl[report]" in page and "<svg" not in page
    assert "accelerometer scale x" in page  # the tables are all there


def test_a_figure_that_fails_is_named_and_the_others_stay(solved, monkeypatch):
    rec, truth, cal, history = solved

    def broken(*args):
        raise RuntimeError("no spectrum today")

    monkeypatch.setattr(report_figures, "spectrum_figures", broken)
    for name in ("record_figures", "allan_figure", "ekf_history_figure", "limits_figure"):  # not needed here
        monkeypatch.setattr(report_figures, name, lambda *args, empty=[] if name == "record_figures" else None: empty)
    page = render_report(cal, recording=rec, ekf_history=history)
    assert "Spin spectra: not drawn (RuntimeError: no spectrum today)" in page
    assert set(_figures(page)) == {"Residuals over time", "Residuals against the noise"}
    assert page.count("not drawn") == 1

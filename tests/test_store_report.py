"""Results database and HTML report."""

import numpy as np

from benchctl.calib.model import Calibration
from benchctl.cli import main
from benchctl.store import ResultStore


def test_solve_writes_report_and_stores_result(tmp_path, capsys):
    run, db = tmp_path / "run", tmp_path / "results.sqlite"
    assert main(["simulate", "procedures/paper-T40.yaml", "--seed", "2", "--out", str(run)]) == 0
    assert main(["solve", str(run), "--store", str(db)]) == 0
    page = (run / "report.html").read_text()
    assert "SIM-0002" in page and "<svg" in page and "paper-T40" in page and "ppm" in page
    cal = Calibration.read(run / "calibration.yaml")
    with ResultStore(db) as store:
        history = store.history("SIM-0002")
        assert len(history) == 1
        assert np.array_equal(history[0].calibration.S_f, cal.S_f)
        assert history[0].run_dir == str(run)
        assert store.history("nobody") == []


def test_run_stores_its_result_beside_the_run_directory(tmp_path, capsys):
    run = tmp_path / "runs" / "eol"
    code = main(["run", "procedures/eol-short.yaml", "--yes", "--out", str(run), "--operator", "ci"])
    assert code in (0, 1), capsys.readouterr().err  # pass or fail on limits, never an error
    assert (run / "report.html").exists()
    cal = Calibration.read(run / "calibration.yaml")
    with ResultStore(tmp_path / "runs" / "results.sqlite") as store:
        (stored,) = store.history(cal.imu["serial"])
        assert stored.run_dir == str(run) and stored.verdict in ("PASS", "MARGINAL", "FAIL")
        assert np.array_equal(stored.calibration.b_w, cal.b_w)

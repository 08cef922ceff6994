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

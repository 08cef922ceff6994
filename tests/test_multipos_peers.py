"""The peers' public data (tests/data/peers, see its README for source and licence), imported with the importers'
defaults and solved with benchctl's (auto -> multipos): at least as good on the data as the peers' own tools.

Targets (shared/data/peers/README.md): imucal 2.6 leaves |mean calibrated f| at its six poses within 0.0006 m/s^2
of g = 9.81 and integrates each of its three rotations to 360.00 deg (within 0.01 deg); imu_tk scores RMS over its
38 poses of | |f| - g | = 0.00112 m/s^2 and 0.517 deg RMS between the gravity direction carried by the integrated
gyro from one pose to the next and the one measured there (g = 9.81744).
"""

from pathlib import Path

import numpy as np

from benchctl.calib.consistency import consistency_scores
from benchctl.importers import write_run
from benchctl.importers.imu_tk import read_imu_tk
from benchctl.importers.imucal import read_imucal
from benchctl.recording import read_recording
from benchctl.solve import solve_recording

PEERS = Path(__file__).parent / "data" / "peers"


def test_imucal_ferraris_session_at_least_as_good_as_imucal(tmp_path):
    data = read_imucal(PEERS / "example_ferraris_session.csv", PEERS / "example_ferraris_session_list.json", 102.4)
    rec = read_recording(write_run(data, tmp_path / "imucal"))
    cal = solve_recording(rec, "auto")
    assert cal.method == "multipos" and cal.extra["gyroscope_calibrated"]
    scores = consistency_scores(rec, cal, gravity=9.81)
    assert scores["poses"] == 6 and scores["pose_norm_max_m_s2"] <= 0.0006
    assert len(scores["rotations"]) == 3 and scores["rotation_max_error_deg"] <= 0.01
    # with sigmas: every parameter's, finite and positive
    for std in (cal.S_f_std, cal.b_f_std, cal.S_w_std, cal.b_w_std):
        assert std is not None and np.all(np.isfinite(std)) and np.all(std > 0)


def test_imu_tk_counts_at_least_as_consistent_as_imu_tk(tmp_path):
    data = read_imu_tk(PEERS / "xsens_acc.mat", PEERS / "xsens_gyro.mat")
    rec = read_recording(write_run(data, tmp_path / "imutk", gravity=9.81744))
    cal = solve_recording(rec, "auto")
    assert cal.method == "multipos" and cal.extra["gyroscope_calibrated"]
    scores = consistency_scores(rec, cal, gravity=9.81744)
    assert scores["poses"] == 38
    assert scores["pose_norm_rms_m_s2"] < 0.00112
    assert scores["transport_rms_deg"] < 0.517

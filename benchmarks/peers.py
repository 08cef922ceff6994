"""benchctl beside the peers on their own public example data (tests/data/peers, sources and licences there).

imucal: its example Ferraris session is imported (``benchctl import imucal``), solved with benchctl's defaults
(``benchctl solve RUN``), and imucal 2.6 itself (extra ``bench``) calibrates the same session with its
FerrarisCalibration as its example does. Both results are scored on the section list's own intervals, by the
same function (benchctl.calib.consistency): | |mean calibrated f| - g | at the six poses (g = 9.81 m/s^2, imucal's
default) and each listed rotation's integrated calibrated rate (trapezoid rule) against 360 deg.

imu_tk: its example data is imported as raw counts (``benchctl import imu-tk --rest 50 --gravity 9.81744``, the
example app's settings), solved with the defaults and scored on its 38 poses: RMS of | |f| - g | and RMS angle
between the gravity direction carried by the integrated gyro from one pose to the next and the one measured
there; beside imu_tk's figures for its own result (tests/data/peers/README.md; imu_tk is C++ with Ceres and is
not built here).

    .venv/bin/pip install -e '.[bench]' && .venv/bin/python benchmarks/peers.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PEERS = ROOT / "tests" / "data" / "peers"
SESSION, SECTIONS = PEERS / "example_ferraris_session.csv", PEERS / "example_ferraris_session_list.json"
ACC, GYRO = PEERS / "xsens_acc.mat", PEERS / "xsens_gyro.mat"
RATE_IMUCAL = 102.4
G_IMUCAL, G_IMU_TK = 9.81, 9.81744
IMU_TK_PUBLISHED = {"pose_norm_rms_m_s2": 0.00112, "transport_rms_deg": 0.517}


def _benchctl(*argv: str) -> None:
    """A benchctl command in this process, its console output kept out of the table (shown if it fails)."""
    from benchctl.cli import main

    console = io.StringIO()
    with contextlib.redirect_stdout(console):
        code = main(list(argv))
    if code != 0:
        raise SystemExit(f"{console.getvalue()}benchctl {' '.join(argv)}: exit {code}")


def imucal_reference():
    """imucal's own FerrarisCalibration of its session, as benchctl's model (for the shared scoring)."""
    import imucal
    import pandas as pd
    from imucal import FerrarisCalibration, ferraris_regions_from_section_list

    from benchctl.exporters.imucal_json import from_imucal

    data = pd.read_csv(SESSION)
    sections = pd.DataFrame.from_dict(json.loads(SECTIONS.read_text()), orient="index")
    regions = ferraris_regions_from_section_list(data, sections)
    start = time.perf_counter()
    info = FerrarisCalibration(grav=G_IMUCAL).compute(regions, sampling_rate_hz=RATE_IMUCAL, from_acc_unit="m/s^2",
                                                      from_gyr_unit="deg/s")
    seconds = time.perf_counter() - start
    doc = from_imucal(json.loads(info.to_json()), Path("imucal"))
    return doc.cal, f"imucal {imucal.__version__} FerrarisCalibration", seconds


def solve_defaults(run: Path):
    """``benchctl solve RUN`` with its defaults; the calibration it wrote and the method ``auto`` chose."""
    from benchctl.calib.model import Calibration

    start = time.perf_counter()
    _benchctl("solve", str(run))
    seconds = time.perf_counter() - start
    cal = Calibration.read(run / "calibration.yaml")
    return cal, f"benchctl solve ({cal.method})", seconds


def _fmt(x, digits=".5f"):
    return "-" if x is None else format(x, digits)


def imucal_table(work: Path) -> list[str]:
    from benchctl.calib.consistency import consistency_scores
    from benchctl.recording import read_recording

    run = work / "imucal"
    _benchctl("import", "imucal", str(SESSION), "--sections", str(SECTIONS), "--rate", str(RATE_IMUCAL),
              "--out", str(run))  # the segments: the section list's own intervals
    scoring = read_recording(run)
    results = [imucal_reference(), solve_defaults(run)]
    scores = [consistency_scores(scoring, cal, gravity=G_IMUCAL) for cal, _, _ in results]
    names = [name for _, name, _ in results]
    listed_sections = json.loads(SECTIONS.read_text())
    sections = sorted(listed_sections, key=lambda k: listed_sections[k]["start"])  # the scores are in time order
    lines = [f"imucal's example session (6 poses, 3 turns of -360 deg; g = {G_IMUCAL} m/s^2; scored on the section "
             "list's intervals)", "",
             "| | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    poses = [s for s in sections if not s.endswith("_rot")]
    for i, name in enumerate(poses):
        lines.append(f"| {name}: \\|mean f\\| - g (m/s^2) | "
                     + " | ".join(f"{s['pose_norm_error_m_s2'][i]:+.5f}" for s in scores) + " |")
    lines.append("| largest \\|\\|mean f\\| - g\\| over the 6 poses (m/s^2) | "
                 + " | ".join(_fmt(s["pose_norm_max_m_s2"]) for s in scores) + " |")
    rots = [s for s in sections if s.endswith("_rot")]
    for i, name in enumerate(rots):
        lines.append(f"| {name}: integrated rate (deg) | "
                     + " | ".join(f"{s['rotations'][i]['integrated_deg']:.4f}" for s in scores) + " |")
    lines.append("| largest \\|integrated - 360\\| (deg) | "
                 + " | ".join(_fmt(s["rotation_max_error_deg"], ".4f") for s in scores) + " |")
    for name in rots:  # imucal's own rule: sum of the samples [start, end) / rate (its fit makes this -360 exactly)
        start, end = listed_sections[name]["start"], listed_sections[name]["end"]
        angles = [np.degrees(np.linalg.norm(cal.apply(scoring.accel[start:end], scoring.gyro[start:end])[1]
                                            .sum(axis=0) / RATE_IMUCAL)) for cal, _, _ in results]
        lines.append(f"| {name}: integrated by imucal's rule, sum / rate over [start, end) (deg) | "
                     + " | ".join(f"{a:.4f}" for a in angles) + " |")
    lines.append("| solve time (s) | " + " | ".join(f"{sec:.2f}" for _, _, sec in results) + " |")
    cal = results[1][0]
    if cal.S_w_std is not None:
        lines += ["", f"benchctl's own 1-sigma: gyro scale {_fmt(float(np.mean(np.diag(cal.S_w_std))) * 1e6, '.0f')} "
                      f"ppm, accelerometer scale {_fmt(float(np.mean(np.diag(cal.S_f_std))) * 1e6, '.0f')} ppm "
                      "(mean over the axes)"]
    return lines


def imu_tk_table(work: Path) -> list[str]:
    from benchctl.calib.consistency import consistency_scores
    from benchctl.recording import read_recording

    run = work / "imu_tk"
    _benchctl("import", "imu-tk", str(ACC), str(GYRO), "--rest", "50", "--gravity", str(G_IMU_TK), "--out", str(run))
    cal, name, seconds = solve_defaults(run)
    s = consistency_scores(read_recording(run), cal, gravity=G_IMU_TK)
    return [f"imu_tk's example data (Xsens, raw counts, {s['poses']} poses; g = {G_IMU_TK} m/s^2)", "",
            f"| | imu_tk (its example app; published) | {name} |", "|---|---:|---:|",
            f"| RMS \\| \\|f\\| - g \\| over the poses (m/s^2) | {IMU_TK_PUBLISHED['pose_norm_rms_m_s2']:.5f} | "
            f"{_fmt(s['pose_norm_rms_m_s2'])} |",
            f"| RMS gravity direction carried to the next pose (deg) | {IMU_TK_PUBLISHED['transport_rms_deg']:.3f} | "
            f"{_fmt(s['transport_rms_deg'], '.3f')} ({len(s['transport_angle_deg'])} motions) |",
            f"| solve time (s) | - | {seconds:.2f} |"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--keep", metavar="DIR", help="keep the imported runs and calibrations in DIR")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        lines = imucal_table(work) + [""] + imu_tk_table(work)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

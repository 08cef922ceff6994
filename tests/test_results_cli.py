"""``benchctl results``: list/show/history/export in table, JSON and CSV; control charts (a shift in one
parameter is flagged in that parameter alone); the self-check flags its reference IMU's drift and a missed
schedule; a run whose database is down keeps its verdict and its result in the outbox, ``results sync``
delivers it once."""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import re

import numpy as np
import pytest

from benchctl.calib.model import Calibration
from benchctl.cli import main
from benchctl.control import parameters, parse_time, self_check
from benchctl.store import ResultStore, result_record

from test_store import calibration  # noqa: F401 - the module fixture (one real FFT result)


@pytest.fixture
def line_db(tmp_path, calibration):
    """24 results of station A (the gyro x scale steps up by 5000 ppm after the 16th: far beyond the spread)
    and 4 of station B, one a day; the reference IMU REF on station A every 4th day drifts in its accelerometer
    bias from its 5th calibration on."""
    rng = np.random.default_rng(0)
    db = str(tmp_path / "results.sqlite")
    start = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(days=30)

    def unit(serial, station):
        """A copy of the one result with every parameter spread by 1e-4 (a fleet of units)."""
        cal = Calibration.from_dict(calibration.to_dict(), "copy")
        for name in ("S_f", "b_f", "S_w", "b_w"):
            value = getattr(cal, name)
            setattr(cal, name, value + 1e-4 * rng.standard_normal(value.shape))
        cal.imu = {"serial": serial}
        cal.source["station"] = {"id": station}
        return cal

    with ResultStore(db) as store:
        for day in range(28):
            station = "A" if day < 24 else "B"
            cal = unit(f"D{day:02d}", station)
            if 16 <= day < 24:
                cal.S_w[0, 0] += 5e-3
            when = (start + _dt.timedelta(days=day)).isoformat().replace("+00:00", "Z")
            store.add_record(result_record(cal, "FAIL" if day == 3 else "PASS", f"runs/{day}", created_at=when))
            if day % 4 == 0 and station == "A":
                ref = unit("REF", "A")
                ref.b_f[2] += 0.02 if day >= 16 else 0.0
                store.add_record(result_record(ref, "PASS", f"runs/ref{day}", created_at=when))
    return db


def test_list_show_history_export(line_db, capsys):
    assert main(["results", "list", "--store", line_db, "--station", "B"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["id", "created_at", "dut", "station", "position", "procedure", "verdict", "method"]
    assert [line.split()[2] for line in out[1:-1]] == ["D24", "D25", "D26", "D27"] and out[-1] == "(4 results)"
    assert main(["results", "list", "--store", line_db, "--json", "--dut", "D03"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["verdict"] == "FAIL" and row["station"] == "A"
    assert main(["results", "show", str(row["id"]), "--store", line_db]) == 0
    assert "D03" in capsys.readouterr().out
    assert main(["results", "history", "--store", line_db, "--dut", "REF", "--csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(rows) == 6 and float(rows[-1]["accelerometer.bias_z"]) - float(rows[0]["accelerometer.bias_z"]) > 0.019
    since = (_dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(days=5)).date().isoformat()
    assert main(["results", "export", "--store", line_db, "--since", since]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert {r["dut"] for r in rows} <= {"D25", "D26", "D27"} and "gyroscope.misalign_zy" in rows[0]
    assert main(["results", "show", "999", "--store", line_db]) == 2


def test_chart_flags_the_shifted_parameter_and_shows_yield(line_db, tmp_path, capsys):
    page = tmp_path / "charts.html"
    station = tmp_path / "a.yaml"  # the reference IMU and its baseline from the station file
    station.write_text(f"format: benchctl-station/1\nid: A\nsimulated: {{}}\nstore: {line_db}\n"
                       "self_check: {reference: REF, every_days: 30, baseline: 4}\n")
    assert main(["results", "chart", "--station-file", str(station), "--out", str(page), "--baseline", "12"]) == 0
    text = page.read_text()
    assert text.count("<svg") == 24 + 24 + 1  # every parameter of station A, of its reference IMU, the yield
    assert "<script" not in text and "http" not in text.split("<svg", 1)[0]  # self-contained
    # station A: the gyro x scale step is flagged at each of the 8 shifted results
    station_a = text.split("<h2>Station A</h2>")[1].split("<h2>")[0]
    assert "gyroscope.scale_x [ppm]  8 signalled" in station_a
    counts = sorted(int(n) for n in re.findall(r"\[[a-z/^0-9]+\]  (\d+) signalled", station_a))
    # The 23 unshifted parameters, 12 judged results each: every rule signals an in-control result with
    # probability 0.27 % or less, the baseline's own error counted; in a simulation of 2000 such stations
    # (benchmarks/line_rules.py) more than 10 signals in all came in 0.3 % of them.
    assert counts[-1] == 8 and sum(counts[:-1]) <= 10, counts
    # the reference IMU apart: its bias drift in its own section, not in the station's DUTs
    reference = text.split("<h2>Self-check: reference IMU REF on A</h2>")[1].split("<h2>")[0]
    assert "accelerometer.bias_z [m/s^2]  2 signalled" in reference
    assert "accelerometer.bias_z [m/s^2]" in station_a and "bias_z [m/s^2]  " not in station_a.replace(
        "gyroscope.bias_z [rad/s]", "")
    # yield of station A: its 24 DUTs and the 6 reference calibrations, one FAIL
    assert "<td>A</td><td>30</td><td>29</td><td>0</td><td>1</td><td>96.7%</td>" in text


def test_selfcheck_flags_drift_and_a_missed_schedule(line_db, tmp_path, capsys):
    assert main(["results", "selfcheck", "--store", line_db, "--station", "A", "--reference", "REF",
                 "--baseline", "4", "--every-days", "30"]) == 1
    out = capsys.readouterr().out
    assert "FLAGGED accelerometer.bias_z" in out and "OUT OF CONTROL since" in out
    assert "(beyond at +0.0" in out and "2 judged by the run rules" in out and "at most 0.01" in out
    with ResultStore(line_db) as store:
        refs = store.query(station="A", dut="REF")
    check = self_check(refs[:4], "REF", every_days=30, baseline=4)  # before the drift: in control
    assert check["in_control"] and check["n"] == 4
    late = self_check(refs[:4], "REF", every_days=2, baseline=4)  # its last calibration 18 days ago
    assert late["overdue"] and not late["in_control"] and not late["flagged"]
    # the station file's schedule and rules; --since sets the limits again (after a repair)
    station = tmp_path / "a.yaml"
    station.write_text(f"format: benchctl-station/1\nid: A\nsimulated: {{}}\nstore: {line_db}\n"
                       "self_check: {reference: REF, every_days: 30, baseline: 4, false_alarm: 0.001}\n")
    assert main(["results", "selfcheck", "--station-file", str(station), "--json"]) == 1
    check = json.loads(capsys.readouterr().out)
    assert check["false_alarm"] == 0.001 and check["baseline"] == 4
    assert [f["parameter"] for f in check["flagged"]] == ["accelerometer.bias_z"]
    assert check["flagged"][0]["first_rules"] == ["beyond"] and check["flagged"][0]["signals"] == 2
    since = refs[2].created_at[:19]
    assert main(["results", "selfcheck", "--station-file", str(station), "--since", since]) == 0
    assert "IN CONTROL" in capsys.readouterr().out.splitlines()[-1]


def test_run_start_warns_when_the_self_check_is_overdue_or_out_of_control(line_db):
    from benchctl.control import run_start_warning

    with ResultStore(line_db) as store:
        refs = store.query(dut="REF")
    last = parse_time(refs[-1].created_at)
    schedule = {"reference": "REF", "every_days": 7, "baseline": 4}
    # the last calibration 2 days ago and drifted (the fixture's bias step): out of control, not overdue
    warning = run_start_warning(line_db, "A", schedule, now=last + _dt.timedelta(days=2))
    assert warning["out_of_control"] and not warning["overdue"]
    assert "out of control since" in warning["message"] and "accelerometer.bias_z" in warning["message"]
    # the same 9 days later: overdue as well
    warning = run_start_warning(line_db, "A", schedule, now=last + _dt.timedelta(days=9))
    assert warning["overdue"] and "last calibrated 9.0 days ago (every 7 days)" in warning["message"]
    # station B has no reference calibration at all; with the drift's calibrations left out A is in control
    assert "has no calibration on station B yet" in run_start_warning(line_db, "B", schedule)["message"]
    in_control = {"reference": "REF", "every_days": 30, "baseline": 4}
    with ResultStore(line_db) as store:  # a copy of A's reference history without its last two
        rows = store.query(dut="REF")[:4]
    db2 = line_db.replace("results.sqlite", "early.sqlite")
    with ResultStore(db2) as store:
        for r in rows:
            store.add_record(result_record(r.calibration, r.verdict, r.run_dir, created_at=r.created_at))
    assert run_start_warning(db2, "A", in_control, now=parse_time(rows[-1].created_at)) is None


def test_run_with_its_database_down_keeps_the_verdict_then_sync_delivers_once(tmp_path, capsys):
    from test_runner import SHORT

    proc = tmp_path / "short-3.yaml"
    proc.write_text(SHORT)
    down = "postgresql://bench@/line?host=/nonexistent-benchctl&port=1"
    station = tmp_path / "sim.yaml"  # a station with a self-check schedule: the run says it cannot know it
    station.write_text("format: benchctl-station/1\nid: sim-A\nsimulated: {}\n"
                       "self_check: {reference: REF, every_days: 7}\n")
    run = tmp_path / "runs" / "r1"
    code = main(["run", str(proc), "--station", str(station), "--yes", "--json", "--out", str(run), "--store", down])
    events = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 0 and events[-1]["verdict"] == "PASS"
    (due,) = [e for e in events if e["event"] == "self_check_due"]
    assert due["level"] == "warning" and due["message"].startswith("self-check of station sim-A not known: ")
    assert [e["event"] for e in events[:2]] == ["run_start", "self_check_due"]
    (deferred,) = [e for e in events if e["event"] == "store_deferred"]
    assert deferred["level"] == "warning" and "outbox" in deferred["message"]
    outbox = tmp_path / "runs" / "outbox"
    assert len(list(outbox.glob("*.json"))) == 1
    db = str(tmp_path / "line.sqlite")
    for _ in range(2):  # a second sync finds nothing left to deliver
        assert main(["results", "sync", "--store", db, "--outbox", str(outbox)]) == 0
    assert "delivered 0 of 0" in capsys.readouterr().out.splitlines()[-1]
    with ResultStore(db) as store:
        (stored,) = store.query()
    assert stored.uid == deferred["uid"] and stored.run_dir == str(run) and stored.verdict == "PASS"
    assert parameters(stored.calibration)["gyroscope.scale_x"] == pytest.approx(0.0, abs=0.05)

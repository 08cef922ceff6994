"""Several IMUs per run (DESIGN.md section 8): four emulated MTis on one simulated fixture, each DUT in
RUN/<serial>/ calibrated against its own sim-truth; one IMU disconnected mid-run ends only its DUT as aborted, and
``--resume`` finishes it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from benchctl.calib.model import Calibration, normalised_errors
from benchctl.errors import EXIT_BENCH_FAULT, EXIT_PASS
from benchctl.interrupts import Interrupts
from benchctl.operators import AutoOperator
from benchctl.recording import read_recording
from benchctl.run_layout import dut_dirs, is_multi_run
from benchctl.runner import ResumeState, Runner, resume_info
from benchctl.station import build_station, load_station, simulated_station_config, StationError

from test_runner import Hook, _wait_at_rest, short_procedure  # noqa: F401 - the fixture

N_IMUS = 4


def _run_multi(procedure, run_dir, *, hook=None, resume=None, **sim):
    # 4 emulated MTis in one process: a lower virtual speed than the default 50 keeps them fed on a loaded host
    config = simulated_station_config(seed=5, imus=N_IMUS, speed=25, **sim)
    station = build_station(config, procedure.site, sample_rate_hz=procedure.sample_rate_hz)
    hook = hook or Hook()
    hook.station = station
    with station:
        runner = Runner(procedure, station, run_dir, operator=AutoOperator(), reporter=hook,
                        interrupts=Interrupts(), operator_name="test", resume=resume)
        result = runner.run()
        snapshot = _wait_at_rest(station)
    return result, snapshot, hook


def _assert_within_own_sigma(dut_dir):
    cal = Calibration.read(dut_dir / "calibration.yaml")
    truth = Calibration.read(dut_dir / "sim-truth.yaml")
    z = normalised_errors(cal, truth)
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.3 < rms < 2.0 and np.max(np.abs(z)) < 5.0, (dut_dir.name, rms, np.max(np.abs(z)))
    return cal, truth, rms


def test_four_imus_one_disconnected_aborts_only_its_dut_then_resume_finishes_it(tmp_path, short_procedure):
    run = tmp_path / "run"
    hook = Hook(2, lambda st: st.imus[2].emulator.disconnect())
    result, snapshot, _ = _run_multi(short_procedure, run, hook=hook)
    assert hook.fired and snapshot.idle and snapshot.rate_rad_s == 0.0
    # the IMU's own fault is the bench's (exit 3), for its DUT and so for the run; the others' verdicts stand
    assert result.status == "aborted" and result.exit_code == EXIT_BENCH_FAULT and result.resumable
    assert [d.exit_code for d in result.duts] == [EXIT_PASS, EXIT_PASS, EXIT_BENCH_FAULT, EXIT_PASS]
    assert [d.position for d in result.duts] == ["P1", "P2", "P3", "P4"]
    assert [d.status for d in result.duts] == ["complete", "complete", "aborted", "complete"], \
        [(d.position, d.message) for d in result.duts]
    assert "IMU" in result.duts[2].message
    # each DUT its own complete recording in RUN/<serial>/, the run's index, journal and table at the top
    assert is_multi_run(run)
    index = yaml.safe_load((run / "run.yaml").read_text())
    assert index["format"] == "benchctl-run/1" and index["status"] == "aborted"
    serials = [d["serial"] for d in index["duts"]]
    assert len(set(serials)) == N_IMUS and [d["dir"] for d in index["duts"]] == serials
    assert [d["completed_mountings"] for d in index["duts"]] == [[1, 2, 3], [1, 2, 3], [1], [1, 2, 3]]
    assert (run / "journal.jsonl").exists() and (run / "table.csv").exists()
    journal = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    aborted = [e for e in journal if e["event"] == "dut_aborted"]
    assert len(aborted) == 1 and aborted[0]["dut"] == serials[2] and aborted[0]["position"] == "P3"
    truths = []
    for i, serial in enumerate(serials):
        dut = run / serial
        rec = read_recording(dut)
        assert rec.meta["imu"]["serial"] == serial and rec.meta["imu"]["position"] == f"P{i + 1}"
        if i == 2:
            # its partial mounting 2 stays until a resume repeats that mounting
            assert rec.meta["status"] == "aborted" and rec.meta["progress"]["completed_mountings"] == [1]
            assert not (dut / "calibration.yaml").exists()
            continue
        assert [s.mounting for s in rec.segments] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
        assert rec.table is not None and rec.table[0, 0] > rec.t[0] - 5  # the DUT's table.csv on its IMU clock
        assert rec.meta["status"] == "complete" and rec.meta["result"]["verdict"] == "PASS"
        assert result.duts[i].verdict == "PASS" and (dut / "report.html").exists()
        cal, truth, _ = _assert_within_own_sigma(dut)
        truths.append(truth)
    # independent truths per IMU (not one IMU copied four times)
    assert not np.allclose(truths[0].S_f, truths[1].S_f, atol=1e-4)

    info = resume_info(run)
    assert info["duts"]["P3"]["completed"] == [0] and info["duts"]["P1"]["status"] == "complete"
    resumed, snapshot, hook2 = _run_multi(short_procedure, run, resume=ResumeState([], info["duts"]))
    assert resumed.exit_code == EXIT_PASS and resumed.status == "complete", resumed.message
    assert snapshot.idle and snapshot.rate_rad_s == 0.0
    # only the DUT that lacked mountings 2 and 3 recorded them again
    assert sum(e["event"] == "prompt" for e in hook2.events) == 2
    assert {e.get("dut") for e in hook2.events if e["event"] == "step_end"} == {serials[2]}
    rec = read_recording(run / serials[2])
    assert [s.mounting for s in rec.segments] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    _assert_within_own_sigma(run / serials[2])
    index = yaml.safe_load((run / "run.yaml").read_text())
    assert index["status"] == "complete" and [d["verdict"] for d in index["duts"]] == ["PASS"] * N_IMUS
    assert [p for p, _ in dut_dirs(run)] == ["P1", "P2", "P3", "P4"]


def test_station_file_lists_imus_with_positions(tmp_path):
    path = tmp_path / "line.yaml"
    path.write_text("""format: benchctl-station/1
id: line-3
imus:
  - {position: A, driver: xsens-serial, port: /dev/ttyUSB0}
  - {position: B, driver: xsens-serial, port: /dev/ttyUSB1}
on_imu_fault: abort-run
table: {driver: odrive-can, interface: virtual, channel: x}
""")
    config = load_station(path)
    assert config.multi and config.positions() == ["A", "B"] and config.on_imu_fault == "abort-run"
    assert config.describe()["imus"][1] == {"position": "B", "driver": "xsens-serial", "port": "/dev/ttyUSB1"}
    path.write_text(path.read_text().replace("position: B", "position: A"))
    with pytest.raises(StationError, match=r"line.yaml:5: imus\[1\].position: position 'A' is listed twice"):
        load_station(path)
    path.write_text("format: benchctl-station/1\nid: s\nsimulated: {imus: 9}\n")
    with pytest.raises(StationError, match=r"simulated.imus: expected the number of emulated IMUs, 1 to 8, got 9"):
        load_station(path)


def test_cli_run_with_two_imus_json_then_solve_each_dut(tmp_path, capsys):
    from benchctl.cli import main
    from test_runner import SHORT

    proc = tmp_path / "short-3.yaml"
    proc.write_text(SHORT)
    run = tmp_path / "run"
    code = main(["run", str(proc), "--imus", "2", "--yes", "--json", "--no-solve", "--out", str(run),
                 "--store", "none"])
    out = capsys.readouterr().out.splitlines()
    assert code == EXIT_PASS, out[-1]
    events = [json.loads(line) for line in out]
    result = events[-1]
    assert result["event"] == "result" and [d["position"] for d in result["duts"]] == ["P1", "P2"]
    assert all(d["status"] == "complete" for d in result["duts"])
    # every DUT's events carry its serial and position (the console and --json show each DUT's progress)
    steps = [e for e in events if e["event"] == "step_end"]
    assert {(e["position"], e["dut"]) for e in steps} == {(d["position"], d["serial"]) for d in result["duts"]}
    assert main(["solve", str(run)]) == 0
    text = capsys.readouterr().out
    for d in result["duts"]:
        assert f"== {d['position']}: {run / d['serial']}" in text
        _assert_within_own_sigma(run / d["serial"])

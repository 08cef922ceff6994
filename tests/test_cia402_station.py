"""A simulated run on the CiA 402 table (simulated: {table: cia402}): the runner drives the emulated drive
through the real driver over PDOs, and table.csv is the drive's own TPDO feedback."""

from __future__ import annotations

import time

import numpy as np
import yaml

from benchctl.errors import EXIT_PASS
from benchctl.interrupts import Interrupts
from benchctl.operators import AutoOperator
from benchctl.procedure import load_procedure
from benchctl.recording import read_recording
from benchctl.runner import Runner
from benchctl.station import build_station, simulated_station_config

from test_runner import SHORT as PROCEDURE  # three mountings of stop, spin at 2 rad/s, stop
from test_runner import Hook

RATE = 2.0  # the procedure's spin rate, rad/s


def test_a_run_on_the_cia402_table_records_the_tpdo_feedback(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(PROCEDURE)
    procedure = load_procedure(path)
    station = build_station(simulated_station_config(seed=2, table="cia402", speed=20), procedure.site,
                            sample_rate_hz=procedure.sample_rate_hz)
    run = tmp_path / "run"
    with station:
        result = Runner(procedure, station, run, operator=AutoOperator(), reporter=Hook(),
                        interrupts=Interrupts(), operator_name="test").run()
        drive = station.drive_emulator
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not (drive.state == "SWITCH ON DISABLED" and drive.rate_rad_s() == 0):
            time.sleep(0.01)
        assert drive.state == "SWITCH ON DISABLED" and drive.rate_rad_s() == 0.0  # ends stopped and disabled
        assert drive.tpdos_sent >= 2 * drive.syncs - 2 and drive.syncs > 100  # feedback by TPDO at every SYNC
        assert drive.host_silence_at_fault_s is None and drive.error_code == 0
    assert result.exit_code == EXIT_PASS, result.message
    assert yaml.safe_load((run / "run.yaml").read_text())["station"]["table"] == "cia402"
    rec = read_recording(run)
    t, angle, rate = rec.table.T
    quantum = 2 * np.pi / 65536  # one user unit/s of the drive's velocity actual, rad/s
    rows = 0
    for seg in rec.segments:
        inside = (t >= seg.start) & (t <= seg.end)
        assert inside.any()  # rows at the runner's polls: a loaded host polls a few times per segment
        rows += inside.sum()
        expected = RATE if seg.kind == "spin" else 0.0
        assert np.max(np.abs(rate[inside] - expected)) <= quantum  # the drive's own velocity actual
        # the position actual turns with it (unwrapped i32 user units, in table rad) and holds at the stops (its
        # times are when the TPDO arrived, which at 50x carry the host's latency jitter: no slope is checked)
        steps = np.diff(angle[inside])
        if seg.kind == "spin":  # (two SYNCs handled at one instant of a stalled host give equal samples)
            assert np.all(steps >= 0) and angle[inside][-1] - angle[inside][0] > 0.5 * RATE * np.ptp(t[inside])
        else:
            assert np.all(np.abs(steps) <= 2 * np.pi / 65536)
    assert rows >= 30

"""The runner as the operator meets it: no recording while the IMU is in the technician's hands, every Ctrl-C
answered at once (also at a prompt), an abort from another thread (the web page) taking the Ctrl-C safe path,
and the console's progress bar with the remaining bench time (plain lines when not a terminal)."""

from __future__ import annotations

import io
import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from benchctl.interrupts import Interrupts
from benchctl.operators import AutoOperator
from benchctl.procedure import load_procedure
from benchctl.recording import read_recording
from benchctl.reporters import ConsoleReporter, clock_text
from benchctl.errors import EXIT_ABORTED, EXIT_PASS
from benchctl.runner import Runner
from benchctl.station import build_station, simulated_station_config

from test_runner import SHORT as SHORT_12S

SHORT = SHORT_12S.replace("duration: 12 s", "duration: 5 s")  # nothing is solved here: short segments will do


class Events:
    def __init__(self, on_event=None):
        self.events, self.on_event = [], on_event

    def event(self, entry):
        self.events.append({**entry, "_mono": time.monotonic()})
        if self.on_event:
            self.on_event(entry)

    def progress(self, state):
        pass

    def close(self):
        pass


class WaitingOperator:
    """Takes ``wait_s`` of virtual time at every mounting prompt (a technician remounting the IMU)."""

    def __init__(self, clock, wait_s):
        self.clock, self.wait_s = clock, wait_s

    def confirm_mounting(self, index, total, mounting):
        self.clock.sleep(self.wait_s)
        return True

    def after_interrupt(self):
        return "abort"


@pytest.fixture
def short(tmp_path):
    path = tmp_path / "short-3.yaml"
    path.write_text(SHORT)
    return load_procedure(path)


def _run(procedure, run_dir, operator_of, reporter=None, interrupts=None):
    station = build_station(simulated_station_config(seed=5), procedure.site, sample_rate_hz=100.0)
    with station:
        runner = Runner(procedure, station, run_dir, operator=operator_of(station), reporter=reporter or Events(),
                        interrupts=interrupts or Interrupts(), solve=False)
        result = runner.run()
        deadline = time.monotonic() + 10
        snap = station.drive_emulator.snapshot()
        while snap.rate_rad_s != 0.0 and time.monotonic() < deadline:
            time.sleep(0.01)
            snap = station.drive_emulator.snapshot()
    return result, snap


def _journal(run_dir):
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]


def test_nothing_is_recorded_while_the_imu_is_remounted(tmp_path, short):
    """A minute of waiting at every prompt (a technician remounting the IMU): none of it is written; around each
    remounting only the ramp and settling before the first segment are, as after a wait of a second."""
    wait = 60.0
    run = tmp_path / "run"
    result, snap = _run(short, run, lambda st: WaitingOperator(st.clock, wait))
    assert result.exit_code == EXIT_PASS, result.message
    rec = read_recording(run)
    journal = _journal(run)
    paused = [e for e in journal if e["event"] == "recording_paused"]
    resumed = [e for e in journal if e["event"] == "recording_resumed"]
    assert len(paused) == len(resumed) == 3
    paused[0]["t"] = next(e["first_t"] for e in journal if e["event"] == "imu_streaming")  # paused from the start
    for number, (p, r) in enumerate(zip(paused, resumed), start=1):
        assert r["t"] - p["t"] > 0.9 * wait  # the wait passed on the IMU clock ...
        assert not ((rec.t > p["t"]) & (rec.t < r["t"])).any()  # ... and none of it is in imu.csv
        assert r["dropped_samples"] > 0  # read and dropped, not left to pile up in the driver
        first = min(s.start for s in rec.segments if s.mounting == number)
        # written between the pause and the mounting's first segment: the settling (1 s), and on a loaded host
        # the runner's lag; a wait that was written would put 6 000 samples here
        assert np.sum((rec.t > p["t"]) & (rec.t < first)) < 1000
    assert not any(e["event"] == "imu_gap" for e in journal)  # the pause is no gap


def test_ctrl_c_at_the_prompt_is_answered_at_once(tmp_path, short):
    """At the mounting prompt (operator waiting for the technician) a first Ctrl-C cuts the wait short: the
    journal and console say at once what it did and what the next one does; 'continue' asks again."""
    sent = {}

    class SlowTechnician:
        def __init__(self):
            self.calls = 0

        def confirm_mounting(self, index, total, mounting):
            self.calls += 1
            if self.calls == 1:
                sent["t"] = time.monotonic()
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(60.0)  # the Ctrl-C must cut this short
                raise AssertionError("the first Ctrl-C at the prompt did not interrupt the wait")
            return True

        def after_interrupt(self):
            return "continue"

    interrupts = Interrupts()
    interrupts.install()
    events = Events()
    try:
        result, snap = _run(short, tmp_path / "run", lambda st: SlowTechnician(), events, interrupts)
    finally:
        interrupts.restore()
    assert result.exit_code == EXIT_PASS, result.message
    names = [e["event"] for e in events.events]
    i = names.index("interrupt")
    assert names[i - 1] == "prompt" and names[i + 1:i + 3] == ["answer", "answer"]
    e = events.events[i]
    assert "at rest" in e["message"] and "Ctrl-C again aborts the run" in e["message"]
    assert e["_mono"] - sent["t"] < 15.0  # at once (a loaded host is slow), not after the 60 s wait


def test_second_ctrl_c_at_the_question_after_the_first_aborts(tmp_path, short):
    class Twice:
        def confirm_mounting(self, index, total, mounting):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(20.0)

        def after_interrupt(self):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(20.0)

    interrupts = Interrupts()
    interrupts.install()
    try:
        t0 = time.monotonic()
        result, snap = _run(short, tmp_path / "run", lambda st: Twice(), interrupts=interrupts)
    finally:
        interrupts.restore()
    assert result.exit_code == EXIT_ABORTED and result.message == "aborted by a second Ctrl-C"
    assert time.monotonic() - t0 < 15.0
    assert snap.idle and snap.rate_rad_s == 0.0


def test_abort_from_another_thread_takes_the_ctrl_c_safe_path(tmp_path, short):
    """The web page's Abort: request_stop from a thread that is not the runner's, mid-spin; the runner runs in a
    worker thread (no signals there). The table ends at rest and unpowered, the run aborted and resumable."""
    interrupts = Interrupts()

    def on_event(entry):
        if entry["event"] == "rate_reached" and entry.get("rate_rad_s"):
            threading.Thread(target=interrupts.request_stop, args=("Abort from the web page",)).start()

    out = {}
    worker = threading.Thread(target=lambda: out.update(
        zip(("result", "snap"), _run(short, tmp_path / "run", lambda st: AutoOperator(), Events(on_event),
                                     interrupts))))
    worker.start()
    worker.join(60)
    assert not worker.is_alive()
    result, snap = out["result"], out["snap"]
    assert result.exit_code == EXIT_ABORTED and "Abort from the web page" in result.message
    assert snap.idle and snap.rate_rad_s == 0.0
    names = [e["event"] for e in _journal(tmp_path / "run")]
    assert names.index("interrupt") < names.index("table_stopped") < names.index("abort")
    assert names[-1] == "run_end"


def test_console_progress_bar_on_a_terminal_and_plain_lines_otherwise():
    state = {"step": "mounting 1 step 2/3", "rate_rad_s": 2.0, "left_s": 12.0, "samples": 100,
             "bench_done_s": 60.0, "bench_total_s": 307.0}
    tty = io.StringIO()
    reporter = ConsoleReporter(tty, 307.0, tty=True, width=150)
    reporter.progress(state)
    reporter.event({"event": "step_end", "mounting": 1, "step": 2, "start": 1.0, "end": 2.0, "samples": 5})
    reporter._progress.refresh()
    reporter.close()
    text = tty.getvalue()
    assert "4:07 of bench time left" in text and "20%" in text and "step 2 recorded" in text
    plain = io.StringIO()
    reporter = ConsoleReporter(plain, 307.0)  # StringIO is no terminal
    reporter.progress(state)
    reporter.event({"event": "step_end", "mounting": 1, "step": 2, "start": 1.0, "end": 2.0, "samples": 5})
    reporter.close()
    assert plain.getvalue() == "step_end: mounting 1 step 2 recorded: 1.00 .. 2.00 s (IMU clock), 5 samples so far\n"
    assert clock_text(3909) == "1:05:09" and clock_text(9.4) == "0:09"

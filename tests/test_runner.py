"""The procedure runner on the simulated station, through the real drivers (Xbus on a pty, ODrive CAN Simple on a
python-can virtual bus), on a virtual clock.

End to end: the paper's T = 40 procedure, calibration against sim-truth.yaml. Faults: IMU disconnect in a spin,
table fault, Ctrl-C (repeat and abort), a second Ctrl-C, SIGTERM: the table ends stopped, the journal is closed,
the run is marked aborted and resumes into a run that solves.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from benchctl.calib.model import Calibration, normalised_errors, parameter_errors
from benchctl.procedure import load_procedure
from benchctl.recording import read_recording
from benchctl.errors import EXIT_ABORTED, EXIT_BENCH_FAULT, EXIT_PASS, InputError, RunAborted
from benchctl.interrupts import Interrupts
from benchctl.operators import AutoOperator, ScriptedOperator, load_answers
from benchctl.runner import ResumeState, Runner, resume_info
from benchctl.station import build_station, simulated_station_config
from fast_runs import wait_at_rest

ROOT = Path(__file__).resolve().parents[1]

# Three mountings, stop-spin-stop of 12 s each: long enough for the FFT solver, short enough for fault tests.
SHORT = """\
format: benchctl-procedure/1
name: short-3
sample_rate: 100 Hz
site: {gravity: 9.81, earth_rate: false}
defaults: {accel: 2 rad/s^2, settle: 1 s}
mountings:
""" + "".join(f"""  - name: {axis}
    axis: "{axis}"
    prompt: "{axis} along the shaft"
    steps: [{{stop: {{duration: 12 s}}}}, {{spin: {{rate: 2 rad/s, duration: 12 s}}}}, {{stop: {{duration: 12 s}}}}]
""" for axis in ("+x", "+y", "+z")) + """\
solve: {methods: [fft]}
limits:
  accelerometer: {scale_error: 0.05, misalignment: 0.05, bias: 0.5 m/s^2}
  gyroscope: {scale_error: 0.05, misalignment: 0.05, bias: 0.05 rad/s}
"""


class Hook:
    """A reporter that records events and runs fault injections. ``Hook(m, action)``: ``action(station)`` once,
    when the table has reached its rate in the spin of mounting ``m`` (1-based); ``then``: more (when(entry,
    hook), action(station)) pairs, each run once, in order."""

    def __init__(self, spin_of=None, action=None, then=()):
        self.actions = []
        if spin_of is not None:
            self.actions.append((lambda e, h: h.mounting == spin_of and e["event"] == "rate_reached"
                                 and e.get("rate_rad_s") != 0, action))
        self.actions.extend(then)
        self.events: list[dict] = []
        self.fired = False
        self.station = None
        self.mounting = 0

    def event(self, entry):
        self.events.append(entry)
        if entry["event"] == "mounting_start":
            self.mounting = entry["mounting"]
        if self.actions and self.actions[0][0](entry, self):
            _, action = self.actions.pop(0)
            self.fired = True
            action(self.station)

    def progress(self, state):
        pass

    def close(self):
        pass


@pytest.fixture
def short_procedure(tmp_path):
    path = tmp_path / "short-3.yaml"
    path.write_text(SHORT)
    return load_procedure(path)


def _run(procedure, run_dir, *, seed=3, hook=None, operator=None, interrupts=None, resume=None):
    station = build_station(simulated_station_config(seed=seed), procedure.site,
                            sample_rate_hz=procedure.sample_rate_hz)
    hook = hook or Hook()
    hook.station = station
    with station:
        runner = Runner(procedure, station, run_dir, operator=operator or AutoOperator(), reporter=hook,
                        interrupts=interrupts or Interrupts(), operator_name="test", resume=resume)
        result = runner.run()
        snapshot = wait_at_rest(station)
    return result, snapshot, hook


def _journal(run_dir):
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]


def _assert_aborted_cleanly(run_dir, snapshot, completed):
    assert snapshot.idle and snapshot.rate_rad_s == 0.0, snapshot  # table stopped and unpowered
    journal = _journal(run_dir)
    assert journal[-1]["event"] == "run_end" and journal[-1]["status"] == "aborted"
    assert any(e["event"] in ("abort", "fault") and e["resumable"] for e in journal)
    meta = yaml.safe_load((run_dir / "run.yaml").read_text())
    assert meta["status"] == "aborted"
    assert meta["progress"]["completed_mountings"] == completed
    rec = read_recording(run_dir)  # what was recorded is a valid recording
    assert {s.mounting for s in rec.segments} >= set(completed)
    return journal


def _resume_and_solve(procedure, run_dir, seed=3):
    info = resume_info(run_dir)
    result, snapshot, hook = _run(procedure, run_dir, seed=seed, resume=ResumeState(info["completed"]))
    assert result.exit_code == EXIT_PASS, result.message
    assert snapshot.idle and snapshot.rate_rad_s == 0.0
    rec = read_recording(run_dir)
    assert [s.mounting for s in rec.segments] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    truth = Calibration.read(run_dir / "sim-truth.yaml")
    _assert_agrees_with_truth(result.calibration, truth)
    assert yaml.safe_load((run_dir / "run.yaml").read_text())["status"] == "complete"
    return result, hook


def _assert_agrees_with_truth(cal, truth, n_sigma=5.0):
    """Every parameter within n_sigma of the solver's own 1-sigma. Both are in the symmetric gauge (fixed by S_f
    alone), where the solver's uncertainties are given, so they compare entry by entry."""
    assert cal.gauge == truth.gauge == "symmetric"
    for name in ("S_f", "b_f", "S_w", "b_w"):
        err = np.abs(getattr(cal, name) - getattr(truth, name))
        std = getattr(cal, name + "_std")
        assert np.all(err <= n_sigma * std), (name, err / std)
    errors = parameter_errors(cal, truth)  # gauge-free, as the accuracy benchmark reports them
    assert np.abs(errors["accelerometer"]["bias"]).max() < 1e-4 and np.abs(errors["gyroscope"]["bias"]).max() < 1e-4


# ------------------------------------------------------------------------------------------ end to end
def test_paper_T40_end_to_end_agrees_with_sim_truth(tmp_path):
    procedure = load_procedure(ROOT / "procedures" / "paper-T40.yaml")
    # its speed is a figure of benchmarks/cli_speed.py, not a timed assertion (the host's load decides wall time)
    result, snapshot, hook = _run(procedure, tmp_path / "run", seed=1)
    assert result.exit_code == EXIT_PASS and result.verdict == "PASS", result.message
    assert snapshot.idle and snapshot.rate_rad_s == 0.0

    run = tmp_path / "run"
    rec = read_recording(run)
    # 9 segments of 40 s on the IMU clock, spins at the commanded rate, each mounting's samples continuous
    assert [(s.mounting, s.kind) for s in rec.segments] == [(m, k) for m in (1, 2, 3) for k in ("stop", "spin", "stop")]
    for seg in rec.segments:
        assert seg.end - seg.start == pytest.approx(40.0, abs=1.5 / 100)
        assert seg.rate == (2.0 if seg.kind == "spin" else None)
        sl = rec.segment_samples(seg)
        assert sl.stop - sl.start == pytest.approx(4000, abs=2)
        gyro_along = np.abs(rec.gyro[sl]).max(axis=1).mean()
        assert gyro_along == pytest.approx(2.0 if seg.kind == "spin" else 0.0, abs=0.1)
    for m in (1, 2, 3):
        dt = np.diff(rec.t[rec.mounting_samples(m)])
        assert dt.max() < 1.5 / 100  # no sample lost within a mounting
    # table feedback on the IMU clock: at the commanded rate inside the spins, at rest inside the stops
    assert rec.table is not None and np.all(np.diff(rec.table[:, 0]) > 0)
    for seg in rec.segments:
        inside = (rec.table[:, 0] >= seg.start) & (rec.table[:, 0] <= seg.end)
        assert inside.sum() > 10
        assert np.allclose(rec.table[inside, 2], seg.rate or 0.0, atol=0.01)
    # traceability: DUT serial, operator, station, procedure sha256, software, in run.yaml and the result
    meta = rec.meta
    assert meta["imu"]["serial"] == meta["imu"]["device_serial"] and meta["operator"] == "test"
    assert meta["procedure"]["sha256"] == procedure.sha256 and meta["station"]["id"] == "sim"
    cal = Calibration.read(run / "calibration.yaml")
    assert cal.imu["serial"] == meta["imu"]["serial"]
    assert cal.source["procedure"]["sha256"] == procedure.sha256 and cal.source["operator"] == "test"
    assert cal.source["software"]["benchctl"] and cal.source["station"]["id"] == "sim"

    truth = Calibration.read(run / "sim-truth.yaml")
    _assert_agrees_with_truth(result.calibration, truth)
    report = (run / "report.html").read_text()
    assert "PASS" in report and meta["imu"]["serial"] in report and procedure.sha256 in report
    # the paper's two methods beside the result, on our own recording: both near the truth and honest
    assert "<h2>Methods</h2>" in report and "<th>ekf</th>" in report and "<th>truth</th>" in report
    for method in ("fft", "ekf"):
        other = Calibration.read(run / f"calibration-{method}.yaml")
        _assert_agrees_with_truth(other, truth)
        z = normalised_errors(other, truth)
        assert np.sqrt(np.mean(z**2)) < 2.0 and np.max(np.abs(z)) < 5.0
    journal = _journal(run)
    assert journal[0]["event"] == "run_start" and journal[-1]["event"] == "verdict"
    assert sum(e["event"] == "prompt" for e in journal) == 3
    # no gaps, no rate deviations, no retries (a slow host may only be told it lags)
    assert not [e for e in journal if e["level"] != "info" and e["event"] != "imu_lag"]


# ------------------------------------------------------------------------------------------ faults
def test_imu_disconnect_in_a_spin_aborts_safely_and_resumes(tmp_path, short_procedure):
    run = tmp_path / "run"
    hook = Hook(2, lambda st: st.imu_emulator.disconnect())
    result, snapshot, _ = _run(short_procedure, run, hook=hook)
    assert hook.fired and result.exit_code == EXIT_BENCH_FAULT and result.status == "aborted"
    assert "IMU" in result.message and result.resumable
    _assert_aborted_cleanly(run, snapshot, completed=[1])
    _, resumed = _resume_and_solve(short_procedure, run)
    assert any(e["event"] == "imu_time_offset" for e in resumed.events)  # the new session's clock restarted


def test_table_fault_aborts_with_the_drive_error_and_resumes(tmp_path, short_procedure):
    run = tmp_path / "run"
    hook = Hook(2, lambda st: st.drive_emulator.inject_fault("over_current"))
    result, snapshot, _ = _run(short_procedure, run, hook=hook)
    assert hook.fired and result.exit_code == EXIT_BENCH_FAULT
    assert "CURRENT_LIMIT_VIOLATION" in result.message
    journal = _assert_aborted_cleanly(run, snapshot, completed=[1])
    assert any(e["event"] == "fault" and "CURRENT_LIMIT_VIOLATION" in e["message"] for e in journal)
    _resume_and_solve(short_procedure, run)


def test_first_ctrl_c_stops_the_table_and_asks_then_repeats_the_mounting(tmp_path, short_procedure):
    run = tmp_path / "run"
    interrupts = Interrupts()
    interrupts.install()
    try:
        hook = Hook(2, lambda st: os.kill(os.getpid(), signal.SIGINT))
        operator = ScriptedOperator(["yes", "yes", "continue", "yes"])
        result, snapshot, _ = _run(short_procedure, run, hook=hook, operator=operator, interrupts=interrupts)
    finally:
        interrupts.restore()
    assert hook.fired and result.exit_code == EXIT_PASS, result.message
    names = [e["event"] for e in _journal(run)]
    i = names.index("interrupt")
    assert names[i + 1: i + 4] == ["table_stopped", "answer", "mounting_restart"]
    rec = read_recording(run)
    assert [s.mounting for s in rec.segments] == [1, 1, 1, 2, 2, 2, 3, 3, 3]  # the broken attempt left nothing


def test_ctrl_c_then_abort_and_second_ctrl_c(tmp_path, short_procedure):
    interrupts = Interrupts()
    interrupts.install()
    try:
        # first Ctrl-C, then the operator answers abort
        hook = Hook(2, lambda st: os.kill(os.getpid(), signal.SIGINT))
        result, snapshot, _ = _run(short_procedure, tmp_path / "a", hook=hook,
                                   operator=ScriptedOperator(["yes", "yes", "abort"]), interrupts=interrupts)
        assert result.exit_code == EXIT_ABORTED and "operator aborted after Ctrl-C" in result.message
        _assert_aborted_cleanly(tmp_path / "a", snapshot, completed=[1])

        # two Ctrl-C in a row: abort at once, still a safe stop
        interrupts2 = Interrupts()
        interrupts2.install()

        def twice(st):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            os.kill(os.getpid(), signal.SIGINT)

        result, snapshot, _ = _run(short_procedure, tmp_path / "b", hook=Hook(1, twice),
                                   interrupts=interrupts2)
        assert result.exit_code == EXIT_ABORTED and result.message == "aborted by a second Ctrl-C"
        _assert_aborted_cleanly(tmp_path / "b", snapshot, completed=[])
    finally:
        interrupts.restore()
    _resume_and_solve(short_procedure, tmp_path / "b")


def test_sigterm_aborts_safely_and_resumes(tmp_path, short_procedure):
    run = tmp_path / "run"
    interrupts = Interrupts()
    interrupts.install()
    try:
        hook = Hook(3, lambda st: os.kill(os.getpid(), signal.SIGTERM))
        result, snapshot, _ = _run(short_procedure, run, hook=hook, interrupts=interrupts)
    finally:
        interrupts.restore()
    assert result.exit_code == EXIT_ABORTED and result.message == "aborted by SIGTERM"
    _assert_aborted_cleanly(run, snapshot, completed=[1, 2])
    _resume_and_solve(short_procedure, run)


def test_operator_abort_at_a_prompt(tmp_path, short_procedure):
    result, snapshot, _ = _run(short_procedure, tmp_path / "run", operator=ScriptedOperator(["yes", "abort"]))
    assert result.exit_code == EXIT_ABORTED and "operator aborted at mounting 2" in result.message
    _assert_aborted_cleanly(tmp_path / "run", snapshot, completed=[1])


def test_imu_gap_in_a_spin_is_journaled_and_the_segment_recorded_again(tmp_path, short_procedure):
    run = tmp_path / "run"

    def drop(st):  # ten consecutive samples, 3 s after the one the emulator generates next: inside the segment
        k = st.imu_emulator.next_sample_index  # by the clock (the emulator's thread may lag on a loaded host)
        st.imu_emulator.drop_samples(range(k + 300, k + 310))

    result, snapshot, hook = _run(short_procedure, run, hook=Hook(2, drop))
    assert result.exit_code == EXIT_PASS, result.message
    journal = _journal(run)
    gaps = [e for e in journal if e["event"] == "imu_gap"]
    assert len(gaps) == 1 and gaps[0]["lost_samples"] == 10 and gaps[0]["level"] == "warning"
    retries = [e for e in journal if e["event"] == "segment_retry"]
    assert len(retries) == 1 and retries[0]["gap"] == [gaps[0]["previous_t"], gaps[0]["t"]]
    rec = read_recording(run)
    spin = [s for s in rec.segments if s.mounting == 2 and s.kind == "spin"][0]
    assert spin.start > gaps[0]["t"] and spin.end - spin.start == pytest.approx(12.0, abs=0.015)
    for seg in rec.segments:  # no segment holds a gap
        assert np.diff(rec.t[rec.segment_samples(seg)]).max() < 1.5 / 100
    _assert_agrees_with_truth(result.calibration, Calibration.read(run / "sim-truth.yaml"))


def test_resume_refuses_a_different_imu(tmp_path, short_procedure):
    run = tmp_path / "run"
    result, _, _ = _run(short_procedure, run, seed=3, operator=ScriptedOperator(["yes", "abort"]))
    assert result.exit_code == EXIT_ABORTED
    info = resume_info(run)
    result, snapshot, _ = _run(short_procedure, run, seed=4, resume=ResumeState(info["completed"]))
    assert result.exit_code == EXIT_ABORTED
    assert result.message == ("the connected IMU reports serial 03700004, the run was started with 03700003; "
                              "connect the same unit to resume")
    assert snapshot.idle


def test_a_slip_of_the_table_inside_a_segment_records_it_again(tmp_path, short_procedure):
    """The table slips to 2.3 rad/s inside the spin's segment (the drive's own feedback shows it) until the
    runner notices: that attempt is discarded, the segment recorded again once the rate is back."""
    run = tmp_path / "run"

    def in_spin_segment_of(m):
        return lambda e, h: h.mounting == m and e["event"] == "segment_start" and e["target_rad_s"] != 0

    def slip(st):
        st.world.shaft.command_rate(st.clock.now() + 1.0, 2.3, 5.0)

    def recover(st):
        st.world.shaft.command_rate(st.clock.now(), 2.0, 5.0)

    hook = Hook(then=[(in_spin_segment_of(2), slip), (lambda e, h: e["event"] == "rate_deviation", recover)])
    result, snapshot, hook = _run(short_procedure, run, hook=hook)
    assert result.exit_code == EXIT_PASS, result.message
    journal = _journal(run)
    retries = [e for e in journal if e["event"] == "segment_retry"]
    assert retries and retries[0]["measured_rad_s"] > 2.05
    spin = [s for s in read_recording(run).segments if s.mounting == 2 and s.kind == "spin"][0]
    assert spin.start > retries[0]["start"]
    _assert_agrees_with_truth(result.calibration, Calibration.read(run / "sim-truth.yaml"))


def test_a_table_that_cannot_hold_its_rate_aborts_after_the_retries(tmp_path, short_procedure):
    run = tmp_path / "run"
    hook = Hook(2, lambda st: st.world.shaft.command_rate(st.clock.now() + 1.5, 2.3, 5.0))
    result, snapshot, _ = _run(short_procedure, run, hook=hook)
    assert result.exit_code == EXIT_BENCH_FAULT  # the table's fault, not the DUT's
    assert result.message.startswith("mounting 2 step 2/3: no clean segment in 4 attempts (mounting 2 step 2/3: "
                                     "table rate 2.3000 rad/s, commanded 2.0 rad/s")
    assert len([e for e in _journal(run) if e["event"] == "segment_retry"]) == 3
    _assert_aborted_cleanly(run, snapshot, completed=[1])


@pytest.mark.parametrize("target, start, end, steady", [
    (2.0, 1.99, 2.0, True),     # steady spin, a scale error of 0.5 %
    (2.0, 2.1, 2.1, True),      # 5 % scale error: still steady
    (2.0, 1.5, 2.0, False),     # the segment caught the end of the ramp
    (2.0, 0.003, 0.004, False),  # the IMU never saw the spin
    (0.0, 0.004, 0.005, True),  # at rest (gyro bias and noise)
    (0.0, 0.4, 0.004, False),   # the end of a ramp down at the start of a stop
    (2.0, None, 2.0, True),     # nothing to judge by
])
def test_unsteady_segment(target, start, end, steady):
    from benchctl.runner import unsteady_segment

    problem = unsteady_segment(target, start, end, "m1 s2")
    assert (problem is None) == steady
    if problem:
        assert problem["message"].startswith("m1 s2: the IMU rate was") and "not steady" in problem["message"]


def test_imu_that_stops_answering_times_out_and_the_table_stops(tmp_path, short_procedure):
    run = tmp_path / "run"
    t0 = time.monotonic()
    result, snapshot, _ = _run(short_procedure, run, hook=Hook(2, lambda st: st.imu_emulator.stall(None)))
    assert result.exit_code == EXIT_BENCH_FAULT and "DriverTimeout" in result.message and "no IMU sample" in result.message
    assert time.monotonic() - t0 < 30.0
    _assert_aborted_cleanly(run, snapshot, completed=[1])


def test_answers_file(tmp_path):

    good = tmp_path / "answers.yaml"
    good.write_text("- yes\n- continue\n- abort\n")
    operator = load_answers(good)
    assert operator.answers == ["yes", "continue", "abort"]
    assert operator.confirm_mounting(0, 3, None) is True
    assert operator.after_interrupt() == "continue"
    assert operator.confirm_mounting(1, 3, None) is False
    with pytest.raises(RunAborted, match=r"answers.yaml: no answer left for 'mounting 3/3'"):
        operator.confirm_mounting(2, 3, None)
    bad = tmp_path / "bad.yaml"
    bad.write_text("- yes\n- maybe\n")
    with pytest.raises(InputError) as exc:
        load_answers(bad)
    assert str(exc.value) == f"{bad}:2: [1]: expected yes, abort or continue, got 'maybe'"


def test_an_abort_signal_inside_a_critical_section_waits_for_its_end():
    interrupts = Interrupts()
    order = []
    with pytest.raises(KeyboardInterrupt):
        with interrupts.critical():
            interrupts.on_sigint()
            interrupts.on_sigint()  # the second Ctrl-C: abort, but not in the middle of a write
            order.append("write finished")
    assert order == ["write finished"]
    with pytest.raises(KeyboardInterrupt):
        interrupts.on_sigint()  # outside: at once

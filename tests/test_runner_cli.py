"""`benchctl run` and `benchctl check` as a line script uses them: exit codes, --json events, SIGTERM from
outside, and `--resume` of the aborted run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import yaml

from test_runner import SHORT  # same directory (pytest puts it on sys.path)

ROOT = Path(__file__).resolve().parents[1]
BENCHCTL = [sys.executable, "-m", "benchctl.cli"]


def _procedure(tmp_path, text=SHORT, name="short-3.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _benchctl(*args, timeout=900):  # a whole run on a loaded host (load 28 on 2 cores) took over 120 s
    return subprocess.run(BENCHCTL + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def test_sigterm_from_outside_then_resume_from_the_command_line(tmp_path):
    proc_file = _procedure(tmp_path)
    run = tmp_path / "run"
    child = subprocess.Popen(BENCHCTL + ["run", str(proc_file), "--yes", "--json", "--out", str(run)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    mounting, sent = 0, False
    events = []
    try:
        for line in child.stdout:
            entry = json.loads(line)
            events.append(entry)
            if entry["event"] == "mounting_start":
                mounting = entry["mounting"]
            if not sent and mounting == 2 and entry["event"] == "rate_reached" and entry["rate_rad_s"] != 0:
                child.send_signal(signal.SIGTERM)
                sent = True
        code = child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert sent and code == 2, child.stderr.read()
    assert events[-1]["event"] == "result" and events[-1]["status"] == "aborted"
    assert any(e["event"] == "abort" and e["message"] == "aborted by SIGTERM" for e in events)
    meta = yaml.safe_load((run / "run.yaml").read_text())
    assert meta["status"] == "aborted" and meta["progress"]["completed_mountings"] == [1]
    journal = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    assert journal[-1]["event"] == "run_end" and journal[-1]["status"] == "aborted"

    resumed = _benchctl("run", "--resume", run, "--yes", "--json")
    assert resumed.returncode == 0, resumed.stderr
    last = json.loads(resumed.stdout.splitlines()[-1])
    assert last == {"event": "result", "exit_code": 0, "status": "complete", "verdict": "PASS", "run": str(run),
                    "message": "", "resumable": False}
    meta = yaml.safe_load((run / "run.yaml").read_text())
    assert meta["status"] == "complete" and meta["result"]["verdict"] == "PASS"
    assert [s["mounting"] for s in meta["segments"]] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert (run / "calibration.yaml").exists() and (run / "sim-truth.yaml").exists()

    again = _benchctl("run", "--resume", run, "--yes")
    assert again.returncode == 2 and "the run is complete; nothing to resume" in again.stderr


def test_failing_limits_exit_1_and_print_the_failed_check(tmp_path):
    tight = SHORT.replace("bias: 0.5 m/s^2", "bias: 1e-6 m/s^2")
    proc_file = _procedure(tmp_path, tight, "tight.yaml")
    result = _benchctl("run", proc_file, "--yes", "--out", tmp_path / "run", "--operator", "ann", "--dut", "DUT-42")
    assert result.returncode == 1, result.stderr
    assert "RESULT: FAIL" in result.stdout
    assert [line for line in result.stdout.splitlines() if line.strip().startswith("accelerometer.bias ")][0] \
        .endswith("FAIL")
    meta = yaml.safe_load((tmp_path / "run" / "run.yaml").read_text())
    assert meta["imu"]["serial"] == "DUT-42" and meta["operator"] == "ann" and meta["result"]["verdict"] == "FAIL"
    cal = yaml.safe_load((tmp_path / "run" / "calibration.yaml").read_text())
    assert cal["imu"]["serial"] == "DUT-42" and cal["source"]["operator"] == "ann"


def test_run_refuses_bad_input_with_exit_2(tmp_path):
    bad = _procedure(tmp_path, SHORT.replace("rate: 2 rad/s", "rate: 2 m/s", 1), "bad.yaml")
    result = _benchctl("run", bad, "--yes", "--out", tmp_path / "run")
    assert result.returncode == 2
    assert f"{bad}:10: mountings[0].steps[1].spin.rate: expected a rate such as" in result.stderr
    assert not (tmp_path / "run").exists()
    result = _benchctl("run", "--yes")
    assert result.returncode == 2 and "give a procedure file, or --resume RUN" in result.stderr


def test_check_prints_the_plan_or_the_located_error(tmp_path):
    ok = _benchctl("check", ROOT / "procedures" / "paper-T40.yaml")
    assert ok.returncode == 0
    assert "total bench time 390 s (6.5 min)" in ok.stdout
    assert "2. spin +2 rad/s at 1 rad/s^2         ramp   2.0 s  settle  2.0 s  record   40.0 s" in ok.stdout
    bad = _procedure(tmp_path, SHORT.replace("duration: 12 s}}, {spin", "duraton: 12 s}}, {spin", 1), "bad.yaml")
    result = _benchctl("check", bad)
    assert result.returncode == 2
    assert result.stderr.strip() == (f"benchctl check: {bad}:10: mountings[0].steps[0].stop.duraton: unknown key "
                                     "'duraton'; expected one of duration, settle")
    station = _benchctl("check", ROOT / "stations" / "bench-example.yaml")
    assert station.returncode == 0 and "table: odrive-can interface=socketcan" in station.stdout


def test_sigkill_mid_run_leaves_a_resumable_recording(tmp_path):
    """A crash (SIGKILL: no handler runs) loses at most the unflushed tail; --resume continues the run."""
    proc_file = _procedure(tmp_path)
    run = tmp_path / "run"
    child = subprocess.Popen(BENCHCTL + ["run", str(proc_file), "--yes", "--json", "--out", str(run)],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    mounting = 0
    try:
        for line in child.stdout:
            entry = json.loads(line)
            if entry["event"] == "mounting_start":
                mounting = entry["mounting"]
            if mounting == 2 and entry["event"] == "step_end" and entry["step"] == 1:
                child.kill()
                break
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    meta = yaml.safe_load((run / "run.yaml").read_text())
    assert meta["status"] == "running"  # nobody could mark it
    assert meta["progress"]["completed_mountings"] == [1]
    resumed = _benchctl("run", "--resume", run, "--yes")
    assert resumed.returncode == 0, resumed.stderr
    assert "RESULT: PASS" in resumed.stdout
    meta = yaml.safe_load((run / "run.yaml").read_text())
    assert [s["mounting"] for s in meta["segments"]] == [1, 1, 1, 2, 2, 2, 3, 3, 3]


def test_check_refuses_a_plan_that_cannot_calibrate(tmp_path):
    one = _procedure(tmp_path, """\
format: benchctl-procedure/1
name: one
sample_rate: 100 Hz
mountings:
  - {name: x, axis: "+x", prompt: "x", steps: [{stop: {duration: 10 s}}, {spin: {rate: 2 rad/s, duration: 10 s}}]}
""", "one.yaml")
    result = _benchctl("check", one)
    assert result.returncode == 2
    assert result.stderr.strip().startswith(f"benchctl check: {one}: the plan cannot calibrate as required (")
    assert "! The accelerometer scale factors and misalignments need spins about at least three" in result.stdout
    ok = _benchctl("check", ROOT / "procedures" / "paper-T40.yaml")
    assert "predicted accuracy (Cramer-Rao bound" in ok.stdout and "!" not in ok.stdout.split("predicted")[1]

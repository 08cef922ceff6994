"""Short simulated runs for the durability and fault tests: three mountings of 5 s stops and a 5 s spin at 6 rad/s
(about 60 s of bench time, 1-2 s of wall time on the virtual clock), enough for the FFT solver to give a result
whose error against the truth is within its own sigma (RMS error/sigma about 1). Settling 2 s: the segment
starts from the host's estimate of the IMU clock, which a loaded host's latency makes early by as much."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchctl.calib.model import Calibration, normalised_errors
from benchctl.interrupts import Interrupts
from benchctl.operators import AutoOperator
from benchctl.procedure import load_procedure
from benchctl.recording import read_recording
from benchctl.resume import resume_info
from benchctl.runner import ResumeState, Runner
from benchctl.station import build_station, simulated_station_config

FAST = """\
format: benchctl-procedure/1
name: fast-3
sample_rate: 100 Hz
defaults: {accel: 6 rad/s^2, settle: 2 s}
mountings:
""" + "".join(f"""  - name: m{axis}
    axis: "{axis}"
    prompt: "{axis} along the shaft"
    steps: [{{stop: {{duration: 5 s}}}}, {{spin: {{rate: 6 rad/s, duration: 5 s}}}}, {{stop: {{duration: 5 s}}}}]
""" for axis in ("+x", "+y", "+z")) + """\
solve: {methods: [fft]}
limits:
  accelerometer: {scale_error: 0.05, misalignment: 0.05, bias: 0.5 m/s^2}
  gyroscope: {scale_error: 0.05, misalignment: 0.05, bias: 0.05 rad/s}
"""
SEGMENTS = [(m, k) for m in (1, 2, 3) for k in ("stop", "spin", "stop")]


def fast_procedure(tmp_path: Path):
    path = Path(tmp_path) / "fast-3.yaml"
    if not path.exists():
        path.write_text(FAST)
    return load_procedure(path)


class Events:
    """A reporter that keeps every event and calls ``on_event(entry)`` (a fault injection) for each."""

    def __init__(self, on_event=None):
        self.events: list[dict] = []
        self.on_event = on_event
        self.station = None

    def event(self, entry):
        self.events.append(entry)
        if self.on_event is not None:
            self.on_event(entry, self)

    def progress(self, state):
        pass

    def close(self):
        pass


def run_sim(procedure, run_dir, *, seed=3, reporter=None, operator=None, resume=False, store_path=None,
            outbox_dir=None, speed=30.0, interrupts=None):
    """One run (or, ``resume=True``, the resume of ``run_dir``) on the simulated station. Returns (result,
    drive snapshot once the shaft is at rest, reporter)."""
    reporter = reporter or Events()
    state = ResumeState(resume_info(run_dir)["completed"]) if resume else None
    station = build_station(simulated_station_config(seed=seed, speed=speed), procedure.site,
                            sample_rate_hz=procedure.sample_rate_hz)
    reporter.station = station
    with station:
        runner = Runner(procedure, station, run_dir, operator=operator or AutoOperator(), reporter=reporter,
                        interrupts=interrupts or Interrupts(), operator_name="test", resume=state,
                        store_path=store_path, outbox_dir=outbox_dir)
        result = runner.run()
        snapshot = wait_at_rest(station)
    return result, snapshot, reporter


def wait_at_rest(station, virtual_s=30.0):
    """The emulated drive's state once the shaft is at rest (coasting takes a few virtual seconds)."""
    deadline = station.clock.now() + virtual_s
    snap = station.drive_emulator.snapshot()
    while station.clock.now() < deadline and snap.rate_rad_s != 0.0:
        time.sleep(0.01)
        snap = station.drive_emulator.snapshot()
    return snap


def journal(run_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / "journal.jsonl").read_text().splitlines()]


def z_against_truth(run_dir, calibration=None) -> np.ndarray:
    """Every parameter's error against sim-truth.yaml in units of the result's own sigma."""
    cal = calibration or Calibration.read(Path(run_dir) / "calibration.yaml")
    return normalised_errors(cal, Calibration.read(Path(run_dir) / "sim-truth.yaml"))


def assert_complete_recording(run_dir):
    """All segments of FAST, each mounting's samples continuous (none lost) from its first segment to its last."""
    rec = read_recording(run_dir)
    assert [(s.mounting, s.kind) for s in sorted(rec.segments, key=lambda s: (s.mounting, s.start))] == SEGMENTS
    for m in (1, 2, 3):
        sl = rec.mounting_samples(m)
        dt = np.diff(rec.t[sl])
        assert dt.size > 1400 and dt.max() < 1.5 / rec.sample_rate_hz, (m, dt.max())
        counter = rec.extra["counter"][sl]
        assert np.all(np.mod(np.diff(counter), 65536) == 1), m
    return rec

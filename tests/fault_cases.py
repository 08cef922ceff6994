"""The cases of the fault-injection matrix, each ending in one row (:class:`Case`): what the faulted run said, the
samples it had published that are gone afterwards, whether the table came to rest, how the resume ended and its
errors against sim-truth.yaml in its own sigma. ``tests/test_fault_matrix.py`` asserts on the rows,
``benchmarks/fault_matrix.py`` prints them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from benchctl.recording import read_recording
from disk_faults import DiskFull
from fast_runs import Events, assert_complete_recording, run_sim, z_against_truth
from fault_harness import Bench, kill_at_point, published, rows_between
from powercut import DurableDisk


@dataclass
class Case:
    fault: str
    fault_exit: int | None = None  # the faulted run's exit code (None: it was killed)
    message: str = ""
    at_rest: bool = False  # the table at rest and unpowered after the fault
    lost_samples: int = 0  # rows inside segments published before the fault that are not there after the resume
    resume_exit: int | None = None
    z: np.ndarray | None = None  # the final result's errors against the truth, in its own sigma
    complete: bool = False  # every segment recorded, each mounting's samples continuous
    kills: int = 0
    notes: list = field(default_factory=list)

    @property
    def rms_z(self) -> float:
        return float(np.sqrt(np.mean(self.z**2))) if self.z is not None else float("nan")

    @property
    def max_z(self) -> float:
        return float(np.abs(self.z).max()) if self.z is not None else float("nan")


def lost_samples(before: dict, run_dir: Path) -> int:
    """Rows of imu.csv inside the segments ``before`` (:func:`fault_harness.published`) published that the run
    directory no longer holds: the segment no longer published, or its rows not the same bytes."""
    after = published(run_dir)
    rows = (Path(run_dir) / "imu.csv").read_bytes().splitlines()[1:]
    lost = 0
    for m, (segs, data) in before.items():
        still = after.get(m, ([], []))[0]
        for seg, chunk in zip(segs, data):
            if seg not in still or rows_between(rows, seg[1], seg[2]) != chunk:
                lost += chunk.count(b"\n") + 1 if chunk else 0
    return lost


def _finish(case: Case, run_dir: Path, befores: list[dict], calibration=None) -> Case:
    case.lost_samples = sum(lost_samples(b, run_dir) for b in befores)
    try:
        assert_complete_recording(run_dir)
        case.complete = True
    except AssertionError as exc:
        case.notes.append(f"incomplete: {exc}")
    if (Path(run_dir) / "calibration.yaml").exists():
        case.z = z_against_truth(run_dir, calibration)
    return case


# ------------------------------------------------------------------------------------------ SIGKILL
def reference_run(bench: Bench, procedure_file: Path, run_dir: Path) -> Case:
    bench.write_truth(run_dir)
    case = Case("none (uninterrupted)")
    case.resume_exit = bench.start_controller(procedure_file, run_dir, resume=False).wait()
    case.at_rest = bench.at_rest(idle=True).idle
    return _finish(case, run_dir, [])


def sigkill_case(bench: Bench, procedure_file: Path, run_dir: Path, points: dict, point: int, label: str) -> Case:
    """Killed once when the journal reaches ``point`` of the uninterrupted run, then resumed."""
    bench.write_truth(run_dir)
    case = Case(f"SIGKILL at {label}")
    if not kill_at_point(bench.start_controller(procedure_file, run_dir, resume=False), run_dir, points, point):
        case.notes.append("the run ended before the point")
    before = published(run_dir)
    snap = bench.at_rest(idle=True)  # one kill: wait for the watchdog to leave the drive unpowered too
    case.at_rest = snap.idle and snap.rate_rad_s == 0.0
    case.resume_exit = _resume_until_done(bench, procedure_file, run_dir, case)
    return _finish(case, run_dir, [before])


def sigkill_chain(bench: Bench, procedure_file: Path, run_dir: Path, points: dict, kill_points) -> Case:
    """One run killed at every point of ``kill_points`` in turn (each resume killed at the next), then let
    finish."""
    bench.write_truth(run_dir)
    case = Case(f"SIGKILL at {len(kill_points)} points of one run", at_rest=True)
    befores = []
    for point in kill_points:
        controller = bench.start_controller(procedure_file, run_dir, resume=(run_dir / "run.yaml").exists())
        if not kill_at_point(controller, run_dir, points, int(point)):
            break
        case.kills += 1
        befores.append(published(run_dir))
        snap = bench.at_rest()  # the shaft at rest (a drive left in closed loop at rate 0 is taken over next)
        case.at_rest &= snap.rate_rad_s == 0.0
    case.resume_exit = _resume_until_done(bench, procedure_file, run_dir, case)
    case.at_rest &= bench.at_rest(idle=True).idle
    return _finish(case, run_dir, befores)


def _resume_until_done(bench: Bench, procedure_file: Path, run_dir: Path, case: Case | None = None,
                       attempts: int = 3) -> int:
    """Resume until the run has its result. A resume that ends in the bench's own fault (exit 3: on a host
    starved of the CPU an emulated device can miss its deadline) leaves the run resumable, and the technician
    resumes again: up to ``attempts`` times, each extra one said in the case's notes."""
    from benchctl.errors import EXIT_BENCH_FAULT

    code = EXIT_BENCH_FAULT
    for attempt in range(attempts):
        meta = yaml.safe_load((run_dir / "run.yaml").read_text()) if (run_dir / "run.yaml").exists() else None
        if meta is not None and meta.get("result") is not None:
            return 0 if meta["result"].get("verdict") in ("PASS", "MARGINAL") else 1  # killed after its verdict
        if attempt and case is not None:
            case.notes.append(f"resume {attempt} ended in a bench fault (exit 3); resumed again")
        code = bench.start_controller(procedure_file, run_dir, resume=meta is not None).wait()
        if code != EXIT_BENCH_FAULT:
            return code
    return code


# ------------------------------------------------------------------------------------------ in-process faults
class PowerCut(OSError):
    """Raised into the run once the power-cut state was taken: the original run just stops there."""


def power_cut_case(procedure, run_dir: Path, cut_dir: Path, monkeypatch, event: str, nth: int, seed=3) -> Case:
    """The power goes at the ``nth`` journal line of ``event``: ``cut_dir`` gets what the disk kept (only what
    was fsynced), and the resume runs there."""
    disk = DurableDisk(monkeypatch, run_dir.parent)
    case = Case(f"power cut at {event} #{nth}")
    seen = []

    def cut_power(entry, events):
        if entry["event"] == event and not seen and sum(e["event"] == event for e in events.events) == nth:
            seen.append(published(run_dir))
            disk.materialize(run_dir, cut_dir)
            raise PowerCut("power cut")

    result, snapshot, _ = run_sim(procedure, run_dir, reporter=Events(cut_power), seed=seed)
    monkeypatch.undo()
    case.fault_exit, case.message = result.exit_code, result.message
    case.at_rest = snapshot.idle and snapshot.rate_rad_s == 0.0
    if not seen:
        case.notes.append("the run ended before the cut")
        return case
    read_recording(cut_dir)  # what the disk kept is a whole recording: every segment it names is in its samples
    before = published(cut_dir)
    if before != seen[0]:
        case.notes.append("run.yaml after the cut differs from what the run had published")
    result = _resume_sim(procedure, cut_dir, case, seed)
    return _finish(case, cut_dir, [before], result.calibration)


def _resume_sim(procedure, run_dir: Path, case: Case, seed: int, attempts: int = 3):
    """Resume on the simulated station until the run is done, as :func:`_resume_until_done` (again after the
    bench's own fault, up to ``attempts`` times); the table must end at rest and unpowered after each."""
    from benchctl.errors import EXIT_BENCH_FAULT

    for attempt in range(attempts):
        if attempt:
            case.notes.append(f"resume {attempt} ended in a bench fault ({result.message}); resumed again")
        result, snapshot, _ = run_sim(procedure, run_dir, resume=True, seed=seed)
        case.at_rest &= snapshot.idle and snapshot.rate_rad_s == 0.0
        if result.exit_code != EXIT_BENCH_FAULT:
            break
    case.resume_exit = result.exit_code
    return result


def disk_full_case(procedure, run_dir: Path, monkeypatch, name: str, budget: int, seed=3) -> Case:
    """``name`` cannot be written past ``budget`` bytes (ENOSPC); space is freed, then the run resumes."""
    disk = DiskFull(monkeypatch, name, budget)
    case = Case(f"disk full on {name}")
    result, snapshot, _ = run_sim(procedure, run_dir, seed=seed)
    disk.free()
    monkeypatch.undo()
    case.fault_exit, case.message = result.exit_code, result.message
    case.at_rest = snapshot.idle and snapshot.rate_rad_s == 0.0
    if not disk.hits:
        case.notes.append("the budget was never reached")
    before = published(run_dir)
    if result.status == "complete":  # the recording is whole: what is left is to solve it again
        from benchctl.cli import main

        case.notes.append("recording complete: benchctl solve")
        case.resume_exit = main(["solve", str(run_dir), "--method", "fft"])
        return _finish(case, run_dir, [before])
    if not result.resumable:
        case.notes.append(f"not resumable: {result.not_resumable_reason}")
    result = _resume_sim(procedure, run_dir, case, seed)
    return _finish(case, run_dir, [before], result.calibration)


def database_case(procedure, run_dir: Path, outbox: bool, seed=3) -> Case:
    """The results database cannot be written (its directory is a file). With the local outbox (``outbox``) the
    result waits there: exit by the verdict, a warning in the journal (TEAM.md's rule). Without one (the outbox's
    directory a file too) nothing keeps the result for the line: the bench's fault, exit 3, with the verdict and
    calibration.yaml kept in the run directory."""
    base = run_dir.parent
    blocker = base / "not-a-directory"
    blocker.write_text("a file where a directory should be")
    outbox_dir = base / "outbox" if outbox else blocker / "outbox"
    case = Case("results database unreachable, " + ("the outbox keeps the result" if outbox else "no outbox"))
    result, snapshot, _ = run_sim(procedure, run_dir, store_path=blocker / "results.sqlite", outbox_dir=outbox_dir,
                                  seed=seed)
    case.fault_exit, case.message = result.exit_code, result.message
    case.at_rest = snapshot.idle and snapshot.rate_rad_s == 0.0
    case.resume_exit = None
    case.notes.append(f"verdict {result.verdict}")
    if outbox:
        case.notes.append(f"{len(list(outbox_dir.glob('*')))} result(s) waiting in the outbox")
    return _finish(case, run_dir, [], result.calibration)


def corrupted_frames_case(procedure, run_dir: Path, every: int = 500, seed=3) -> Case:
    """Every ``every``-th Xbus frame from the emulated MTi carries a corrupted SampleTimeFine that still passes
    the checksum (devices' emulator option): the driver's time-base check repairs each from the packet counter,
    the run completes with no sample lost and every time on the grid."""
    case = Case(f"checksum-valid corrupted SampleTimeFine every {every} frames")

    def corrupt(entry, events):
        if entry["event"] == "run_start":
            events.station.imu_emulator.corrupt_valid_every(every, "sample_time_fine", seed)

    result, snapshot, events = run_sim(procedure, run_dir, reporter=Events(corrupt), seed=seed)
    case.fault_exit = case.resume_exit = result.exit_code
    case.message = result.message
    case.at_rest = snapshot.idle and snapshot.rate_rad_s == 0.0
    corrupted = len(events.station.imu_emulator.valid_corrupted_counters)
    repaired = [e for e in events.events if e["event"].startswith("imu_time_")]
    case.notes.append(f"{corrupted} frames corrupted, {len(repaired)} time stamps repaired or dropped")
    if corrupted == 0:
        case.notes.append("nothing was corrupted")
    return _finish(case, run_dir, [], result.calibration)

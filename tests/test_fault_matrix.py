"""The fault-injection matrix (benchmarks/README_reliability.md has the full one, from benchmarks/fault_matrix.py):
SIGKILL at 20 random points of a simulated run, power cuts (everything after the last fsync dropped), a full
disk on each file, the results database out of reach. In every case nothing published is lost (0 samples), the
table ends at rest, and the run ends with a result whose error against sim-truth.yaml is within its own sigma
as an uninterrupted run's is."""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.errors import EXIT_BENCH_FAULT, EXIT_PASS
from fast_runs import FAST, fast_procedure, journal
from fault_cases import (corrupted_frames_case, database_case, disk_full_case, power_cut_case, reference_run,
                         sigkill_case, sigkill_chain)
from fault_harness import Bench, journal_lines, reference_points

N_KILLS = 20


def _z_ok(z: np.ndarray) -> None:
    """As an uninterrupted run: RMS error/sigma about 1, no parameter beyond 4.5 sigma (54 parameters)."""
    assert z is not None
    assert np.sqrt(np.mean(z**2)) < 1.8 and np.abs(z).max() < 4.5, z


def _held(case) -> None:
    """What every case must show: the table at rest, nothing published lost, a whole recording, a result
    within its sigma."""
    assert case.at_rest, case
    assert case.lost_samples == 0, case
    assert case.complete, case.notes
    assert case.resume_exit == EXIT_PASS, case
    _z_ok(case.z)


@pytest.fixture
def bench():
    """A bench of its own for each case (what one case leaves in the emulated devices is not the next one's)."""
    b = Bench(seed=3)
    yield b
    b.close()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run on a bench: where its journal's events are, and its errors in sigma."""
    base = tmp_path_factory.mktemp("reference")
    proc = base / "fast-3.yaml"
    proc.write_text(FAST)
    for attempt in range(2):  # a host starved of the CPU can fail a run with the bench's fault: once more then
        b = Bench(seed=3)
        try:
            case = reference_run(b, proc, base / f"run-{attempt}")
        finally:
            b.close()
        if case.resume_exit != EXIT_BENCH_FAULT:
            break
    _held(case)
    base = base / f"run-{attempt}"
    return {"lines": journal_lines(base), "points": reference_points(base), "procedure": proc}


# ------------------------------------------------------------------------------------------ SIGKILL
def test_sigkill_at_20_random_points_of_a_run(bench, reference, tmp_path):
    """One run killed 20 times at random points (its startup, prompts, ramps, segments, the solve), each resume
    killed at the next point, the last let finish: after every kill the table comes to rest by the drive's own
    watchdog, and what run.yaml had published is in the final recording sample for sample."""
    # up to the run's end; the solve's own lines (solved, report, verdict) come too close together to be sure of
    # a kill between them, and once the verdict is written there is nothing left to kill
    points = np.sort(np.random.default_rng(20).integers(1, reference["lines"] - 2, size=N_KILLS))
    case = sigkill_chain(bench, reference["procedure"], tmp_path / "run", reference["points"], points)
    assert case.kills == N_KILLS
    _held(case)


@pytest.mark.parametrize("fraction", [0.3, 0.97])  # in a spin of mounting 1; in the solve
def test_sigkill_then_resume_ends_with_the_result_of_an_uninterrupted_run(bench, reference, tmp_path, fraction):
    point = int(fraction * reference["lines"])
    _held(sigkill_case(bench, reference["procedure"], tmp_path / "run", reference["points"], point, str(fraction)))


# ------------------------------------------------------------------------------------------ power cut
@pytest.mark.parametrize("event, nth", [("step_end", 2), ("segment_start", 7), ("run_end", 1)])
def test_power_cut_keeps_what_was_fsynced_and_the_resume_completes(tmp_path, monkeypatch, event, nth):
    case = power_cut_case(fast_procedure(tmp_path), tmp_path / "run", tmp_path / "after-the-cut", monkeypatch,
                          event, nth)
    assert not [n for n in case.notes if "resumed again" not in n], case.notes
    _held(case)


# ------------------------------------------------------------------------------------------ disk full
@pytest.mark.parametrize("name, budget", [("imu.csv", 250_000), ("table.csv", 3_000), ("journal.jsonl", 4_000),
                                          ("run.yaml.tmp", 8_000), ("calibration.yaml", 0)])
def test_a_full_disk_is_the_benchs_fault_and_the_run_resumes_once_there_is_room(tmp_path, monkeypatch, name, budget):
    case = disk_full_case(fast_procedure(tmp_path), tmp_path / "run", monkeypatch, name, budget)
    assert case.fault_exit == EXIT_BENCH_FAULT, case  # not 1 (FAIL), not a traceback
    assert "disk full (No space left on device)" in case.message
    assert not [n for n in case.notes if n.startswith(("not resumable", "the budget"))], case.notes
    _held(case)


# ------------------------------------------------------------------------------------------ database
def test_a_results_database_out_of_reach_is_a_warning_while_the_outbox_keeps_the_result(tmp_path):
    case = database_case(fast_procedure(tmp_path), tmp_path / "run", outbox=True)
    assert case.fault_exit == EXIT_PASS and case.notes == ["verdict PASS", "1 result(s) waiting in the outbox"], case
    deferred = [e for e in journal(tmp_path / "run") if e["event"] == "store_deferred"]
    assert len(deferred) == 1 and deferred[0]["level"] == "warning"
    case.resume_exit = EXIT_PASS  # nothing to resume: the result is kept
    _held(case)


def test_a_result_kept_nowhere_is_the_benchs_fault_not_a_pass(tmp_path):
    case = database_case(fast_procedure(tmp_path), tmp_path / "run", outbox=False)
    assert case.fault_exit == EXIT_BENCH_FAULT and case.notes == ["verdict PASS"], case
    assert "kept nowhere" in case.message or "not kept" in case.message, case.message
    assert [e for e in journal(tmp_path / "run") if e["event"] == "store_error"][0]["level"] == "error"
    case.resume_exit = EXIT_PASS  # nothing to resume: the run's own directory holds the result
    _held(case)


# ------------------------------------------------------------------------------------------ corrupted frames
def test_a_checksum_valid_corrupted_frame_every_500_loses_nothing(tmp_path):
    case = corrupted_frames_case(fast_procedure(tmp_path), tmp_path / "run", every=500)
    corrupted = int(case.notes[0].split()[0])
    assert corrupted >= 10, case.notes  # about 6000 frames in the run
    _held(case)  # each time stamp repaired from the counter: every mounting's samples on the grid, none lost

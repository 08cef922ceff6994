"""The fault-injection matrix (benchmarks/README_reliability.md has the full one): SIGKILL at 20 random points of
a simulated run, power cuts (everything after the last fsync dropped), a full disk on each file, the results
database out of reach. In every case nothing published is lost (0 samples), the table ends at rest, and the
resume ends with a result whose error against sim-truth.yaml is within its own sigma as an uninterrupted run's
is."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from benchctl.errors import EXIT_BENCH_FAULT, EXIT_PASS
from benchctl.recording import read_recording
from disk_faults import DiskFull
from fast_runs import FAST, Events, assert_complete_recording, fast_procedure, journal, run_sim, z_against_truth
from fault_harness import Bench, journal_lines, kill_at_point, lost_published, published, reference_points
from powercut import DurableDisk

N_KILLS = 20


def _z_ok(z: np.ndarray) -> None:
    """As an uninterrupted run: RMS error/sigma about 1, no parameter beyond 4.5 sigma (54 parameters)."""
    assert np.sqrt(np.mean(z**2)) < 1.8 and np.abs(z).max() < 4.5, z


@pytest.fixture(scope="module")
def bench():
    b = Bench(seed=3)
    yield b
    b.close()


@pytest.fixture(scope="module")
def reference(bench, tmp_path_factory):
    """An uninterrupted run on the bench: its journal length and its errors in sigma."""
    base = tmp_path_factory.mktemp("reference")
    proc = base / "fast-3.yaml"
    proc.write_text(FAST)
    run = base / "run"
    bench.write_truth(run)
    assert bench.start_controller(proc, run, resume=False).wait() == EXIT_PASS
    z = z_against_truth(run)
    _z_ok(z)
    return {"lines": journal_lines(run), "points": reference_points(run), "z": z, "procedure": proc}


# ------------------------------------------------------------------------------------------ SIGKILL
def test_sigkill_at_20_random_points_of_a_run(bench, reference, tmp_path):
    """One run killed 20 times at random points (its startup, prompts, ramps, segments, the solve), each resume
    killed again at the next point, the last one let finish: after every kill the table comes to rest by the
    drive's own watchdog, and what run.yaml had published is in the final recording sample for sample."""
    rng = np.random.default_rng(20)
    run = tmp_path / "run"
    bench.write_truth(run)
    # points along the uninterrupted run's journal; each resume is killed when it gets there
    points = np.sort(rng.integers(1, reference["lines"] + 1, size=N_KILLS))
    kills, befores = 0, []
    for point in points:
        controller = bench.start_controller(reference["procedure"], run, resume=(run / "run.yaml").exists())
        if not kill_at_point(controller, run, reference["points"], int(point)):
            break  # the run ended before this point
        kills += 1
        befores.append(published(run))
        snap = bench.at_rest()
        assert snap.idle and snap.rate_rad_s == 0.0, snap
    assert kills == N_KILLS
    meta = yaml.safe_load((run / "run.yaml").read_text())
    if meta.get("result") is None:  # (the last point may fall after the verdict: then nothing is left to do)
        final = bench.start_controller(reference["procedure"], run, resume=True)
        assert final.wait() == EXIT_PASS
    assert bench.at_rest().idle
    assert all(not lost_published(before, run) for before in befores)
    assert_complete_recording(run)
    _z_ok(z_against_truth(run))
    assert yaml.safe_load((run / "run.yaml").read_text())["status"] == "complete"


@pytest.mark.parametrize("fraction", [0.3, 0.55, 0.97])  # a spin of mounting 1, between mountings, the solve
def test_sigkill_then_resume_ends_with_the_result_of_an_uninterrupted_run(bench, reference, tmp_path, fraction):
    run = tmp_path / "run"
    bench.write_truth(run)
    controller = bench.start_controller(reference["procedure"], run, resume=False)
    assert kill_at_point(controller, run, reference["points"], int(fraction * reference["lines"]))
    before = published(run)
    assert bench.at_rest().idle
    assert bench.start_controller(reference["procedure"], run, resume=True).wait() == EXIT_PASS
    assert not lost_published(before, run)
    assert_complete_recording(run)
    _z_ok(z_against_truth(run))


# ------------------------------------------------------------------------------------------ power cut
class PowerCut(OSError):
    """Raised into the run after the power-cut state was taken: the original run just stops."""


@pytest.mark.parametrize("event, nth", [("step_end", 2), ("mounting_end", 2), ("segment_start", 7),
                                        ("run_end", 1)])
def test_power_cut_keeps_what_was_fsynced_and_the_resume_completes(tmp_path, monkeypatch, event, nth):
    procedure = fast_procedure(tmp_path)
    disk = DurableDisk(monkeypatch, tmp_path)
    run, cut = tmp_path / "run", tmp_path / "after-the-cut"
    seen = []

    def cut_power(entry, events):
        if entry["event"] == event and not seen:
            if sum(e["event"] == event for e in events.events) == nth:
                seen.append(published(run))
                disk.materialize(run, cut)
                raise PowerCut("power cut")

    result, snapshot, _ = run_sim(procedure, run, reporter=Events(cut_power))
    assert seen and snapshot.idle and snapshot.rate_rad_s == 0.0
    monkeypatch.undo()
    read_recording(cut)  # what the cut kept is whole: every segment it names lies in the samples it kept
    published_at_cut = published(cut)
    assert published_at_cut == seen[0]  # run.yaml and the samples it names were on the disk together
    result, snapshot, events = run_sim(procedure, cut, resume=True)
    assert result.exit_code == EXIT_PASS, result.message
    assert snapshot.idle and snapshot.rate_rad_s == 0.0
    assert not lost_published(published_at_cut, cut)
    assert_complete_recording(cut)
    _z_ok(z_against_truth(cut, result.calibration))


# ------------------------------------------------------------------------------------------ disk full
@pytest.mark.parametrize("name, budget", [("imu.csv", 250_000), ("table.csv", 3_000), ("journal.jsonl", 4_000),
                                          ("run.yaml.tmp", 8_000), ("calibration.yaml", 0)])
def test_a_full_disk_is_the_benchs_fault_and_the_run_resumes_once_there_is_room(tmp_path, monkeypatch, name, budget):
    procedure = fast_procedure(tmp_path)
    run = tmp_path / "run"
    disk = DiskFull(monkeypatch, name, budget)
    result, snapshot, _ = run_sim(procedure, run)
    assert disk.hits, f"the budget for {name} was never reached"
    assert result.exit_code == EXIT_BENCH_FAULT, result.message  # not 1 (FAIL), not a traceback
    assert "disk full (No space left on device)" in result.message
    assert snapshot.idle and snapshot.rate_rad_s == 0.0
    disk.free()
    monkeypatch.undo()
    if name == "calibration.yaml":  # the recording is complete: solving it again is what is left
        assert result.status == "complete" and not result.resumable
        from benchctl.cli import main

        assert main(["solve", str(run), "--method", "fft"]) == 0
        _z_ok(z_against_truth(run))
        return
    assert result.status == "aborted" and result.resumable, result.not_resumable_reason
    before = published(run)
    result, snapshot, _ = run_sim(procedure, run, resume=True)
    assert result.exit_code == EXIT_PASS, result.message
    assert snapshot.idle
    assert not lost_published(before, run)
    assert_complete_recording(run)
    _z_ok(z_against_truth(run, result.calibration))


# ------------------------------------------------------------------------------------------ database
def test_a_results_database_that_cannot_be_written_is_not_a_pass(tmp_path):
    procedure = fast_procedure(tmp_path)
    (tmp_path / "not-a-directory").write_text("a file where the database's directory should be")
    store = tmp_path / "not-a-directory" / "results.sqlite"
    result, snapshot, _ = run_sim(procedure, tmp_path / "run", store_path=store)
    assert result.exit_code == EXIT_BENCH_FAULT and result.verdict == "PASS"
    assert f"result not stored in {store}" in result.message
    assert (tmp_path / "run" / "calibration.yaml").exists() and snapshot.idle
    assert [e for e in journal(tmp_path / "run") if e["event"] == "store_error"][0]["level"] == "error"
    _z_ok(z_against_truth(tmp_path / "run", result.calibration))

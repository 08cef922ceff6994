"""Durable by construction: run.yaml names only samples already fsynced; a resume repairs every append-only file
the same way and records again a mounting whose data on disk does not hold."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from benchctl.errors import EXIT_PASS
from benchctl.operators import ScriptedOperator
from benchctl.recording import RecordingWriter, Segment, read_recording
from benchctl.recording_repair import repair_append_only
from fast_runs import assert_complete_recording, fast_procedure, journal, run_sim, z_against_truth
from powercut import DurableDisk


def _signals(n, t0=0.0):
    rng = np.random.default_rng(0)
    t = t0 + np.arange(n) / 100.0
    return t, np.array([0, 0, 9.81]) + 1e-3 * rng.standard_normal((n, 3)), 1e-3 * rng.standard_normal((n, 3))


# ------------------------------------------------------------------------------------------ the writer
def test_a_segment_reaches_run_yaml_only_after_its_samples_are_on_the_disk(tmp_path, monkeypatch):
    disk = DurableDisk(monkeypatch, tmp_path)
    w = RecordingWriter(tmp_path / "run", {"sample_rate_hz": 100.0}, ("counter",))
    t, a, g = _signals(300)
    w.append_imu(t[:250], a[:250], g[:250], counter=np.arange(250))  # flushed, not fsynced
    cut = read_recording(disk.materialize(tmp_path / "run", tmp_path / "cut-1"))
    assert cut.t.size == 0 and cut.segments == []  # a power cut now keeps nothing of them, and claims nothing
    w.add_segment(Segment(1, "stop", 0.5, 2.0))
    w.append_imu(t[250:], a[250:], g[250:], counter=np.arange(250, 300))  # after the publication: not durable
    cut = read_recording(disk.materialize(tmp_path / "run", tmp_path / "cut-2"))
    assert cut.segments == [Segment(1, "stop", 0.5, 2.0)] and cut.t.tobytes() == t[:250].tobytes()
    meta = yaml.safe_load((tmp_path / "run" / "run.yaml").read_text())
    assert meta["durable"]["imu.csv"] == (tmp_path / "cut-2" / "imu.csv").stat().st_size
    w.close()


def test_a_segment_beyond_the_written_samples_is_refused(tmp_path):
    with RecordingWriter(tmp_path / "run", {"sample_rate_hz": 100.0}) as w:
        with pytest.raises(ValueError, match="ends after the last sample written"):
            w.add_segment(Segment(1, "stop", 0.0, 1.0))
        t, a, g = _signals(50)
        w.append_imu(t, a, g)
        with pytest.raises(ValueError, match=r"ends after the last sample written \(t = 0.49 s\)"):
            w.add_segment(Segment(1, "stop", 0.0, 0.5))
        w.add_segment(Segment(1, "stop", 0.0, 0.49))


# ------------------------------------------------------------------------------------------ repair
def _durable_run(tmp_path):
    """A run directory with 200 durable samples, a table record and a journal, closed."""
    w = RecordingWriter(tmp_path / "run", {"sample_rate_hz": 100.0}, ("counter",))
    t, a, g = _signals(200)
    w.append_imu(t, a, g, counter=np.arange(200))
    w.append_table([0.0, 1.0], [0.0, 0.5], [0.0, 0.5])
    w.journal("step_end", step=1)
    w.add_segment(Segment(1, "stop", 0.0, 1.99))
    w.close()
    return tmp_path / "run", {name: (tmp_path / "run" / name).read_bytes()
                              for name in ("imu.csv", "table.csv", "journal.jsonl")}


ROW = b"2.0,0.1,0.2,9.8,0,0,0,200\n"


@pytest.mark.parametrize("name, tail, kept, reason", [
    ("imu.csv", b"2.0,0.1,0.2", b"", "a last line cut short"),
    ("imu.csv", ROW + b"\x00" * 4096, ROW, "a last line cut short"),  # zeros the file system left after a row
    ("imu.csv", b"\x00" * 100 + b"\n2.01,0,0,9.8,0,0,0,201\n", b"", "a row of 1 fields, expected 8"),
    ("imu.csv", b"2.0,0.1,0.2,9.8,0,0,nan,200\n", b"", "a row with a non-finite required value"),
    ("imu.csv", b"1.5,0.1,0.2,9.8,0,0,0,200\n", b"", "a row whose time 1.5 s is not after 1.99 s"),
    ("imu.csv", b"2.0,x,0.2,9.8,0,0,0,200\n" + ROW, b"", "a row whose required columns are not numbers"),
    ("imu.csv", b"2.0,\xff,0.2,9.8,0,0,0,200\n", b"", "a row that is not text"),
    ("table.csv", b"2.0,1.0", b"", "a last line cut short"),
    ("journal.jsonl", b'{"wall": "2026-12-14T16:00:00Z", "ev', b"", "a last line cut short"),
    ("journal.jsonl", b'{"event": "x"}\nnot json\n{"event": "y"}\n', b'{"event": "x"}\n',
     "a line that is not a JSON object"),
])
def test_every_append_only_file_is_repaired_the_same_way(tmp_path, name, tail, kept, reason):
    run, before = _durable_run(tmp_path)
    with open(run / name, "ab") as fh:
        fh.write(tail)
    w = RecordingWriter.reopen(run)
    assert [r["file"] for r in w.repairs] == [name] and w.repairs[0]["reason"].startswith(reason)
    w.close()
    after = (run / name).read_bytes()
    assert after[: len(before[name]) + len(kept)] == before[name] + kept  # the rest is the reopen's own lines
    if name != "journal.jsonl":
        assert after == before[name] + kept
    rec = read_recording(run)
    assert rec.t.size == 200 + (name == "imu.csv" and kept == ROW)
    assert rec.segments == [Segment(1, "stop", 0.0, 1.99)]


def test_the_durable_part_is_kept_and_a_shorter_file_is_said(tmp_path):
    run, before = _durable_run(tmp_path)
    meta = yaml.safe_load((run / "run.yaml").read_text())
    durable = meta["durable"]["imu.csv"]
    assert durable == len(before["imu.csv"])
    (run / "imu.csv").write_bytes(before["imu.csv"][:durable - 30])  # the disk lost durable bytes
    report = repair_append_only(run / "imu.csv", durable)
    assert report["reason"] == f"a last line cut short; the file is shorter than the {durable} bytes run.yaml says " \
                               "were on disk"


# ------------------------------------------------------------------------------------------ resume verification
def test_resume_records_again_a_complete_mounting_whose_samples_are_missing(tmp_path):
    procedure = fast_procedure(tmp_path)
    run = tmp_path / "run"
    result, snapshot, _ = run_sim(procedure, run, operator=ScriptedOperator(["yes", "yes", "abort"]))
    assert result.status == "aborted" and result.resumable and snapshot.idle
    # five samples inside mounting 1's spin vanish from imu.csv; a torn line ends the journal
    rec = read_recording(run)
    spin = [s for s in rec.segments if s.mounting == 1 and s.kind == "spin"][0]
    k = rec.segment_samples(spin).start + 100
    lines = (run / "imu.csv").read_text().splitlines(keepends=True)
    del lines[k + 1: k + 6]
    (run / "imu.csv").write_text("".join(lines))
    with open(run / "journal.jsonl", "a") as fh:
        fh.write('{"wall": "2026-')

    result, snapshot, events = run_sim(procedure, run, resume=True)
    assert result.exit_code == EXIT_PASS, result.message
    assert snapshot.idle and snapshot.rate_rad_s == 0.0
    rerecord = [e for e in events.events if e["event"] == "mounting_rerecord"]
    assert [e["mounting"] for e in rerecord] == [1] and "5 sample(s) missing after t =" in rerecord[0]["reason"]
    repairs = [e for e in events.events if e["event"] == "repair"]
    assert [e["file"] for e in repairs] == ["journal.jsonl"]
    resumed = next(e for e in events.events if e["event"] == "run_resume")
    assert resumed["completed_mountings"] == [2]
    rec = assert_complete_recording(run)
    new_spin = [s for s in rec.segments if s.mounting == 1 and s.kind == "spin"][0]
    assert new_spin.start > rec.t[k]  # recorded again after everything on disk, not into the old data
    assert all(json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines())
    z = z_against_truth(run, result.calibration)
    assert np.sqrt(np.mean(z**2)) < 2.0 and np.abs(z).max() < 5.0
    assert journal(run)[-1]["event"] == "verdict"

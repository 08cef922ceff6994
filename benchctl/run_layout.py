"""The layout of a run with several DUTs (DESIGN.md section 8): ``RUN/run.yaml`` lists the DUTs, each DUT is a
complete ``benchctl-recording/1`` directory ``RUN/<serial>/``, the table's own record and the journal stay at the
top::

    RUN/run.yaml        format benchctl-run/1: procedure, station, status, duts: [{position, serial, dir, status,
                        completed_mountings, verdict}]   (replaced atomically, like a recording's run.yaml)
    RUN/journal.jsonl   every event of the run; an event of one DUT carries dut: SERIAL and position
    RUN/table.csv       t (s, host clock of the run), angle_rad, rate_rad_s
    RUN/<serial>/       run.yaml, imu.csv, table.csv (on that IMU's clock), journal.jsonl (its own events),
                        calibration.yaml, report.html, sim-truth.yaml (simulated)

A single-IMU run keeps the layout it always had (``RUN/`` is the recording). :func:`dut_dirs` gives the
recordings of either kind, so ``benchctl solve RUN`` works on both.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import yaml

from benchctl.recording import (TABLE_COLUMNS, RecordingError, _format_rows, fsync_dir, _last_value, _lock_run_dir,
                                _plain, utc_now_iso)
from benchctl.recording_repair import repair_append_only

RUN_FORMAT = "benchctl-run/1"


class RunIndexWriter:
    """Writes the top of a several-DUT run: run.yaml (the DUTs), journal.jsonl and table.csv (host clock)."""

    def __init__(self, run_dir: str | os.PathLike, meta: dict, *, _reopen: bool = False):
        self.run_dir = Path(run_dir)
        meta = _plain(dict(meta))
        meta.pop("format", None)
        self.meta = {"format": RUN_FORMAT, **meta}
        self.closed = False
        if not _reopen:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock_file = _lock_run_dir(self.run_dir)
        if not _reopen and (self.run_dir / "run.yaml").exists():
            self._lock_file.close()
            raise FileExistsError(f"{self.run_dir}: already holds a run (run.yaml); choose a new directory or "
                                  "resume it")
        table_path = self.run_dir / "table.csv"
        # after a crash or a power cut: each file cut after its last valid line (the index publishes no data,
        # so nothing here is trusted as durable without being read)
        self.repairs = [r for r in (repair_append_only(self.run_dir / name) for name in ("table.csv",
                                                                                          "journal.jsonl")) if r]
        self.last_table_t = _last_value(table_path)
        self._table = open(table_path, "a", encoding="utf-8")
        if table_path.stat().st_size == 0:
            self._table.write(",".join(TABLE_COLUMNS) + "\n")
            self._table.flush()
        self._journal = open(self.run_dir / "journal.jsonl", "a", encoding="utf-8")
        if not _reopen:
            fsync_dir(self.run_dir.parent)  # the run directory itself survives a power cut
        self._write_yaml()

    @classmethod
    def reopen(cls, run_dir: str | os.PathLike) -> "RunIndexWriter":
        """Continue an existing several-DUT run (``benchctl run --resume``)."""
        meta = read_run_index(run_dir)
        return cls(run_dir, meta, _reopen=True)

    def update_meta(self, **keys) -> None:
        """Set top-level run.yaml keys (not ``format``) and rewrite it."""
        if "format" in keys:
            raise ValueError("update_meta: 'format' is managed by the writer")
        self.meta.update(_plain(keys))
        self._write_yaml()

    def journal(self, event: str, /, **fields) -> dict:
        entry = {"wall": utc_now_iso(), "event": event, **_plain(fields)}
        self._journal.write(json.dumps(entry, default=str) + "\n")
        self._journal.flush()
        return entry

    def append_table(self, t, angle_rad, rate_rad_s) -> None:
        """Turntable feedback at host clock time ``t`` (s), strictly after the last row."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.last_table_t is not None and t[0] <= self.last_table_t:
            return
        self._table.write(_format_rows([t, np.broadcast_to(np.asarray(angle_rad, float), t.shape),
                                        np.broadcast_to(np.asarray(rate_rad_s, float), t.shape)]))
        self._table.flush()
        self.last_table_t = float(t[-1])

    def _write_yaml(self) -> None:
        text = yaml.safe_dump(self.meta, sort_keys=False, allow_unicode=True, width=120)
        tmp = self.run_dir / "run.yaml.tmp"
        for fh in (self._table, self._journal):
            fh.flush()
            os.fsync(fh.fileno())
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.run_dir / "run.yaml")
        fsync_dir(self.run_dir)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for fh in (self._table, self._journal, self._lock_file):
            fh.close()


def read_run_index(run_dir: str | os.PathLike) -> dict:
    """The top run.yaml of a several-DUT run (raises RecordingError when it is not one)."""
    from benchctl.yamlpos import YamlDocument

    path = Path(run_dir) / "run.yaml"
    meta = YamlDocument.from_file(path, RecordingError, what="run.yaml").data
    if not isinstance(meta, dict) or meta.get("format") != RUN_FORMAT:
        raise RecordingError(f"{path}: expected format {RUN_FORMAT!r} (a run of several DUTs)")
    duts = meta.get("duts")
    if not isinstance(duts, list) or not all(isinstance(d, dict) and "position" in d for d in duts):
        raise RecordingError(f"{path}: duts: expected a list of {{position, serial, dir, status}}")
    return meta


def is_multi_run(run_dir: str | os.PathLike) -> bool:
    """True when ``run_dir``'s run.yaml is the index of a several-DUT run."""
    try:
        with open(Path(run_dir) / "run.yaml", "rb") as fh:  # bytes: a file that is not UTF-8 is the reader's to say
            head = fh.read(4096)
    except OSError:
        return False
    return f"format: {RUN_FORMAT}".encode() in head


def dut_dirs(run_dir: str | os.PathLike) -> list[tuple[str, Path]]:
    """(position, recording directory) of every DUT recorded in a run: the run itself for a single-IMU run,
    each ``RUN/<serial>/`` that has a recording for a several-DUT run."""
    run_dir = Path(run_dir)
    if not is_multi_run(run_dir):
        return [("", run_dir)]
    meta = read_run_index(run_dir)
    return [(str(d["position"]), run_dir / d["dir"]) for d in meta["duts"]
            if d.get("dir") and (run_dir / d["dir"] / "imu.csv").exists()]


def run_exit_code(dut_exit_codes: list[int], run_code: int | None = None) -> int:
    """A several-DUT run's exit code (DESIGN.md section 8): the worst of its DUTs' and, when the run itself did
    not complete, of its own ``run_code`` (2 aborted, 3 a bench fault): 3 bench fault > 2 aborted > 1 FAIL > 0
    PASS or MARGINAL. One DUT aborted while the others passed therefore exits 2: the run needs a ``--resume``;
    each DUT's own code and verdict are in ``--json``'s result (and run.yaml), so a line script releases the units
    that passed."""
    from benchctl.errors import EXIT_PASS

    return max([*dut_exit_codes, *([] if run_code is None else [run_code])], default=EXIT_PASS)


def run_verdict(dut_verdicts: list[str | None]) -> str | None:
    """A several-DUT run's verdict: None while some DUT has none (aborted, not solved), else the worst of theirs
    (FAIL > MARGINAL > PASS)."""
    if not dut_verdicts or None in dut_verdicts:
        return None
    return "FAIL" if "FAIL" in dut_verdicts else "MARGINAL" if "MARGINAL" in dut_verdicts else "PASS"

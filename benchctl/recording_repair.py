"""Repair of a run directory's append-only files before a resume: ``imu.csv``, ``table.csv``, ``journal.jsonl``.

After a crash (SIGKILL, a full disk) a file can end in a line cut short; after a power cut it can also lose
everything written since its last fsync, or end in bytes the file system never wrote (zeros). The writer
(:class:`benchctl.recording.RecordingWriter`) fsyncs the files before every run.yaml rewrite and records their
sizes there (``durable``), so the repair is the same for every file: keep the durable part as it is, then
keep whole valid lines after it while they last, and cut the file at the first that is not (every later line
came after a hole or a torn write). A valid line is a CSV row with the header's number of fields, finite
required columns and a time after the previous row's, or a JSON object.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from benchctl.errors import InputError

REQUIRED_NUMBERS = {"imu.csv": 7, "table.csv": 3}  # t, ax..gz / t, angle_rad, rate_rad_s


class RepairError(InputError):
    """An append-only file that cannot be repaired (its header is gone); the message names it."""


def repair_append_only(path: Path, durable_bytes: int | None = None) -> dict | None:
    """Cut ``path`` after its last valid line (module docstring); None when nothing had to go, else what was
    removed: ``{file, kept_bytes, removed_bytes, removed_lines, reason}``."""
    path = Path(path)
    if not path.is_file():
        return None
    is_csv = path.name in REQUIRED_NUMBERS
    with open(path, "rb+") as fh:
        data_start, ncol = 0, 0
        if is_csv:
            header = fh.readline()
            if not header.endswith(b"\n") and path.name == "table.csv":  # no row kept: as if it never was
                fh.close()
                path.unlink()
                return {"file": path.name, "kept_bytes": 0, "removed_bytes": len(header), "removed_lines": 1,
                        "reason": "an empty file or a header cut short"}
            if not header.endswith(b"\n"):
                raise RepairError(f"{path}:1: the header line is incomplete; expected the column names (the run "
                                  "cannot be resumed; start it again)")
            data_start, ncol = len(header), header.count(b",") + 1
        size = os.fstat(fh.fileno()).st_size
        start = data_start
        note = ""
        if isinstance(durable_bytes, int) and not isinstance(durable_bytes, bool) and durable_bytes > data_start:
            fh.seek(durable_bytes - 1)
            if durable_bytes > size:
                note = f"; the file is shorter than the {durable_bytes} bytes run.yaml says were on disk"
            elif fh.read(1) != b"\n":  # not where a line ended: the file was changed since; trust none of it
                note = f"; byte {durable_bytes} (the durable size run.yaml gives) is not a line's end"
            else:
                start = durable_bytes
        prev_t = _last_time(fh, data_start, start) if is_csv else None
        fh.seek(start)
        tail = fh.read()
        keep, lines, reason = 0, 0, ""
        for line in tail.splitlines(keepends=True):
            if not line.endswith(b"\n"):
                reason = "a last line cut short"
                break
            problem = _csv_problem(line, ncol, REQUIRED_NUMBERS[path.name], prev_t) if is_csv else _json_problem(line)
            if isinstance(problem, str):
                reason = problem
                break
            if is_csv:
                prev_t = problem
            keep += len(line)
            lines += 1
        removed = len(tail) - keep
        if not removed:
            return None
        fh.truncate(start + keep)
        fh.flush()
        os.fsync(fh.fileno())
    removed_lines = tail[keep:].count(b"\n") + (0 if tail.endswith(b"\n") else 1)
    return {"file": path.name, "kept_bytes": start + keep, "removed_bytes": removed, "removed_lines": removed_lines,
            "reason": reason + note}


def _last_time(fh, data_start: int, end: int) -> float | None:
    """t of the last row before byte ``end`` (the durable part), or None."""
    if end <= data_start:
        return None
    back = min(end - data_start, 4096)
    fh.seek(end - back)
    chunk = fh.read(back)
    rows = chunk.rstrip(b"\n").rsplit(b"\n", 1)
    try:
        return float(rows[-1].split(b",", 1)[0])
    except ValueError:
        return None


def _csv_problem(line: bytes, ncol: int, n_required: int, prev_t: float | None) -> str | float:
    """The row's time if ``line`` is a valid row, else what is wrong with it."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        return "a row that is not text (bytes the file system never wrote)"
    fields = text.rstrip("\r\n").split(",")
    if len(fields) != ncol:
        return f"a row of {len(fields)} fields, expected {ncol}"
    try:
        numbers = [float(f) for f in fields[:n_required]]
    except ValueError:
        return "a row whose required columns are not numbers"
    if not all(math.isfinite(x) for x in numbers):
        return "a row with a non-finite required value"
    if prev_t is not None and not numbers[0] > prev_t:
        return f"a row whose time {numbers[0]!r} s is not after {prev_t!r} s"
    return numbers[0]


def _json_problem(line: bytes) -> str | None:
    try:
        entry = json.loads(line)
    except (ValueError, UnicodeDecodeError):
        return "a line that is not a JSON object"
    return None if isinstance(entry, dict) else "a line that is not a JSON object"

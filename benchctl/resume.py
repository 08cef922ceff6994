"""Resuming an aborted run: what ``--resume`` needs, whether a run can be resumed at all, and the check of
every mounting already recorded against the samples on disk.

A mounting counts as done on resume only when run.yaml lists it complete *and* its data holds: one segment per
step of the procedure, of the step's kind and length, inside the samples of ``imu.csv``, and those samples
continuous from the mounting's first segment to its last (the EKF integrates through the ramps; no sample
missing by time or by packet counter). A mounting that fails is recorded again (its segments dropped, its old
samples left where they are, outside every segment); the resumed samples always come after every sample on
disk (``Runner._align_clock_on_resume``), so they never fall into an old segment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.errors import BenchctlError, InputError, RunAborted


def resume_info(run_dir: str | Path) -> dict:
    """What ``--resume`` needs from an aborted run: run.yaml as written (``meta``) and the mountings it lists
    complete (``completed``, 0-based; for a several-DUT run ``duts``: per fixture position its own recording's).
    A run that is complete and has its result has nothing to resume; a single-IMU run whose recording is complete
    but was never solved (killed while solving) resumes into the solve."""
    from benchctl.run_layout import RUN_FORMAT

    run_dir = Path(run_dir)
    doc = _run_yaml(run_dir / "run.yaml")
    meta = doc.data
    if not isinstance(meta, dict) or not isinstance(meta.get("procedure"), dict):
        raise InputError(f"{run_dir / 'run.yaml'}: not a run made by benchctl run (no 'procedure' entry)")
    several = meta.get("format") == RUN_FORMAT
    if meta.get("status") == "complete" and (several or meta.get("result") is not None):
        raise RunAborted(f"{run_dir}: the run is complete; nothing to resume (solve it with benchctl solve)")
    if several:
        return _multi_resume_info(run_dir, meta)
    return {"meta": meta, "completed": _completed(doc, meta)}


def _run_yaml(path: Path):
    from benchctl.yamlpos import YamlDocument

    if not path.is_file():
        raise InputError(f"{path}: no such file; expected the directory of a run made by benchctl run")
    return YamlDocument.from_file(path, InputError, what="run.yaml")


def _completed(doc, meta: dict) -> list[int]:
    """The 0-based mountings ``progress.completed_mountings`` lists, each checked to be a mounting number."""
    progress = meta.get("progress") if isinstance(meta.get("progress"), dict) else {}
    total = progress.get("total_mountings")
    numbers = progress.get("completed_mountings") or []
    if not isinstance(numbers, list):
        raise doc.error(("progress", "completed_mountings"), f"expected a list of mounting numbers, got {numbers!r}")
    completed = []
    for number in numbers:
        if not isinstance(number, int) or isinstance(number, bool) or number < 1 or (
                isinstance(total, int) and number > total):
            raise doc.error(("progress", "completed_mountings"), f"expected mounting numbers 1..{total}, got "
                                                                  f"{number!r}")
        completed.append(number - 1)
    return sorted(set(completed))


def _multi_resume_info(run_dir: Path, meta: dict) -> dict:
    """Per fixture position: the mountings its own recording completed (0-based), from ``RUN/<serial>/run.yaml``
    (the DUT's recording is what counts, not the index)."""
    duts_raw = meta.get("duts")
    if not isinstance(duts_raw, list) or not all(isinstance(d, dict) and "position" in d for d in duts_raw):
        raise InputError(f"{run_dir / 'run.yaml'}: duts: expected a list of {{position, serial, dir, status}}")
    duts = {}
    for entry in duts_raw:
        completed: list[int] = []
        sub = run_dir / str(entry.get("dir")) if entry.get("dir") else None
        if sub is not None and (sub / "run.yaml").exists():
            doc = _run_yaml(sub / "run.yaml")
            completed = _completed(doc, doc.data if isinstance(doc.data, dict) else {})
        duts[str(entry["position"])] = {"completed": completed, "status": entry.get("status"),
                                        "serial": entry.get("serial"), "dir": entry.get("dir")}
    return {"meta": meta, "completed": [], "duts": duts}


def resumability(run_dir: str | Path) -> tuple[bool, str]:
    """(True, "") when ``benchctl run --resume RUN`` can continue this run as it is on disk now, else (False,
    why not): no run.yaml, a complete run, the procedure file gone or changed."""
    from benchctl.procedure import load_procedure

    try:
        info = resume_info(run_dir)
        proc_meta = info["meta"]["procedure"]
        if not proc_meta.get("file"):
            return False, "run.yaml names no procedure file"
        procedure = load_procedure(proc_meta["file"])
        if procedure.sha256 != proc_meta.get("sha256"):
            return False, f"{proc_meta['file']} changed since the run started"
    except BenchctlError as exc:
        return False, str(exc)
    return True, ""


def verify_mountings(writer, procedure, completed: list[int]) -> tuple[list[int], list[dict]]:
    """The mountings of ``completed`` (0-based) whose data holds (module docstring), and a
    ``{mounting, reason}`` for each that does not."""
    if not completed:
        return [], []
    rate = float(writer.meta["sample_rate_hz"])
    t, counter = _times_and_counters(writer.run_dir / "imu.csv")
    good, problems = [], []
    for index in completed:
        reason = _mounting_problem(index, procedure, writer.segments, t, counter, rate)
        if reason is None:
            good.append(index)
        else:
            problems.append({"mounting": index + 1, "reason": reason})
    return good, problems


def _times_and_counters(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """t and the packet counter of every row (the recording reader's parser: a malformed row is a located
    error naming the line)."""
    from benchctl.recording import REQUIRED_COLUMNS, _read_csv

    columns, data, _ = _read_csv(path, REQUIRED_COLUMNS)
    counter = data[:, columns.index("counter")] if "counter" in columns else None
    return data[:, 0].copy(), counter


def _mounting_problem(index: int, procedure, segments, t: np.ndarray, counter, rate: float) -> str | None:
    number = index + 1
    steps = procedure.mountings[index].steps
    segs = sorted((s for s in segments if s.mounting == number), key=lambda s: s.start)
    if len(segs) != len(steps):
        return f"{len(segs)} segment(s) in run.yaml, the procedure has {len(steps)} step(s)"
    period = 1.0 / rate
    for j, (seg, step) in enumerate(zip(segs, steps)):
        if seg.kind != step.kind:
            return f"segment {j + 1} is a {seg.kind}, step {j + 1} of the procedure a {step.kind}"
        if abs((seg.end - seg.start) - step.duration_s) > 1.5 * period:
            return (f"segment {j + 1} lasts {seg.end - seg.start:.6g} s, the step {step.duration_s:g} s")
    lo, hi = segs[0].start, segs[-1].end
    if t.size == 0 or lo < t[0] or hi > t[-1]:
        last = float(t[-1]) if t.size else None
        return f"its segments ({lo:.6g} to {hi:.6g} s) are not all in imu.csv (last sample at t = {last} s)"
    i0 = int(np.searchsorted(t, lo, side="left"))
    i1 = int(np.searchsorted(t, hi, side="right"))
    if t[i0] != lo or t[i1 - 1] != hi:
        return "its segment boundaries are not sample times of imu.csv"
    dt = np.diff(t[i0:i1])
    if dt.size and dt.max() > 1.5 * period:
        k = int(np.argmax(dt))
        return f"{dt[k] * rate - 1:.0f} sample(s) missing after t = {t[i0 + k]!r} s"
    if counter is not None:
        c = counter[i0:i1]
        if np.all(c >= 0):
            steps_c = np.mod(np.diff(c), 65536)
            if steps_c.size and np.any(steps_c != 1):
                k = int(np.flatnonzero(steps_c != 1)[0])
                return f"the packet counter jumps from {int(c[k])} to {int(c[k + 1])} after t = {t[i0 + k]!r} s"
    return None

"""One run of the station driven from the web: the runner in a worker thread, its operator and reporter the page.

:class:`WebRun` holds what the page and the JSON API read (status, the open prompt, mounting, step, progress,
verdict, the journal's events, the live signals of the last 30 s); :class:`WebOperator` answers the runner's
questions from ``POST /confirm`` and ``/abort``; :class:`WebReporter` keeps the events and the progress.

Signals reach only the main thread, so the web Abort asks the runner for the safe pause of a first Ctrl-C
(:meth:`benchctl.interrupts.Interrupts.request_stop`): the runner brings the table to rest at its next check,
asks its operator, who answers abort, and the table ends disabled. At a prompt the wait itself ends.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchctl.interrupts import Interrupts
from benchctl.procedure import Mounting
from benchctl.web.drawing import mounting_svg

LIVE_WINDOW_S = 30.0  # s of signals the page shows
LIVE_STEP_S = 0.1  # s of clock between two live points

ABORT_SOURCE = "the Abort button of the web page"


class WebOperator:
    """Answers the runner from the page. ``confirm_mounting`` opens a prompt and waits for ``answer``."""

    def __init__(self, run: "WebRun"):
        self.run = run

    def _ask(self, prompt: dict) -> str:
        run = self.run
        with run.cond:
            if run.abort_requested:
                return "abort"
            run.prompt, run.answer = prompt, None
            run.changed()
            while run.answer is None and not run.abort_requested:
                run.cond.wait(0.5)
            answer = "abort" if run.abort_requested else run.answer
            run.prompt = None
            run.changed()
            return answer

    def confirm_mounting(self, index: int, total: int, mounting: Mounting) -> bool:
        return self._ask({"kind": "mounting", "mounting": index + 1, "total": total, "name": mounting.name,
                          "axis": mounting.axis, "text": mounting.prompt, "answers": ["yes", "abort"],
                          "drawing": mounting_svg(mounting.axis, mounting.prompt)}) == "yes"

    def after_interrupt(self) -> str:
        """The only interrupt a run in a worker thread gets is the page's Abort (signals reach the main thread
        only): the table is at rest by now, and the answer is abort."""
        return "abort"


class WebReporter:
    def __init__(self, run: "WebRun"):
        self.run = run

    def event(self, entry: dict) -> None:
        self.run.on_event(entry)

    def progress(self, state: dict) -> None:
        self.run.on_progress(state)

    def close(self) -> None:
        pass


@dataclass
class WebRun:
    """The state of one run as the page and the API see it."""

    id: str
    procedure: str
    dut: str
    operator: str
    run_dir: Path
    bench_total_s: float
    status: str = "running"  # running | waiting | complete | aborted | failed
    prompt: dict | None = None
    answer: str | None = None
    mounting: int | None = None
    total_mountings: int = 0
    step: str | None = None
    progress: dict = field(default_factory=dict)
    verdict: str | None = None
    checks: list = field(default_factory=list)
    message: str = ""
    abort_requested: bool = False
    events: list = field(default_factory=list)
    started: float = field(default_factory=time.time)
    interrupts: Interrupts = field(default_factory=Interrupts)
    # the live signals: (t s, table rate rad/s, commanded rad/s, |f'| m/s^2, |w'| rad/s)
    live: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4 * int(LIVE_WINDOW_S / LIVE_STEP_S)))
    version: int = 0
    runner: object = None
    table: dict | None = None  # the table as the run left it (rate, enabled, at_rest)

    def __post_init__(self):
        self.cond = threading.Condition()

    # -- from the runner's thread ---------------------------------------------------------------------------
    def changed(self) -> None:
        """Called with ``cond`` held: wake the waiters (event streams, answers)."""
        self.version += 1
        self.cond.notify_all()

    def on_event(self, entry: dict) -> None:
        with self.cond:
            self.events.append(entry)
            name = entry.get("event")
            if name == "prompt":
                self.mounting = entry.get("mounting")
            elif name == "mounting_start":
                self.mounting = entry.get("mounting")
            elif name == "step_start":
                what = (f"spin {entry['rate_rad_s']:g} rad/s" if entry.get("kind") == "spin" else "stop")
                self.step = f"mounting {entry['mounting']} step {entry['step']}: {what} for {entry['duration_s']:g} s"
            elif name == "table_disabled":
                self.step = "All mountings done, table at rest: solving the calibration"
            elif name == "verdict":
                self.verdict = entry.get("verdict")
                self.checks = [{"name": c[0], "value": c[1], "limit": c[2], "verdict": c[3]}
                               for c in entry.get("checks", [])]
            self.changed()

    def on_progress(self, state: dict) -> None:
        sample = None
        try:
            sample = self.runner.recorder.last_sample  # the (first) IMU's latest sample
        except (AttributeError, IndexError):
            pass
        with self.cond:
            self.progress = {k: state.get(k) for k in ("step", "rate_rad_s", "target_rad_s", "left_s",
                                                       "bench_done_s", "bench_total_s", "samples")}
            t = state.get("t")
            if t is not None and (not self.live or t - self.live[-1][0] >= LIVE_STEP_S):
                f_norm = w_norm = None
                if sample is not None:
                    f_norm = sum(a * a for a in sample[1]) ** 0.5
                    w_norm = sum(w * w for w in sample[2]) ** 0.5
                self.live.append((float(t), state.get("rate_rad_s"), state.get("target_rad_s"), f_norm, w_norm))
            self.changed()

    # -- from the web -------------------------------------------------------------------------------------
    def confirm(self, answer: str | None = None) -> dict:
        """Answer the open prompt (default: its first answer, 'yes' or 'continue'); ValueError if none is open
        or the answer is not one it takes."""
        with self.cond:
            if self.prompt is None:
                raise LookupError("no open prompt")
            allowed = self.prompt["answers"]
            answer = answer or allowed[0]
            if answer not in allowed:
                raise ValueError(f"answer {answer!r}; expected one of {', '.join(allowed)}")
            self.answer = answer
            self.changed()
            return {"prompt": self.prompt["kind"], "answer": answer}

    def abort(self) -> None:
        with self.cond:
            self.abort_requested = True
            self.changed()
        self.interrupts.request_stop(ABORT_SOURCE)

    # -- for the API ---------------------------------------------------------------------------------------
    def public_status(self) -> str:
        if self.status == "running" and self.prompt is not None:
            return "waiting"
        return self.status

    def state(self, live: bool = False) -> dict:
        with self.cond:
            done = self.progress.get("bench_done_s") or 0.0
            total = self.progress.get("bench_total_s") or self.bench_total_s or 1.0
            fraction = 1.0 if self.status == "complete" else min(1.0, done / total) if total else 0.0
            prompt = None
            if self.prompt is not None:
                prompt = {k: v for k, v in self.prompt.items() if k != "drawing" or live}
            out = {"id": self.id, "status": self.public_status(), "prompt": prompt, "mounting": self.mounting,
                   "total_mountings": self.total_mountings, "step": self.step,
                   "progress": {"fraction": fraction, "bench_done_s": done, "bench_total_s": total,
                                "bench_left_s": max(0.0, total - done) if fraction < 1 else 0.0,
                                "rate_rad_s": self.progress.get("rate_rad_s"),
                                "samples": self.progress.get("samples")},
                   "verdict": self.verdict, "checks": self.checks, "message": self.message,
                   "procedure": self.procedure, "dut": self.dut, "operator": self.operator,
                   "run_dir": str(self.run_dir), "events": len(self.events), "table": self.table,
                   "report": f"/runs/{self.run_dir.name}/report.html" if (self.run_dir / "report.html").exists()
                   else None}
            if live:
                out["live"] = [list(p) for p in self.live if self.live and p[0] >= self.live[-1][0] - LIVE_WINDOW_S]
            return out

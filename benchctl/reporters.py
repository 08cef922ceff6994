"""How a run shows itself while it happens: a Reporter gets every journal event and the progress state.

``NullReporter`` (library use), ``ConsoleReporter`` (a technician at a terminal), ``JsonReporter`` (``--json``,
one object per line for automation).
"""

from __future__ import annotations

import json
import sys
import time
from typing import Protocol

class Reporter(Protocol):
    def event(self, entry: dict) -> None: ...
    def progress(self, state: dict) -> None: ...
    def close(self) -> None: ...


class NullReporter:
    def event(self, entry):
        pass

    def progress(self, state):
        pass

    def close(self):
        pass


class JsonReporter:
    """One JSON object per line: every journal event, and progress at most every ``period_wall_s``."""

    def __init__(self, stream=sys.stdout, period_wall_s: float = 1.0):
        self.stream = stream
        self.period_wall_s = period_wall_s
        self._last = 0.0

    def event(self, entry: dict) -> None:
        self.stream.write(json.dumps(entry, default=str) + "\n")
        self.stream.flush()

    def progress(self, state: dict) -> None:
        now = time.monotonic()
        if now - self._last >= self.period_wall_s:
            self._last = now
            self.event({"event": "progress", **state})

    def close(self) -> None:
        pass


def clock_text(seconds: float) -> str:
    """A duration for a technician: 1:05:09, 4:07, 0:09."""
    seconds = max(0, int(round(seconds)))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


def bench_left_s(state: dict) -> float:
    """Bench time still to run (s): the plan's total less what is done (the current step by the clock)."""
    return max(0.0, float(state.get("bench_total_s") or 0.0) - float(state.get("bench_done_s") or 0.0))


class ConsoleReporter:
    """Readable lines for events and, on a terminal, a progress bar (rich) kept below them:
    ``mounting 2 step 2/3  ━━━━━━━━━━━━━━━━╺━━━━━━━━━━━━━  45%  3:12 of bench time left  rate +2.000 rad/s``.
    The bar is taken down while the operator is asked something (a prompt, after Ctrl-C), so the question
    reads as plain lines. Not a terminal: plain lines only."""

    QUIET = {"rate_reached", "table_disabled", "imu_streaming", "prompt", "answer", "segment_start", "verdict",
             "recording_paused", "recording_resumed"}
    ASKS = {"prompt", "interrupt", "run_end", "fault", "abort", "error"}  # the bar goes down before these

    def __init__(self, stream=sys.stdout, bench_total_s: float | None = None, tty: bool | None = None,
                 width: int | None = None):
        self.stream = stream
        self.bench_total_s = bench_total_s or 0.0
        self.tty = bool(getattr(stream, "isatty", lambda: False)()) if tty is None else tty
        self._progress = None
        self._task = None
        self.width = width  # columns (default: the terminal's)

    def _start_bar(self):
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn

        console = Console(file=self.stream, highlight=False, force_terminal=True, width=self.width)
        self._progress = Progress(TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(),
                                  TextColumn("{task.fields[left]} of bench time left"),
                                  TextColumn("{task.fields[detail]}"), console=console, transient=True,
                                  redirect_stdout=False, redirect_stderr=False, refresh_per_second=5)
        self._task = self._progress.add_task("", total=self.bench_total_s or 1.0, left="", detail="")
        self._progress.start()

    def _stop_bar(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def _write(self, text: str) -> None:
        if self._progress is not None:
            self._progress.console.print(text, markup=False, highlight=False)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def event(self, entry: dict) -> None:
        name = entry.get("event")
        if name in self.ASKS:
            self._stop_bar()
        if name in self.QUIET:
            return
        fields = {k: v for k, v in entry.items() if k not in ("wall", "event", "level", "message")}
        level = entry.get("level", "info")
        prefix = {"warning": "WARNING ", "error": "ERROR "}.get(level, "")
        text = entry.get("message")
        if name == "step_start":
            what = (f"spin {fields['rate_rad_s']:g} rad/s" if fields.get("kind") == "spin" else "stop")
            text = f"mounting {fields['mounting']} step {fields['step']}: {what} for {fields['duration_s']:g} s"
        elif name == "step_end":
            text = (f"mounting {fields['mounting']} step {fields['step']} recorded: {fields['start']:.2f} .. "
                    f"{fields['end']:.2f} s (IMU clock), {fields['samples']} samples so far")
        elif name == "mounting_start":
            text = f"mounting {fields['mounting']} ({fields['name']})"
        elif name == "run_verdict":
            text = "; ".join(f"{d['position']} {d['serial']}: {d['verdict'] or d['status']}" for d in fields["duts"])
        elif text is None:
            text = ", ".join(f"{k}={v}" for k, v in fields.items() if k not in ("dut", "position"))
        if "position" in entry and name != "run_verdict":  # an event of one DUT of several
            prefix = f"[{entry['position']} {entry.get('dut') or '?'}] {prefix}"
        self._write(f"{prefix}{name}: {text}")

    def progress(self, state: dict) -> None:
        if not self.tty:
            return
        if self._progress is None:
            self._start_bar()
        total = float(state.get("bench_total_s") or self.bench_total_s or 1.0)
        left = state.get("left_s")
        detail = f"{state['rate_rad_s']:+.2f} rad/s" + (f", step {left:.0f} s" if left else "")
        if state.get("duts"):  # several DUTs: how many still record
            duts = state["duts"]
            detail += f", {sum(d['status'] == 'recording' for d in duts)}/{len(duts)} DUTs recording"
        self._progress.update(self._task, description=state["step"], total=total,
                              completed=min(total, float(state.get("bench_done_s") or 0.0)),
                              left=clock_text(bench_left_s({**state, "bench_total_s": total})), detail=detail)

    def close(self) -> None:
        self._stop_bar()
        self.stream.flush()

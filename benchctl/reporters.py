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


class ConsoleReporter:
    """Readable lines for events and, on a terminal, a one-line progress bar redrawn in place:
    ``[#########.........]  45%  mounting 2 step 2/3 | rate +2.000 rad/s | 31 s left | 18342 samples``."""

    QUIET = {"rate_reached", "table_disabled", "imu_streaming", "prompt", "answer", "segment_start", "verdict"}
    BAR_WIDTH = 24

    def __init__(self, stream=sys.stdout, bench_total_s: float | None = None):
        self.stream = stream
        self.bench_total_s = bench_total_s or 0.0
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._bar_shown = False
        self._last = 0.0

    def _clear_bar(self) -> None:
        if self._bar_shown:
            self.stream.write("\r\033[K")
            self._bar_shown = False

    def _write(self, text: str) -> None:
        self._clear_bar()
        self.stream.write(text + "\n")
        self.stream.flush()

    def event(self, entry: dict) -> None:
        name = entry.get("event")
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
        now = time.monotonic()
        if now - self._last < 0.2:
            return
        self._last = now
        total = self.bench_total_s or 1.0
        frac = min(1.0, max(0.0, state.get("bench_done_s", 0.0) / total))
        filled = round(frac * self.BAR_WIDTH)
        left = state.get("left_s")
        line = (f"[{'#' * filled}{'.' * (self.BAR_WIDTH - filled)}] {frac * 100:3.0f}%  {state['step']} | rate "
                f"{state['rate_rad_s']:+.3f} rad/s" + (f" | {left:.0f} s left" if left is not None else "")
                + f" | {state['samples']} samples")
        if state.get("duts"):  # several DUTs: how many still record
            duts = state["duts"]
            line += f" | {sum(d['status'] == 'recording' for d in duts)}/{len(duts)} DUTs recording"
        self.stream.write("\r\033[K" + line)
        self.stream.flush()
        self._bar_shown = True

    def close(self) -> None:
        self._clear_bar()
        self.stream.flush()

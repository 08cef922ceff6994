"""The procedure runner: executes a :class:`~benchctl.procedure.Procedure` on a :class:`~benchctl.station.Station`.

For each mounting the operator is prompted (and, on the simulated station, the simulated operator remounts the
IMU); for each step the table is commanded, the runner waits until the rate feedback reaches the command and
the step's settling time has passed, then takes the segment boundaries from the IMU's own sample clock. The run
directory (DESIGN.md section 4) is written while it happens: samples appended and flushed by a recorder thread,
segments added to run.yaml as each completes (once its samples are fsynced), one journal line per event.

Whatever ends the run (the end, a fault, Ctrl-C, SIGTERM) the table ends stopped and disabled
(``drivers.base.table_safe_state``), the journal gets its last line and run.yaml says ``status: aborted`` or
``complete``. An aborted run resumes from its last complete mounting, every mounting it calls complete checked
against the samples on disk first (:mod:`benchctl.resume`).

Exit codes for line scripts (:mod:`benchctl.errors`): 0 pass (or marginal), 1 fail, 2 aborted or bad input, 3 the
bench's own fault (a driver, the disk, the results database); an aborted run says whether it can be resumed
(:func:`benchctl.resume.resumability`), and is only said to be when it can.
"""

from __future__ import annotations

import logging
import platform
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchctl import __version__
from benchctl.errors import (EXIT_ABORTED, EXIT_BENCH_FAULT, EXIT_FAIL, EXIT_PASS, BenchFault, RunAborted,
                             exit_code_of)
from benchctl.imu_recorder import ImuRecorder
from benchctl.interrupts import Interrupts, PromptInterrupted, Terminated
from benchctl.operators import Operator
from benchctl.procedure import Mounting, Procedure, SpinStep, Verdict, overall_verdict
from benchctl.reporters import NullReporter, Reporter
from benchctl.plan_check import refusal, station_plan_problems
from benchctl.recording import RecordingWriter, Segment, fsync_path, read_recording, utc_now_iso
from benchctl.resume import resume_info, resumability, verify_mountings  # noqa: F401  resume_info: re-exported
from drivers.base import DriverError, TableFault, table_safe_state

log = logging.getLogger(__name__)

EXTRA_COLUMNS = ("temp", "counter", "status")


class _RestartMounting(Exception):
    """The operator chose to repeat the current mounting after an interruption."""


@dataclass
class RunResult:
    """What a run came to: exit code, verdict (PASS/MARGINAL/FAIL or None), status, verdicts, paths."""

    exit_code: int
    status: str
    verdict: str | None = None
    verdicts: list[Verdict] = field(default_factory=list)
    run_dir: Path | None = None
    calibration: Any = None
    message: str = ""
    resumable: bool = False  # an aborted run that ``benchctl run --resume`` can continue as it is on disk
    not_resumable_reason: str = ""


# ============================================================================================== runner
@dataclass
class ResumeState:
    """Where a resumed run goes on: the mountings already complete (0-based)."""

    completed: list[int]


class Runner:
    """Runs ``procedure`` on an open ``station`` into ``run_dir``.

    ``operator`` answers prompts; ``reporter`` shows events and progress; ``interrupts`` carries the signal
    state (the CLI installs its handlers); ``dut``: serial to record instead of the IMU's device id;
    ``store_path``: results database (SQLite) the verdict and result are added to, or None.
    """

    def __init__(self, procedure: Procedure, station, run_dir: str | Path, *, operator: Operator,
                 reporter: Reporter | None = None, interrupts: Interrupts | None = None, operator_name: str = "",
                 dut: str | None = None, resume: ResumeState | None = None, solve: bool = True,
                 store_path: str | Path | None = None):
        self.procedure = procedure
        self.store_path = None if store_path is None else Path(store_path)
        self.station = station
        self.run_dir = Path(run_dir)
        self.operator = operator
        self.reporter = reporter or NullReporter()
        self.interrupts = interrupts or Interrupts()
        self.operator_name = operator_name
        self.dut = dut
        self.resume = resume
        self.solve_at_end = solve
        self.clock = station.clock
        self.writer: RecordingWriter | None = None
        self.recorder: ImuRecorder | None = None
        self._event_lock = threading.Lock()
        self._completed: list[int] = list(resume.completed) if resume else []
        speed = float(getattr(self.clock, "speed", 1.0))
        self.poll_s = max(0.05, 0.005 * speed)  # virtual s between table polls (~5 ms of wall time)
        # slack added to every motion timeout: 10 s, and at least 2 s of wall time under a fast virtual clock
        self.slack_s = max(10.0, 2.0 * speed)
        self._bench_done_s = 0.0
        self._step_mark = (None, 0.0, 0.0)  # (clock at the step's start, bench done then, the step's planned s)
        self._lag_warned = False

    # ------------------------------------------------------------------ journal
    def event(self, event_name: str, /, level: str = "info", **fields) -> None:
        """One journal line (and the same to the reporter)."""
        with self.interrupts.critical(), self._event_lock:
            if self.writer is not None and not self.writer.closed:
                entry = self.writer.journal(event_name, level=level, **fields)
            else:
                entry = {"wall": utc_now_iso(), "event": event_name, "level": level, **fields}
        self.reporter.event(entry)

    # ------------------------------------------------------------------ metadata
    def _initial_meta(self) -> dict:
        proc = self.procedure
        return {
            "created": utc_now_iso(),
            "status": "running",
            # absolute file: a resume may be started from another directory
            "procedure": {"name": proc.name, "sha256": proc.sha256,
                          "file": str(Path(proc.path).resolve()) if proc.path else None},
            "station": self.station.config.describe(),
            "operator": self.operator_name,
            "software": {"benchctl": __version__, "python": platform.python_version(), "numpy": np.__version__},
            "sample_rate_hz": float(proc.sample_rate_hz),
            "site": dict(self.station.site),
            "solve": {"methods": list(proc.methods), "gauge": proc.gauge},
            "progress": {"completed_mountings": [], "total_mountings": len(proc.mountings)},
        }

    # ------------------------------------------------------------------ main
    def run(self) -> RunResult:
        problems = station_plan_problems(self.procedure, self.station.config)
        if problems:  # the station cannot (or must not) run this plan: nothing moves, nothing is written
            return RunResult(EXIT_ABORTED, "error", run_dir=self.run_dir, message=refusal(problems))
        try:
            if self.resume is None:
                self.writer = RecordingWriter(self.run_dir, self._initial_meta(), EXTRA_COLUMNS)
                notes: dict = {}
            else:
                self.writer = RecordingWriter.reopen(self.run_dir)
                notes = self._prepare_resume()
        except (OSError, ValueError) as exc:
            code, message = exit_code_of(exc)
            return RunResult(code, "error", run_dir=self.run_dir, message=message)
        status, message, code = "aborted", "", EXIT_ABORTED
        try:
            self.event("run_resume" if self.resume else "run_start", procedure=self.procedure.name,
                       station=self.station.config.id, run=str(self.run_dir),
                       completed_mountings=[i + 1 for i in self._completed], **notes)
            for repair in notes.get("repairs", []):
                self.event("repair", level="warning", **repair,
                           message=f"{repair['file']}: {repair['removed_bytes']} byte(s) removed after its last "
                                   f"valid line ({repair['reason']})")
            for problem in notes.get("rerecord", []):
                self.event("mounting_rerecord", level="warning", **problem,
                           message=f"mounting {problem['mounting']} is recorded again: {problem['reason']}")
            if len(self._completed) < len(self.procedure.mountings):
                self._execute()
            else:  # every mounting is on disk (a run cut while it was solved): only the solve is left
                self._write_truth((self.writer.meta.get("imu") or {}).get("serial", ""))
            status = "complete"
        except KeyboardInterrupt:
            message = "aborted by a second Ctrl-C"
        except Terminated:
            message = "aborted by SIGTERM"
        except BaseException as exc:  # noqa: BLE001 - whatever it was, the run must end marked and safe
            code, message = exit_code_of(exc)
            if isinstance(exc, OSError):  # a port or the disk failing in the middle of a run: the bench's
                code = EXIT_BENCH_FAULT
            if code == EXIT_BENCH_FAULT and message.startswith("internal error"):
                log.exception("runner failed")
        finally:
            self.interrupts.armed = False  # the bookkeeping below must not be cut short by another signal
            if self.recorder is not None:
                self.recorder.stop()
            try:
                self.station.imu.stop()
            except BaseException:  # noqa: BLE001 - the IMU may be gone; the recording is what matters
                pass
            if status != "complete":
                self._fault(code, message)
            self._bookkeeping(self.writer.update_meta, status=status, progress=self._progress_meta(),
                              **({"abort_reason": message} if message else {}))
            self._bookkeeping(self.event, "run_end", status=status,
                              samples=self.recorder.n_samples if self.recorder else 0,
                              **({"reason": message} if message else {}))
        if status != "complete":
            self.writer.close()
            resumable, why = resumability(self.run_dir)
            return RunResult(code, status, run_dir=self.run_dir, message=message, resumable=resumable,
                             not_resumable_reason=why)
        result = self._solve() if self.solve_at_end else RunResult(EXIT_PASS, status, run_dir=self.run_dir)
        self.writer.close()
        return result

    def _prepare_resume(self) -> dict:
        """The reopened run, ready to go on: an incomplete mounting is repeated from its start (its partial
        segments go, its samples stay), and so is a complete one whose data on disk does not hold
        (:func:`benchctl.resume.verify_mountings`). Returns what the journal's run_resume line says of it."""
        self.writer.update_meta(status="running")
        for index in range(len(self.procedure.mountings)):
            if index not in self._completed:
                self.writer.remove_segments(index + 1)
        self._completed, rerecord = verify_mountings(self.writer, self.procedure, self._completed)
        for problem in rerecord:
            self.writer.remove_segments(problem["mounting"])
        self.writer.update_meta(progress=self._progress_meta())
        return {"repairs": list(self.writer.repairs), "rerecord": rerecord}

    def _bookkeeping(self, fn, /, *args, **kwargs) -> None:
        """The last lines of an ending run: a full disk must not turn them into a traceback (what is on the disk
        was fsynced at the last run.yaml rewrite; resume repairs the rest)."""
        try:
            fn(*args, **kwargs)
        except OSError as exc:
            log.warning("run bookkeeping not written: %s", exc)

    def _fault(self, code: int, message: str) -> None:
        kind = "fault" if code == EXIT_BENCH_FAULT else "abort"
        resumable, why = resumability(self.run_dir)
        self._bookkeeping(self.event, kind, level="error", message=message, resumable=resumable,
                          **({"hint": f"benchctl run --resume {self.run_dir}"} if resumable else {"why": why}))

    def _progress_meta(self) -> dict:
        return {"completed_mountings": [i + 1 for i in sorted(self._completed)],
                "total_mountings": len(self.procedure.mountings)}

    def _write_truth(self, serial: str) -> None:
        """RUN/sim-truth.yaml (calibration format, symmetric gauge) on the simulated station."""
        truth = self.station.truth()
        if truth is not None and not (self.run_dir / "sim-truth.yaml").exists():
            truth.source["run"] = str(self.run_dir)
            truth.imu = {"serial": serial}
            truth.write(self.run_dir / "sim-truth.yaml")
            fsync_path(self.run_dir / "sim-truth.yaml")

    def _execute(self) -> None:
        station, proc = self.station, self.procedure
        imu, table = station.imu, station.table
        imu.open()
        info = imu.device_info()
        serial = self.dut or info.serial
        recorded = (self.writer.meta.get("imu") or {}).get("device_serial")
        if self.resume is not None and recorded and recorded != info.serial:
            raise RunAborted(f"the connected IMU reports serial {info.serial}, the run was started with "
                             f"{recorded}; connect the same unit to resume")
        with self.interrupts.critical():
            self.writer.update_meta(imu={"serial": serial, "device_serial": info.serial, "model": info.model,
                                         "firmware": info.firmware})
        self.event("imu_identified", serial=info.serial, model=info.model, firmware=info.firmware,
                   dut=serial)
        self._write_truth(serial)
        imu.configure(proc.sample_rate_hz)
        table.connect()
        with table_safe_state(table, log_fn=lambda text: self.event("safe_stop", level="warning", message=text)):
            table.enable()
            imu.start()
            self.recorder = ImuRecorder(imu, self.writer, proc.sample_rate_hz, self.event, clock=self.clock,
                                        read_timeout_s=getattr(imu, "timeout_s", 1.0))
            self._align_clock_on_resume()
            self._pause_recording(None)  # nothing is the mountings' data until the first is confirmed
            self.recorder.start()
            first = self.recorder.wait_after(None, 10.0, self._check_recorder)
            self.event("imu_streaming", first_t=first, rate_hz=proc.sample_rate_hz)
            for index, mounting in enumerate(proc.mountings):
                if index in self._completed:
                    continue
                self._mounting(index, mounting)
            self._stop_table()
            self.event("table_stopped", message="all mountings done")
        self.event("table_disabled")

    def _align_clock_on_resume(self) -> None:
        """A resumed run's IMU session may restart its sample clock: offset it past the recorded data."""
        last = self.writer.last_t
        if last is None:
            return
        s = self.station.imu.read(5.0)
        offset = 0.0
        if s.t <= last:
            offset = last - s.t + 1.0  # 1 s gap between the sessions, on the IMU clock
            self.event("imu_time_offset", offset_s=offset,
                       message=f"new IMU session started its clock at {s.t} s, before the recorded data ends "
                               f"({last} s); its samples are shifted by {offset} s")
        self.recorder.time_offset_s = offset
        self.recorder._take(s)

    # ------------------------------------------------------------------ one mounting
    def _mounting(self, index: int, mounting: Mounting) -> None:
        total = len(self.procedure.mountings)
        number = index + 1
        # Hands go on the table now: the motor is unpowered (idle) until the operator confirms.
        table = self.station.table
        self._stop_table()
        table.disable()
        self._pause_recording(number)
        self.event("prompt", mounting=number, total=total, name=mounting.name, axis=mounting.axis,
                   prompt=mounting.prompt)
        self._handle_interrupt_at_rest()
        while True:
            try:
                with self.interrupts.waiting():
                    confirmed = self.operator.confirm_mounting(index, total, mounting)
                break
            except PromptInterrupted:  # a first Ctrl-C at the prompt: answered now, then the prompt again
                self._handle_interrupt_at_rest()
        if not confirmed:
            self.event("answer", mounting=number, answer="abort")
            raise RunAborted(f"operator aborted at mounting {number} ({mounting.name})")
        self.event("answer", mounting=number, answer="mounted")
        self.station.remount(mounting.axis)
        table.enable()
        self._resume_recording(number)
        while True:
            try:
                self.event("mounting_start", mounting=number, name=mounting.name)
                self._steps(index, mounting)
                break
            except _RestartMounting:
                with self.interrupts.critical():
                    dropped = self.writer.remove_segments(number)
                self.event("mounting_restart", mounting=number, dropped_segments=len(dropped))
        self._stop_table()
        self._completed.append(index)
        with self.interrupts.critical():
            self.writer.update_meta(progress=self._progress_meta())
        self.event("mounting_end", mounting=number, name=mounting.name)

    def _pause_recording(self, number: int | None) -> None:
        """The IMU goes into the technician's hands: its samples are not written until the mounting is
        confirmed (they are not the mounting's data, and an hour's wait must not cost an hour of samples)."""
        if self.recorder is not None and not self.recorder.paused:
            self.recorder.pause()
            self.event("recording_paused", mounting=number, t=self.recorder.latest_t,
                       message="IMU samples are not written while the IMU is remounted")

    def _resume_recording(self, number: int) -> None:
        if self.recorder is not None and self.recorder.paused:
            dropped = self.recorder.resume()
            self.event("recording_resumed", mounting=number, t=self.recorder.latest_t, dropped_samples=dropped)

    def _steps(self, index: int, mounting: Mounting) -> None:
        number = index + 1
        accel = 1.0
        rate_before = 0.0
        for s_index, step in enumerate(mounting.steps):
            label = f"mounting {number} step {s_index + 1}/{len(mounting.steps)}"
            rate = step.rate_rad_s if isinstance(step, SpinStep) else 0.0
            planned = step.duration_s + step.settle_s + abs(rate - rate_before) / (
                step.accel_rad_s2 if isinstance(step, SpinStep) else accel)
            rate_before = rate
            self._step_mark = (self.clock.now(), self._bench_done_s, planned)
            if isinstance(step, SpinStep):
                accel = step.accel_rad_s2
                self.event("step_start", mounting=number, step=s_index + 1, kind="spin", rate_rad_s=step.rate_rad_s,
                           duration_s=step.duration_s)
                self._ramp_to(step.rate_rad_s, step.accel_rad_s2, label)
                target = step.rate_rad_s
            else:
                self.event("step_start", mounting=number, step=s_index + 1, kind="stop", duration_s=step.duration_s)
                self._stop_table(accel)
                target = 0.0
            self._wait_virtual(step.settle_s, label + " settling", target)
            start = self._hold(step.duration_s, target, label)
            end = self.recorder.last_at_or_before(start + step.duration_s)
            seg = Segment(mounting=number, kind=step.kind, start=start, end=end,
                          rate=step.rate_rad_s if isinstance(step, SpinStep) else None)
            with self.interrupts.critical():
                self.recorder.flush()  # the segment must lie within the data on disk
                self.writer.add_segment(seg)
            self.event("step_end", mounting=number, step=s_index + 1, kind=step.kind, start=start, end=end,
                       samples=self.recorder.n_samples)
            self._bench_done_s += step.duration_s + step.settle_s

    # ------------------------------------------------------------------ motion and waiting
    def _check_recorder(self) -> None:
        if self.recorder is not None and self.recorder.error is not None:
            exc = self.recorder.error
            if isinstance(exc, OSError) and not isinstance(exc, DriverError):  # writing imu.csv: the disk
                code, text = exit_code_of(exc)
                raise BenchFault(f"recording the IMU: {text}") from exc
            if isinstance(exc, DriverError):
                raise BenchFault(f"IMU: {type(exc).__name__}: {exc}") from exc
            raise RunAborted(f"IMU: {type(exc).__name__}: {exc}")

    def _poll(self, label: str, target: float | None, left_s: float | None = None) -> float:
        """One supervision tick: interrupts, IMU health, table state; returns the table rate (rad/s)."""
        self._handle_interrupt_in_motion()
        self._check_recorder()
        state = self.station.table.state()  # raises TableFault when the drive faulted
        if state.fault:
            raise TableFault(f"table reports a fault: {state.fault}")
        self._record_table(state)
        self._check_lag()
        t0, done0, planned = self._step_mark  # bench time done so far, the current step's share by the clock
        done = self._bench_done_s if t0 is None else max(
            self._bench_done_s, done0 + min(planned, self.clock.now() - t0))
        self.reporter.progress({"step": label, "rate_rad_s": state.rate_rad_s, "target_rad_s": target,
                                "left_s": left_s, "samples": self.recorder.n_samples if self.recorder else 0,
                                "bench_done_s": done,
                                "bench_total_s": self.procedure.bench_time_s(), "t": self.clock.now()})
        return state.rate_rad_s

    def _record_table(self, state) -> None:
        """Append the table feedback to table.csv, its time put on the IMU clock (the recording's time base)."""
        rec = self.recorder
        if rec is None or rec.latest_t is None:
            return
        t = rec.imu_time_of(state.t)
        last = self.writer.last_table_t
        if last is None or t > last:
            with self.interrupts.critical():
                self.writer.append_table(t, state.angle_rad, state.rate_rad_s)

    LAG_WARNING_S = 10.0

    def _check_lag(self) -> None:
        """Warn once when IMU samples arrive more than LAG_WARNING_S of IMU clock late: the host cannot keep up
        (on the simulated station: the virtual clock runs too fast for this machine)."""
        rec = self.recorder
        if rec is None or rec.latest_t is None or self._lag_warned:
            return
        lag = rec.imu_time_of(self.clock.now()) - rec.latest_t
        if lag > self.LAG_WARNING_S:
            self._lag_warned = True
            speed = getattr(self.clock, "speed", 1.0)
            hint = f"; try a lower --speed than {speed:g}" if speed > 1 else ""
            self.event("imu_lag", level="warning", lag_s=lag,
                       message=f"IMU samples arrive {lag:.1f} s late: this host is not keeping up{hint}")

    def _tolerance(self, rate: float) -> float:
        return max(0.01, 2e-3 * abs(rate))

    def _ramp_to(self, rate: float, accel: float, label: str) -> None:
        table = self.station.table
        current = table.state().rate_rad_s
        ramp_s = abs(rate - current) / accel
        table.set_rate(rate, accel)
        timeout_s = 1.5 * ramp_s + self.slack_s
        deadline = self.clock.now() + timeout_s
        while True:
            measured = self._poll(label + " ramp", rate)
            if abs(measured - rate) <= self._tolerance(rate):
                break
            if self.clock.now() > deadline:
                raise BenchFault(f"{label}: the table did not reach {rate} rad/s within {timeout_s:.1f} s "
                                 f"(rate {measured:.4f} rad/s)")
            self.clock.sleep(self.poll_s)
        self._bench_done_s += ramp_s
        self.event("rate_reached", rate_rad_s=rate, measured_rad_s=measured)

    def _stop_table(self, accel: float | None = None) -> None:
        table = self.station.table
        state = table.state()
        a = accel or 1.0
        ramp_s = abs(state.rate_rad_s) / a
        table.stop(a, timeout_s=1.5 * ramp_s + self.slack_s)
        self._bench_done_s += ramp_s
        self._handle_interrupt_in_motion()

    def _wait_virtual(self, seconds: float, label: str, target: float) -> None:
        end = self.clock.now() + seconds
        while True:
            left = end - self.clock.now()
            if left <= 0:
                return
            self._poll(label, target, left)
            self.clock.sleep(min(self.poll_s, left))

    MAX_SEGMENT_RETRIES = 3

    def _hold(self, duration: float, target: float, label: str) -> float:
        """Record ``duration`` s of IMU clock from the first sample measured after now; returns the segment's
        start. A segment is recorded again (up to MAX_SEGMENT_RETRIES times, then the run aborts) when IMU
        samples go missing inside it (solvers may assume a uniform grid), when the table rate feedback leaves
        the tolerance, or when the IMU itself did not see steady motion (:func:`unsteady_segment`)."""
        tol = 5 * self._tolerance(target)
        problem: dict = {}
        for attempt in range(self.MAX_SEGMENT_RETRIES + 1):
            # The segment starts with the first sample *measured* after now (the settling time is over), not the
            # first to arrive: under a fast virtual clock samples arrive seconds of virtual time late.
            t_now = self.recorder.imu_time_of(self.clock.now())
            start = self.recorder.wait_after(t_now, 10.0, lambda: self._poll(label, target))
            self.event("segment_start", start=start, attempt=attempt + 1, target_rad_s=target)
            n_gaps = len(self.recorder.gaps)
            end = start + duration
            edge = min(0.5, duration / 4)  # s of IMU clock at each end of the segment for the steadiness check
            rate_at_start = None
            while True:
                new_gaps = [g for g in self.recorder.gaps[n_gaps:] if g[1] <= end]
                if new_gaps:
                    problem = dict(gap=list(new_gaps[0]), message=f"{label}: IMU samples missing inside the "
                                                                  "segment; recording it again")
                    break
                latest = self.recorder.latest_t
                if rate_at_start is None and latest is not None and latest >= start + edge:
                    rate_at_start = self.recorder.mean_rate(start, start + edge)
                if latest is not None and latest >= end:
                    rate_at_end = self.recorder.mean_rate(end - edge, end)
                    problem = unsteady_segment(target, rate_at_start, rate_at_end, label)
                    if problem is None:
                        return start
                    break
                measured = self._poll(label, target, None if latest is None else end - latest)
                if abs(measured - target) > tol:
                    problem = dict(target_rad_s=target, measured_rad_s=measured,
                                   message=f"{label}: table rate {measured:.4f} rad/s, commanded {target} rad/s "
                                           f"(tolerance {tol:.3g} rad/s); recording it again")
                    self.event("rate_deviation", level="warning", **problem)
                    self._wait_virtual(1.0, label + " settling again", target)
                    break
                self.clock.sleep(self.poll_s)
            if attempt < self.MAX_SEGMENT_RETRIES:
                self.event("segment_retry", level="warning", start=start, attempt=attempt + 1, **problem)
        raise BenchFault(f"{label}: no clean segment in {self.MAX_SEGMENT_RETRIES + 1} attempts "
                         f"({problem['message']})")

    # ------------------------------------------------------------------ Ctrl-C
    # Every interrupt is answered at once with what it did and what the next one does. It stays unanswered
    # (pending) until the operator has answered the question that follows, so that a Ctrl-C while the table
    # stops or at that question is the second one and aborts the run.
    def _next_interrupt_hint(self) -> str:
        return "; Ctrl-C again aborts the run" if self.interrupts.source == "Ctrl-C" else ""

    def _handle_interrupt_in_motion(self) -> None:
        if not self.interrupts.pending():
            return
        source = self.interrupts.source
        self.event("interrupt", level="warning", source=source,
                   message=f"{source}: bringing the table to a safe stop{self._next_interrupt_hint()}")
        table = self.station.table
        rate = abs(table.state().rate_rad_s)
        table.stop(None, timeout_s=rate / 0.5 + self.slack_s)
        self.event("table_stopped", message=f"safe stop after {source}")
        if self._ask_after_interrupt(source) == "continue":
            raise _RestartMounting

    def _handle_interrupt_at_rest(self) -> None:
        if self.interrupts.pending():
            source = self.interrupts.source
            self.event("interrupt", level="warning", source=source,
                       message=f"{source} at the mounting prompt: the table is at rest and unpowered; answer "
                               f"whether to go on{self._next_interrupt_hint()}")
            self._ask_after_interrupt(source)

    def _ask_after_interrupt(self, source: str) -> str:
        with self.interrupts.waiting():
            answer = self.operator.after_interrupt()
        self.interrupts.mark_handled()
        self.event("answer", answer=answer)
        if answer != "continue":
            raise RunAborted(f"operator aborted after {source}")
        return answer

    # ------------------------------------------------------------------ solve and verdict
    def _solve(self) -> RunResult:
        from benchctl.solve import solve_recording

        proc = self.procedure
        try:
            recording = read_recording(self.run_dir)
            cal = solve_recording(recording, method=proc.methods[0], gauge=proc.gauge)
            path = self.run_dir / "calibration.yaml"
            cal.write(path)
            fsync_path(path)  # the result is on the disk before run.yaml gives its verdict
            self.event("solved", method=proc.methods[0], file=str(path), residuals=dict(cal.residuals))
        except Exception as exc:  # noqa: BLE001 - any solver failure is reported, the recording stays
            # a full disk is the bench's fault; a recording the solver cannot calibrate is not a verdict either
            code = EXIT_BENCH_FAULT if isinstance(exc, OSError) else EXIT_ABORTED
            detail = exit_code_of(exc)[1] if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
            message = f"solving failed: {detail}"
            self._bookkeeping(self.event, "solve_error", level="error", message=message,
                              hint=f"benchctl solve {self.run_dir}")
            self._bookkeeping(self.writer.update_meta, result={"verdict": None, "error": message})
            return RunResult(code, "complete", run_dir=self.run_dir, message=message)
        # The other methods are for comparison: one that fails (an EKF that diverges) is reported, not fatal.
        comparisons = []
        for method in proc.methods[1:]:
            try:
                other = solve_recording(recording, method=method, gauge=proc.gauge)
                path = self.run_dir / f"calibration-{method}.yaml"
                other.write(path)
                comparisons.append(other)
                self.event("solved", method=method, file=str(path), residuals=dict(other.residuals))
            except Exception as exc:  # noqa: BLE001
                self.event("solve_error", level="warning", method=method,
                           message=f"{method} (comparison only) failed: {type(exc).__name__}: {exc}")
        verdicts = proc.limits.evaluate(cal)
        verdict = overall_verdict(verdicts)
        try:
            self.writer.update_meta(result={"verdict": verdict, "method": proc.methods[0],
                                            "checks": [{"name": v.name, "value": v.value, "limit": v.limit,
                                                        "verdict": v.verdict} for v in verdicts]})
        except OSError as exc:  # the verdict is known but not kept: not a result a line may count
            message = f"the verdict ({verdict}) could not be written to run.yaml: {exit_code_of(exc)[1]}"
            self._bookkeeping(self.event, "fault", level="error", message=message)
            return RunResult(EXIT_BENCH_FAULT, "complete", verdict, verdicts, self.run_dir, cal, message=message)
        try:
            from benchctl.calib.model import Calibration
            from benchctl.report import write_report
            from benchctl.solve import trace_record

            truth_path = self.run_dir / "sim-truth.yaml"
            truth = Calibration.read(truth_path) if truth_path.exists() else None
            report = write_report(self.run_dir / "report.html", cal, verdicts, verdict, recording,
                                  trace_record(recording), comparisons, truth)
            self.event("report", file=str(report))
        except Exception as exc:  # noqa: BLE001 - the result stands without its HTML page
            self.event("report_error", level="warning", message=f"report.html not written: {exc}")
        store_fault = ""
        if self.store_path is not None:
            try:
                from benchctl.store import ResultStore

                with ResultStore(self.store_path) as store:
                    self.event("stored", database=str(self.store_path),
                               id=store.add(cal, verdict, str(self.run_dir)))
            except Exception as exc:  # noqa: BLE001 - nothing keeps the result for the line: the bench's fault
                store_fault = (f"result not stored in {self.store_path}: {exit_code_of(exc)[1]} (the result is in "
                               f"{self.run_dir / 'calibration.yaml'})")
                self._bookkeeping(self.event, "store_error", level="error", message=store_fault)
        self._bookkeeping(self.event, "verdict", verdict=verdict, checks=[list(v) for v in verdicts])
        code = EXIT_BENCH_FAULT if store_fault else EXIT_FAIL if verdict == "FAIL" else EXIT_PASS
        return RunResult(code, "complete", verdict, verdicts, self.run_dir, cal, message=store_fault)


def unsteady_segment(target: float, rate_at_start: float | None, rate_at_end: float | None,
                     label: str) -> dict | None:
    """None if the IMU saw steady motion over a segment: |gyro| (rad/s) the same at both ends (within 3 % of the
    commanded rate + 0.02 rad/s: room for a table's rate non-uniformity of 1 %) and, in a spin, within 20 % of the
    commanded rate (scale errors are far smaller). Otherwise what was wrong. This catches a segment that caught a
    ramp, whatever the reason."""
    if rate_at_start is None or rate_at_end is None:
        return None  # too few samples kept to judge (very long segments); the table rate was watched
    spread = abs(rate_at_end - rate_at_start)
    if spread > 0.03 * abs(target) + 0.02 or (target and abs(rate_at_end - abs(target)) > 0.2 * abs(target)):
        return dict(rate_at_start=rate_at_start, rate_at_end=rate_at_end,
                    message=f"{label}: the IMU rate was {rate_at_start:.4f} rad/s at the start and "
                            f"{rate_at_end:.4f} rad/s at the end (commanded {target} rad/s): not steady; "
                            "recording it again")
    return None

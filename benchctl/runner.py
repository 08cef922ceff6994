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

Several IMUs on one fixture (a station with ``imus:``, or ``simulated: {imus: N}``) are recorded at once through
the same table motion: one :class:`DutChannel` each, with its own recorder thread, counters, clock relation,
segment boundaries (on its own IMU clock) and faults. An IMU that fails ends only its own DUT as aborted (unless
the station says ``on_imu_fault: abort-run``); the others go on. Each DUT is a complete recording in
``RUN/<serial>/`` (:mod:`benchctl.run_layout`), solved and judged on its own; resume is per DUT (the mountings a
DUT lacks are run again, only the DUTs that lack them record segments). A single IMU keeps the single layout
(``RUN/`` is its recording).

Exit codes for line scripts (:mod:`benchctl.errors`): 0 pass (or marginal), 1 fail, 2 aborted or bad input, 3 the
bench's own fault (a driver, the disk, the results database); with several DUTs the worst of them (3, then 2,
then 1). An aborted run says whether it can be resumed (:func:`benchctl.resume.resumability`), and is only said
to be when it can.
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
from benchctl.run_layout import RunIndexWriter
from drivers.base import DriverError, TableFault, table_safe_state

log = logging.getLogger(__name__)

EXTRA_COLUMNS = ("temp", "counter", "status")


class _RestartMounting(Exception):
    """The operator chose to repeat the current mounting after an interruption."""


@dataclass
class RunResult:
    """What a run came to: exit code, verdict (PASS/MARGINAL/FAIL or None), status, verdicts, paths.

    A several-DUT run: ``duts`` holds one RunResult per DUT (``position``, ``serial``, its recording as
    ``run_dir``); the run's own exit code is the worst of theirs."""

    exit_code: int
    status: str
    verdict: str | None = None
    verdicts: list[Verdict] = field(default_factory=list)
    run_dir: Path | None = None
    calibration: Any = None
    message: str = ""
    position: str = ""
    serial: str | None = None
    duts: list["RunResult"] = field(default_factory=list)
    resumable: bool = False  # an aborted run that ``benchctl run --resume`` can continue as it is on disk
    not_resumable_reason: str = ""


# ============================================================================================== runner
@dataclass
class ResumeState:
    """Where a resumed run goes on: the mountings already complete (0-based); for a several-DUT run, per fixture
    position: {completed: [...], status, serial, dir} (:func:`resume_info`)."""

    completed: list[int]
    duts: dict[str, dict] | None = None


class _DutDropped(Exception):
    """The DUT being waited for was aborted meanwhile (its own IMU fault)."""


@dataclass(eq=False)
class DutChannel:
    """One IMU on the fixture and its recording: ``status`` pending (not yet identified), recording, complete,
    aborted, or done (completed by an earlier session of a resumed run, not recorded again)."""

    index: int
    position: str
    imu: Any
    run_dir: Path | None = None
    serial: str | None = None
    writer: RecordingWriter | None = None
    recorder: ImuRecorder | None = None
    completed: list[int] = field(default_factory=list)
    status: str = "pending"
    message: str = ""
    lag_warned: bool = False
    verdict: str | None = None
    resume_notes: dict = field(default_factory=dict)  # what a resume repaired and records again (journaled)
    exit_code: int | None = None  # why an aborted DUT ended (3: the bench's fault)

    @property
    def active(self) -> bool:
        return self.status == "recording"

    @property
    def name(self) -> str:
        return self.serial or self.position


class Runner:
    """Runs ``procedure`` on an open ``station`` into ``run_dir``.

    ``operator`` answers prompts; ``reporter`` shows events and progress; ``interrupts`` carries the signal
    state (the CLI installs its handlers); ``dut``: serial to record instead of the IMU's device id (one IMU
    only); ``store_path``: results database (SQLite path or PostgreSQL URL) the verdict and result are added to,
    or None; ``outbox_dir``: where a result waits while that database cannot be reached (default: ``outbox``
    beside the run directory). A result kept nowhere makes the run's exit code 3 (a bench fault).
    """

    def __init__(self, procedure: Procedure, station, run_dir: str | Path, *, operator: Operator,
                 reporter: Reporter | None = None, interrupts: Interrupts | None = None, operator_name: str = "",
                 dut: str | None = None, resume: ResumeState | None = None, solve: bool = True,
                 store_path: str | Path | None = None, outbox_dir: str | Path | None = None):
        self.procedure = procedure
        self.store_path = None if store_path is None else str(store_path)
        self.outbox_dir = Path(outbox_dir) if outbox_dir is not None else Path(run_dir).resolve().parent / "outbox"
        self.station = station
        self.run_dir = Path(run_dir)
        self.operator = operator
        self.reporter = reporter or NullReporter()
        self.interrupts = interrupts or Interrupts()
        self.operator_name = operator_name
        self.dut = dut
        self.resume = resume
        self.solve_at_end = solve
        self._ekf_warmup = None  # the background compile of the EKF's kernel (calib/ekf_warmup.py)
        self.clock = station.clock
        config = station.config
        self.multi = bool(getattr(config, "multi", False))
        self.abort_run_on_imu_fault = getattr(config, "on_imu_fault", "abort-dut") == "abort-run"
        self.writer: RecordingWriter | RunIndexWriter | None = None
        self.channels = [DutChannel(i, slot.position, slot.driver) for i, slot in enumerate(station.imus)]
        if not self.multi:
            self.channels[0].run_dir = self.run_dir
            self.channels[0].completed = list(resume.completed) if resume else []
        self._event_lock = threading.Lock()
        speed = float(getattr(self.clock, "speed", 1.0))
        self.poll_s = max(0.05, 0.005 * speed)  # virtual s between table polls (~5 ms of wall time)
        # slack added to every motion timeout: 10 s, and at least 2 s of wall time under a fast virtual clock
        self.slack_s = max(10.0, 2.0 * speed)
        self._bench_done_s = 0.0
        self._step_mark = (None, 0.0, 0.0)  # (clock at the step's start, bench done then, the step's planned s)

    @property
    def recorder(self) -> ImuRecorder | None:
        """The (first) IMU's recorder: what a single-IMU run has."""
        return self.channels[0].recorder

    def _active(self) -> list[DutChannel]:
        return [ch for ch in self.channels if ch.active]

    # ------------------------------------------------------------------ journal
    def event(self, event_name: str, /, level: str = "info", ch: DutChannel | None = None, **fields) -> None:
        """One journal line (and the same to the reporter). With several DUTs an event of one of them carries
        ``dut`` (its serial) and ``position``, and also goes to that DUT's own journal (``ch``: that DUT)."""
        dut = ch
        if self.multi and dut is not None:
            fields = {"dut": dut.serial, "position": dut.position, **fields}
        with self.interrupts.critical(), self._event_lock:
            if self.writer is not None and not self.writer.closed:
                entry = self.writer.journal(event_name, level=level, **fields)
            else:
                entry = {"wall": utc_now_iso(), "event": event_name, "level": level, **fields}
            if self.multi and dut is not None and dut.writer is not None and not dut.writer.closed:
                dut.writer.journal(event_name, level=level, **fields)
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

    def _duts_meta(self) -> list[dict]:
        """The ``duts`` list of a several-DUT run's run.yaml."""
        return [{"position": ch.position, "serial": ch.serial,
                 "dir": ch.run_dir.name if ch.run_dir is not None else None,
                 "status": "complete" if ch.status == "done" else ch.status,
                 "completed_mountings": [i + 1 for i in sorted(ch.completed)], "verdict": ch.verdict,
                 **({"reason": ch.message} if ch.message else {})} for ch in self.channels]

    def _open_writer(self) -> None:
        if not self.multi:
            if self.resume is None:
                self.writer = RecordingWriter(self.run_dir, self._initial_meta(), EXTRA_COLUMNS)
            else:
                self.writer = RecordingWriter.reopen(self.run_dir)
                self._prepare_resume(self.channels[0], self.writer)
            self.channels[0].writer = self.writer
            return
        if self.resume is None:
            meta = self._initial_meta()
            meta.pop("sample_rate_hz")
            self.writer = RunIndexWriter(self.run_dir, {**meta, "duts": self._duts_meta()})
            return
        self.writer = RunIndexWriter.reopen(self.run_dir)
        recorded = {str(d["position"]): d for d in self.writer.meta.get("duts") or []}
        known = set(recorded)
        for ch in self.channels:
            entry = recorded.get(ch.position)
            if entry is None:
                raise RunAborted(f"{self.run_dir}/run.yaml: no DUT at fixture position {ch.position!r} (the run "
                                 f"has {', '.join(sorted(known))}); resume on the station that started it")
            state = (self.resume.duts or {}).get(ch.position, {})
            ch.serial = entry.get("serial")
            ch.verdict = entry.get("verdict")
            if entry.get("dir"):
                ch.run_dir = self.run_dir / entry["dir"]
            ch.completed = list(state.get("completed", []))
            if entry.get("status") == "complete":
                ch.status = "done"
        self.writer.update_meta(status="running")

    def _prepare_resume(self, ch: DutChannel, writer: RecordingWriter) -> None:
        """One DUT's reopened recording, ready to go on: an incomplete mounting is repeated from its start (its
        partial segments go, its samples stay), and so is a complete one whose data on disk does not hold
        (:func:`benchctl.resume.verify_mountings`). What the reopen repaired and what is recorded again go to
        the journal once it is open (``ch.resume_notes``)."""
        writer.update_meta(status="running")
        for index in range(len(self.procedure.mountings)):
            if index not in ch.completed:
                writer.remove_segments(index + 1)
        ch.completed, rerecord = verify_mountings(writer, self.procedure, ch.completed)
        for problem in rerecord:
            writer.remove_segments(problem["mounting"])
        writer.update_meta(progress=self._progress_meta(ch))
        ch.resume_notes = {"repairs": list(writer.repairs), "rerecord": rerecord}

    def _journal_resume_notes(self, ch: DutChannel) -> None:
        notes, ch.resume_notes = ch.resume_notes, {}
        for repair in notes.get("repairs", []):
            self.event("repair", level="warning", ch=ch, **repair,
                       message=f"{repair['file']}: {repair['removed_bytes']} byte(s) removed after its last valid "
                               f"line ({repair['reason']})")
        for problem in notes.get("rerecord", []):
            self.event("mounting_rerecord", level="warning", ch=ch, **problem,
                       message=f"mounting {problem['mounting']} is recorded again: {problem['reason']}")

    def _progress_meta(self, ch: DutChannel | None = None) -> dict:
        completed = (ch or self.channels[0]).completed
        return {"completed_mountings": [i + 1 for i in sorted(completed)],
                "total_mountings": len(self.procedure.mountings)}

    # ------------------------------------------------------------------ main
    def run(self) -> RunResult:
        problems = station_plan_problems(self.procedure, self.station.config)
        if problems:  # the station cannot (or must not) run this plan: nothing moves, nothing is written
            return RunResult(EXIT_ABORTED, "error", run_dir=self.run_dir, message=refusal(problems))
        try:
            self._open_writer()
        except (OSError, ValueError, RunAborted) as exc:
            code, message = exit_code_of(exc)
            return RunResult(code, "error", run_dir=self.run_dir, message=message)
        status, message, code = "aborted", "", EXIT_ABORTED
        try:
            completed = [i + 1 for i in sorted(self.channels[0].completed)] if not self.multi else {
                ch.position: [i + 1 for i in sorted(ch.completed)] for ch in self.channels}
            self.event("run_resume" if self.resume else "run_start", procedure=self.procedure.name,
                       station=self.station.config.id, run=str(self.run_dir),
                       completed_mountings=completed, **self.channels[0].resume_notes)
            if not self.multi:
                self._journal_resume_notes(self.channels[0])
            for repair in getattr(self.writer, "repairs", []) if self.multi else []:
                self.event("repair", level="warning", **repair,
                           message=f"{repair['file']}: {repair['removed_bytes']} byte(s) removed after its last "
                                   f"valid line ({repair['reason']})")
            self._warn_self_check()
            if self.solve_at_end and "ekf" in self.procedure.methods:  # numba's compile while the bench records
                from benchctl.calib import ekf_warmup

                self._ekf_warmup = ekf_warmup.start_background()
            if self.multi or len(self.channels[0].completed) < len(self.procedure.mountings):
                self._execute()
            else:  # every mounting is on disk (a run cut while it was solved): only the solve is left
                ch = self.channels[0]
                ch.serial = (self.writer.meta.get("imu") or {}).get("serial")
                ch.status = "complete"
                self._write_truth(ch)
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
            self._bookkeeping(self._finish_channels, status, message)
            if self.multi and status == "complete" and any(ch.status == "aborted" for ch in self.channels):
                status, message = "aborted", "; ".join(f"{ch.name}: {ch.message}" for ch in self.channels
                                                       if ch.status == "aborted")
            if status != "complete":
                self._fault(code, message)
            samples = sum(ch.recorder.n_samples for ch in self.channels if ch.recorder)
            if self.multi:
                self._bookkeeping(self.writer.update_meta, status=status, duts=self._duts_meta(),
                                  **({"abort_reason": message} if message else {}))
            else:
                self._bookkeeping(self.writer.update_meta, status=status, progress=self._progress_meta(),
                                  **({"abort_reason": message} if message else {}))
            self._bookkeeping(self.event, "run_end", status=status, samples=samples,
                              **({"reason": message} if message else {}))
        if not self.multi:
            ch = self.channels[0]
            if status != "complete":
                self.writer.close()
                resumable, why = resumability(self.run_dir)
                return RunResult(code, status, run_dir=self.run_dir, message=message, resumable=resumable,
                                 not_resumable_reason=why)
            result = self._solve(ch) if self.solve_at_end else RunResult(EXIT_PASS, status, run_dir=self.run_dir)
            self.writer.close()
            return result
        return self._multi_result(status, message, code)

    def _bookkeeping(self, fn, /, *args, **kwargs) -> None:
        """The last lines of an ending run: a full disk must not turn them into a traceback (what is on the disk
        was fsynced at the last run.yaml rewrite; resume repairs the rest)."""
        try:
            fn(*args, **kwargs)
        except OSError as exc:
            log.warning("run bookkeeping not written: %s", exc)

    def _warn_self_check(self) -> None:
        """A station with a self-check schedule warns at run start when it is overdue or out of control."""
        schedule = getattr(self.station.config, "self_check", None)
        if schedule and self.store_path is not None:
            from benchctl.control import run_start_warning

            warning = run_start_warning(self.store_path, self.station.config.id, schedule)
            if warning:
                self.event("self_check_due", level="warning", **warning)

    def _finish_channels(self, status: str, message: str) -> None:
        """Stop every recorder and IMU; mark each DUT that was still recording complete or aborted."""
        for ch in self.channels:
            if ch.recorder is not None:
                ch.recorder.stop()
            if ch.status in ("recording", "aborted", "complete"):
                try:
                    ch.imu.stop()
                except BaseException:  # noqa: BLE001 - the IMU may be gone; the recording is what matters
                    pass
            if ch.status == "recording":
                ch.status = "complete" if status == "complete" else "aborted"
                if ch.status == "aborted":
                    ch.message = message
            elif ch.status == "pending" and status != "complete":
                ch.status, ch.message = "aborted", message or "not identified"
            if self.multi and ch.writer is not None and not ch.writer.closed and ch.status in ("complete",
                                                                                              "aborted"):
                self._bookkeeping(ch.writer.update_meta, status=ch.status, progress=self._progress_meta(ch),
                                  **({"abort_reason": ch.message} if ch.status == "aborted" else {}))

    def _multi_result(self, status: str, message: str, code: int = EXIT_ABORTED) -> RunResult:
        """Solve and judge each DUT that completed in this session; the run's result is the worst of them."""
        results = []
        for ch in self.channels:
            if ch.status == "complete" and self.solve_at_end:
                res = self._solve(ch)
                ch.verdict = res.verdict
            elif ch.status == "complete":
                res = RunResult(EXIT_PASS, "complete", run_dir=ch.run_dir)
            elif ch.status == "done":
                res = RunResult(EXIT_FAIL if ch.verdict == "FAIL" else EXIT_PASS if ch.verdict else EXIT_ABORTED,
                                "complete", ch.verdict, run_dir=ch.run_dir, message="completed in an earlier session")
            else:
                res = RunResult(ch.exit_code or EXIT_ABORTED, "aborted", run_dir=ch.run_dir, message=ch.message)
            res.position, res.serial = ch.position, ch.serial
            results.append(res)
            if ch.writer is not None:
                ch.writer.close()
        self.writer.update_meta(duts=self._duts_meta())
        self.event("run_verdict", duts=[{"position": r.position, "serial": r.serial, "status": r.status,
                                         "verdict": r.verdict, "exit_code": r.exit_code} for r in results])
        self.writer.close()
        codes = [r.exit_code for r in results] + ([code] if status != "complete" else [])
        code = max(codes)  # 3 a bench fault, then 2 aborted, then 1 a DUT failed, 0 all passed
        verdicts = [r.verdict for r in results]
        verdict = None if None in verdicts else "FAIL" if "FAIL" in verdicts else (
            "MARGINAL" if "MARGINAL" in verdicts else "PASS")
        resumable, why = resumability(self.run_dir) if status != "complete" else (False, "")
        return RunResult(code, status, verdict, run_dir=self.run_dir, message=message, duts=results,
                         resumable=resumable, not_resumable_reason=why)

    def _fault(self, code: int, message: str) -> None:
        kind = "fault" if code == EXIT_BENCH_FAULT else "abort"
        resumable, why = resumability(self.run_dir)
        self._bookkeeping(self.event, kind, level="error", message=message, resumable=resumable,
                          **({"hint": f"benchctl run --resume {self.run_dir}"} if resumable else {"why": why}))

    def _write_truth(self, ch: DutChannel) -> None:
        """RUN/sim-truth.yaml (calibration format, symmetric gauge) on the simulated station."""
        truth = self.station.truth(ch.index)
        if truth is not None and not (ch.run_dir / "sim-truth.yaml").exists():
            truth.source["run"] = str(ch.run_dir)
            truth.imu = {"serial": ch.serial}
            truth.write(ch.run_dir / "sim-truth.yaml")
            fsync_path(ch.run_dir / "sim-truth.yaml")

    # ------------------------------------------------------------------ IMU faults
    def _imu_failed(self, ch: DutChannel, message: str, code: int = EXIT_ABORTED) -> None:
        """One IMU cannot go on: the run aborts with one IMU (or ``on_imu_fault: abort-run``); otherwise only its
        DUT ends aborted, and the run aborts when no DUT is left. ``code``: 3 when it is the bench's fault (the
        IMU's driver, the disk), 2 otherwise."""
        error = BenchFault if code == EXIT_BENCH_FAULT else RunAborted
        if not self.multi or self.abort_run_on_imu_fault:
            raise error(message if not self.multi else f"{ch.name}: {message}")
        ch.status, ch.message, ch.exit_code = "aborted", message, code
        if ch.recorder is not None:
            ch.recorder.stop()
        try:
            ch.imu.stop()
        except BaseException:  # noqa: BLE001 - the IMU may be gone
            pass
        self.event("dut_aborted", level="error", ch=ch, message=f"{ch.name} ({ch.position}): {message}",
                   resumable=True, hint=f"benchctl run --resume {self.run_dir}")
        if ch.writer is not None:
            with self.interrupts.critical():
                ch.writer.update_meta(status="aborted", abort_reason=message, progress=self._progress_meta(ch))
        with self.interrupts.critical():
            self.writer.update_meta(duts=self._duts_meta())
        if not self._active():
            raise error(f"every DUT aborted (last: {ch.name}: {message})")

    # ------------------------------------------------------------------ start
    def _identify(self, ch: DutChannel) -> None:
        """Open one IMU, name its DUT and open its recording."""
        proc = self.procedure
        ch.imu.open()
        info = ch.imu.device_info()
        serial = (self.dut if not self.multi else None) or ch.serial or info.serial
        if self.multi:
            if ch.run_dir is None:
                taken = {c.run_dir.name for c in self.channels if c.run_dir is not None}
                name = serial if serial not in taken else f"{serial}-{ch.position}"
                ch.run_dir = self.run_dir / name
            if self.resume is not None and (ch.run_dir / "imu.csv").exists():
                ch.writer = RecordingWriter.reopen(ch.run_dir)
                self._prepare_resume(ch, ch.writer)
                self._journal_resume_notes(ch)
            else:
                meta = self._initial_meta()
                meta["run"] = {"position": ch.position, "index": "../run.yaml"}
                ch.writer = RecordingWriter(ch.run_dir, meta, EXTRA_COLUMNS)
        recorded = (ch.writer.meta.get("imu") or {}).get("device_serial")
        if self.resume is not None and recorded and recorded != info.serial:
            raise RunAborted(f"the connected IMU reports serial {info.serial}, the run was started with "
                             f"{recorded}; connect the same unit to resume")
        ch.serial = serial
        with self.interrupts.critical():
            ch.writer.update_meta(imu={"serial": serial, "device_serial": info.serial, "model": info.model,
                                       "firmware": info.firmware, **({"position": ch.position} if self.multi else {})})
            if self.multi:
                self.writer.update_meta(duts=self._duts_meta())
        self.event("imu_identified", ch=ch, serial=info.serial, model=info.model, firmware=info.firmware,
                   **({} if self.multi else {"dut": serial}))
        self._write_truth(ch)
        ch.imu.configure(proc.sample_rate_hz)
        ch.status = "recording"

    def _execute(self) -> None:
        station, proc = self.station, self.procedure
        table = station.table
        for ch in self.channels:
            if ch.status != "pending":
                continue
            try:
                self._identify(ch)
            except (DriverError, OSError, RunAborted) as exc:
                if not self.multi:
                    raise
                if ch.writer is not None:
                    ch.writer.close()
                    ch.writer = None
                self._imu_failed(ch, exit_code_of(exc)[1], EXIT_ABORTED if isinstance(exc, RunAborted)
                                 else EXIT_BENCH_FAULT)
        table.connect()
        with table_safe_state(table, log_fn=lambda text: self.event("safe_stop", level="warning", message=text)):
            table.enable()
            for ch in self._active():
                ch.imu.start()
                ch.recorder = ImuRecorder(ch.imu, ch.writer, proc.sample_rate_hz,
                                          lambda name, _ch=ch, **f: self.event(name, ch=_ch, **f),
                                          clock=self.clock, read_timeout_s=getattr(ch.imu, "timeout_s", 1.0))
                self._align_clock_on_resume(ch)
                self._pause_recording(ch, None)  # nothing is the mountings' data until the first is confirmed
                ch.recorder.start()
            for ch in self._active():
                try:
                    first = ch.recorder.wait_after(None, 10.0, lambda: self._check_recorders(ch))
                except _DutDropped:
                    continue
                except (RunAborted, BenchFault) as exc:
                    self._imu_failed(ch, str(exc), exc.exit_code)
                    continue
                self.event("imu_streaming", ch=ch, first_t=first, rate_hz=proc.sample_rate_hz)
            for index, mounting in enumerate(proc.mountings):
                participants = [ch for ch in self._active() if index not in ch.completed]
                if participants:
                    self._mounting(index, mounting, participants)
            self._stop_table()
            self.event("table_stopped", message="all mountings done")
        self.event("table_disabled")

    def _align_clock_on_resume(self, ch: DutChannel) -> None:
        """A resumed run's IMU session may restart its sample clock: offset it past the recorded data."""
        last = ch.writer.last_t
        if last is None:
            return
        s = ch.imu.read(5.0)
        offset = 0.0
        if s.t <= last:
            offset = last - s.t + 1.0  # 1 s gap between the sessions, on the IMU clock
            self.event("imu_time_offset", ch=ch, offset_s=offset,
                       message=f"new IMU session started its clock at {s.t} s, before the recorded data ends "
                               f"({last} s); its samples are shifted by {offset} s")
        ch.recorder.time_offset_s = offset
        ch.recorder._take(s)

    # ------------------------------------------------------------------ one mounting
    def _mounting(self, index: int, mounting: Mounting, participants: list[DutChannel]) -> None:
        total = len(self.procedure.mountings)
        number = index + 1
        # Hands go on the table now: the motor is unpowered (idle) until the operator confirms.
        table = self.station.table
        self._stop_table()
        table.disable()
        for ch in self._active():
            self._pause_recording(ch, number)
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
        for ch in self._active():
            self._resume_recording(ch, number)
        while True:
            try:
                self.event("mounting_start", mounting=number, name=mounting.name)
                self._steps(index, mounting, participants)
                break
            except _RestartMounting:
                dropped = 0
                with self.interrupts.critical():
                    for ch in participants:
                        dropped += len(ch.writer.remove_segments(number))
                self.event("mounting_restart", mounting=number, dropped_segments=dropped)
        self._stop_table()
        for ch in participants:
            if ch.active:
                ch.completed.append(index)
                with self.interrupts.critical():
                    ch.writer.update_meta(progress=self._progress_meta(ch))
        if self.multi:
            with self.interrupts.critical():
                self.writer.update_meta(duts=self._duts_meta())
        self.event("mounting_end", mounting=number, name=mounting.name)

    def _pause_recording(self, ch: DutChannel, number: int | None) -> None:
        """The IMU goes into the technician's hands: its samples are not written until the mounting is
        confirmed (they are not the mounting's data, and an hour's wait must not cost an hour of samples)."""
        if ch.recorder is not None and not ch.recorder.paused:
            ch.recorder.pause()
            self.event("recording_paused", ch=ch, mounting=number, t=ch.recorder.latest_t,
                       message="IMU samples are not written while the IMU is remounted")

    def _resume_recording(self, ch: DutChannel, number: int) -> None:
        if ch.recorder is not None and ch.recorder.paused:
            t_now = ch.recorder.imu_time_of(self.clock.now())  # samples measured before now are the pause's
            dropped = ch.recorder.resume(t_now)
            self.event("recording_resumed", ch=ch, mounting=number, t=t_now, dropped_samples=dropped, latest_t=ch.recorder.latest_t)

    def _steps(self, index: int, mounting: Mounting, participants: list[DutChannel]) -> None:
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
            starts = self._hold(step.duration_s, target, label, participants)
            for ch, start in starts.items():
                end = ch.recorder.last_at_or_before(start + step.duration_s)
                seg = Segment(mounting=number, kind=step.kind, start=start, end=end,
                              rate=step.rate_rad_s if isinstance(step, SpinStep) else None)
                with self.interrupts.critical():
                    ch.recorder.flush()  # the segment must lie within the data on disk
                    ch.writer.add_segment(seg)
                self.event("step_end", ch=ch, mounting=number, step=s_index + 1, kind=step.kind, start=start,
                           end=end, samples=ch.recorder.n_samples)
            self._bench_done_s += step.duration_s + step.settle_s

    # ------------------------------------------------------------------ motion and waiting
    def _check_recorders(self, waiting_for: DutChannel | None = None) -> None:
        """A recorder that stopped with an error fails its IMU (:meth:`_imu_failed`); raises _DutDropped when
        the DUT being waited for is no longer recording."""
        for ch in self._active():
            if ch.recorder is not None and ch.recorder.error is not None:
                exc = ch.recorder.error
                if isinstance(exc, OSError):  # writing imu.csv: the disk is the whole bench's, every DUT's
                    raise BenchFault(f"recording the IMU{' ' + ch.name if self.multi else ''}: "
                                     f"{exit_code_of(exc)[1]}") from exc
                self._imu_failed(ch, f"IMU: {type(exc).__name__}: {exc}",
                                 EXIT_BENCH_FAULT if isinstance(exc, DriverError) else EXIT_ABORTED)
        if waiting_for is not None and not waiting_for.active:
            raise _DutDropped

    def _progress_state(self, label: str, rate: float, target: float | None, left_s: float | None) -> dict:
        t0, done0, planned = self._step_mark  # bench time done so far, the current step's share by the clock
        done = self._bench_done_s if t0 is None else max(
            self._bench_done_s, done0 + min(planned, self.clock.now() - t0))
        state = {"step": label, "rate_rad_s": rate, "target_rad_s": target, "left_s": left_s,
                 "samples": sum(ch.recorder.n_samples for ch in self.channels if ch.recorder),
                 "bench_done_s": done, "bench_total_s": self.procedure.bench_time_s(),
                 "t": self.clock.now()}
        if self.multi:
            state["duts"] = [{"position": ch.position, "serial": ch.serial, "status": ch.status,
                              "samples": ch.recorder.n_samples if ch.recorder else 0,
                              "lost_samples": ch.recorder.lost_samples if ch.recorder else 0}
                             for ch in self.channels]
        return state

    def _poll(self, label: str, target: float | None, left_s: float | None = None,
              waiting_for: DutChannel | None = None) -> float:
        """One supervision tick: interrupts, IMU health, table state; returns the table rate (rad/s)."""
        self._handle_interrupt_in_motion()
        self._check_recorders(waiting_for)
        state = self.station.table.state()  # raises TableFault when the drive faulted
        if state.fault:
            raise TableFault(f"table reports a fault: {state.fault}")
        self._record_table(state)
        self._check_lag()
        self.reporter.progress(self._progress_state(label, state.rate_rad_s, target, left_s))
        return state.rate_rad_s

    def _record_table(self, state) -> None:
        """Append the table feedback to table.csv, its time put on the IMU clock (the recording's time base);
        with several DUTs to each DUT's table.csv on its own IMU clock, and to RUN/table.csv on the host clock."""
        if self.multi:
            with self.interrupts.critical():
                self.writer.append_table(state.t, state.angle_rad, state.rate_rad_s)
        for ch in self._active():
            rec = ch.recorder
            if rec is None or rec.latest_t is None:
                continue
            t = rec.imu_time_of(state.t)
            last = ch.writer.last_table_t
            if last is None or t > last:
                with self.interrupts.critical():
                    ch.writer.append_table(t, state.angle_rad, state.rate_rad_s)

    LAG_WARNING_S = 10.0

    def _check_lag(self) -> None:
        """Warn once per IMU when its samples arrive more than LAG_WARNING_S of IMU clock late: the host cannot
        keep up (on the simulated station: the virtual clock runs too fast for this machine)."""
        for ch in self._active():
            rec = ch.recorder
            if rec is None or rec.latest_t is None or ch.lag_warned:
                continue
            lag = rec.imu_time_of(self.clock.now()) - rec.latest_t
            if lag > self.LAG_WARNING_S:
                ch.lag_warned = True
                speed = getattr(self.clock, "speed", 1.0)
                hint = f"; try a lower --speed than {speed:g}" if speed > 1 else ""
                self.event("imu_lag", level="warning", ch=ch, lag_s=lag,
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

    def _hold(self, duration: float, target: float, label: str,
              participants: list[DutChannel]) -> dict[DutChannel, float]:
        """Record ``duration`` s of each participant's IMU clock from its first sample measured after now; returns
        each DUT's segment start. A segment is recorded again (up to MAX_SEGMENT_RETRIES times) when the table
        rate feedback leaves the tolerance (for every DUT: the motion is shared), or, for the DUTs concerned only,
        when IMU samples go missing inside it (solvers may assume a uniform grid) or the IMU itself did not see
        steady motion (:func:`unsteady_segment`). Past the retries the run aborts for a table problem; a DUT's
        own problem aborts that DUT (:meth:`_imu_failed`)."""
        tol = 5 * self._tolerance(target)
        done: dict[DutChannel, float] = {}
        pending = list(participants)
        problems: dict[DutChannel, dict] = {}
        common: dict = {}
        for attempt in range(self.MAX_SEGMENT_RETRIES + 1):
            pending = [ch for ch in pending if ch.active]
            if not pending:
                break
            # The segment starts with the first sample *measured* after now (the settling time is over), not the
            # first to arrive: under a fast virtual clock samples arrive seconds of virtual time late.
            t_host = self.clock.now()
            starts: dict[DutChannel, float] = {}
            # gaps from here on, those after the start count: the recorder may take the start and a gap
            # after it in one batch, before wait_after returns
            n_gaps = {ch: len(ch.recorder.gaps) for ch in pending}
            for ch in pending:
                try:
                    t_now = ch.recorder.imu_time_of(t_host)
                    starts[ch] = ch.recorder.wait_after(t_now, 10.0, lambda _ch=ch: self._poll(label, target,
                                                                                               waiting_for=_ch))
                except _DutDropped:
                    continue
                except (RunAborted, BenchFault) as exc:
                    self._imu_failed(ch, str(exc), exc.exit_code)
                    continue
                self.event("segment_start", ch=ch, start=starts[ch], attempt=attempt + 1, target_rad_s=target)
            edge = min(0.5, duration / 4)  # s of IMU clock at each end of the segment for the steadiness check
            rate_at_start: dict[DutChannel, float | None] = {}
            finished: dict[DutChannel, dict | None] = {}
            common = {}
            while True:
                left = None
                for ch, start in starts.items():
                    if ch in finished:
                        continue
                    if not ch.active:
                        finished[ch] = {"message": "aborted"}
                        continue
                    rec, end = ch.recorder, start + duration
                    new_gaps = [g for g in rec.gaps[n_gaps[ch]:] if start < g[1] <= end]
                    if new_gaps:
                        finished[ch] = dict(gap=list(new_gaps[0]), message=f"{label}: IMU samples missing inside "
                                                                           "the segment; recording it again")
                        continue
                    latest = rec.latest_t
                    if rate_at_start.get(ch) is None and latest is not None and latest >= start + edge:
                        rate_at_start[ch] = rec.mean_rate(start, start + edge)
                    if latest is not None and latest >= end:
                        finished[ch] = unsteady_segment(target, rate_at_start.get(ch), rec.mean_rate(end - edge, end),
                                                        label)
                        continue
                    if latest is not None:
                        left = end - latest if left is None else max(left, end - latest)
                if len(finished) == len(starts):
                    break
                measured = self._poll(label, target, left)
                if abs(measured - target) > tol:
                    common = dict(target_rad_s=target, measured_rad_s=measured,
                                  message=f"{label}: table rate {measured:.4f} rad/s, commanded {target} rad/s "
                                          f"(tolerance {tol:.3g} rad/s); recording it again")
                    self.event("rate_deviation", level="warning", **common)
                    self._wait_virtual(1.0, label + " settling again", target)
                    break
                self.clock.sleep(self.poll_s)
            if not common:
                for ch, problem in finished.items():
                    if problem is None:
                        done[ch] = starts[ch]
                    elif ch.active:
                        problems[ch] = problem
            pending = [ch for ch in pending if ch not in done and ch.active]
            if pending and attempt < self.MAX_SEGMENT_RETRIES:
                if common:
                    self.event("segment_retry", level="warning", start=min(starts.values(), default=None),
                               attempt=attempt + 1, **common)
                else:
                    for ch in pending:
                        self.event("segment_retry", level="warning", ch=ch, start=starts.get(ch),
                                   attempt=attempt + 1, **problems[ch])
        if common and pending:  # the table's own fault
            raise BenchFault(f"{label}: no clean segment in {self.MAX_SEGMENT_RETRIES + 1} attempts "
                             f"({common['message']})")
        for ch in pending:
            self._imu_failed(ch, f"{label}: no clean segment in {self.MAX_SEGMENT_RETRIES + 1} attempts "
                                 f"({problems[ch]['message']})")
        return done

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
    def _solve(self, ch: DutChannel) -> RunResult:
        """Solve one DUT's recording, judge it, write its report and store it."""
        from benchctl.solve import SharedWork, solve_recording

        proc = self.procedure
        if self._ekf_warmup is not None:
            from benchctl.calib import ekf_warmup

            ekf_warmup.wait(self._ekf_warmup)  # the EKF solve below then loads the compiled kernel
            self._ekf_warmup = None
        shared = SharedWork()  # auto's FFT start is the fft comparison's, the noise analysis every method's
        ekf_history = None
        if "ekf" in proc.methods:  # the report plots the EKF's estimates over time
            from benchctl.calib.ekf import EstimateHistory

            ekf_history = EstimateHistory()
        try:
            recording = read_recording(ch.run_dir)
            cal = solve_recording(recording, method=proc.methods[0], gauge=proc.gauge, history=ekf_history,
                                  shared=shared)
            path = ch.run_dir / "calibration.yaml"
            cal.write(path)
            fsync_path(path)  # the result is on the disk before run.yaml gives its verdict
            self.event("solved", ch=ch, method=proc.methods[0], file=str(path), residuals=dict(cal.residuals))
        except Exception as exc:  # noqa: BLE001 - any solver failure is reported, the recording stays
            # a full disk is the bench's fault; a recording the solver cannot calibrate is not a verdict either
            code = EXIT_BENCH_FAULT if isinstance(exc, OSError) else EXIT_ABORTED
            detail = exit_code_of(exc)[1] if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
            message = f"solving failed: {detail}"
            self._bookkeeping(self.event, "solve_error", ch=ch, level="error", message=message,
                              hint=f"benchctl solve {ch.run_dir}")
            self._bookkeeping(ch.writer.update_meta, result={"verdict": None, "error": message})
            return RunResult(code, "complete", run_dir=ch.run_dir, message=message)
        # The other methods are for comparison: one that fails (an EKF that diverges) is reported, not fatal.
        comparisons = []
        for method in proc.methods[1:]:
            try:
                other = solve_recording(recording, method=method, gauge=proc.gauge, history=ekf_history,
                                        shared=shared)
                path = ch.run_dir / f"calibration-{method}.yaml"
                other.write(path)
                comparisons.append(other)
                self.event("solved", ch=ch, method=method, file=str(path), residuals=dict(other.residuals))
            except Exception as exc:  # noqa: BLE001
                self.event("solve_error", ch=ch, level="warning", method=method,
                           message=f"{method} (comparison only) failed: {type(exc).__name__}: {exc}")
        verdicts = proc.limits.evaluate(cal)
        verdict = overall_verdict(verdicts)
        try:
            ch.writer.update_meta(result={"verdict": verdict, "method": proc.methods[0],
                                          "checks": [{"name": v.name, "value": v.value, "limit": v.limit,
                                                      "verdict": v.verdict} for v in verdicts]})
        except OSError as exc:  # the verdict is known but not kept: not a result a line may count
            message = f"the verdict ({verdict}) could not be written to run.yaml: {exit_code_of(exc)[1]}"
            self._bookkeeping(self.event, "fault", ch=ch, level="error", message=message)
            return RunResult(EXIT_BENCH_FAULT, "complete", verdict, verdicts, ch.run_dir, cal, message=message)
        try:
            from benchctl.report import write_run_report

            report = write_run_report(ch.run_dir / "report.html", cal, recording, verdicts, verdict, comparisons,
                                      limits=proc.limits, ekf_history=ekf_history, store_path=self.store_path)
            self.event("report", ch=ch, file=str(report))
        except Exception as exc:  # noqa: BLE001 - the result stands without its HTML page
            self.event("report_error", ch=ch, level="warning", message=f"report.html not written: {exc}")
        code, message = EXIT_FAIL if verdict == "FAIL" else EXIT_PASS, ""
        if self.store_path is not None:
            code, message = self._store(ch, cal, verdict, code)
        self._bookkeeping(self.event, "verdict", ch=ch, verdict=verdict, checks=[list(v) for v in verdicts])
        return RunResult(code, "complete", verdict, verdicts, ch.run_dir, cal, message)

    def _store(self, ch: DutChannel, cal, verdict: str, code: int) -> tuple[int, str]:
        """The result into the outbox, then the database (TEAM.md: an unreachable database is a warning when the
        outbox keeps the result; a result kept nowhere is a bench fault, exit 3)."""
        from benchctl.store import deliver, describe, result_record

        record = result_record(cal, verdict, str(ch.run_dir), position=ch.position or None)
        try:
            out = deliver(record, self.store_path, self.outbox_dir)
        except BenchFault as exc:
            self._bookkeeping(self.event, "store_error", ch=ch, level="error", message=str(exc), uid=record["uid"])
            return EXIT_BENCH_FAULT, str(exc)
        except Exception as exc:  # noqa: BLE001 - e.g. a bad URL: the run directory holds the result regardless
            message = (f"result not stored in {describe(self.store_path)}: {exit_code_of(exc)[1]} (the result is in "
                       f"{ch.run_dir / 'calibration.yaml'})")
            self._bookkeeping(self.event, "store_error", ch=ch, level="error", message=message, uid=record["uid"])
            return EXIT_BENCH_FAULT, message
        if out["stored"] is not None:
            self._bookkeeping(self.event, "stored", ch=ch, database=describe(self.store_path), id=out["stored"],
                              uid=record["uid"])
        else:
            self._bookkeeping(self.event, "store_deferred", ch=ch, level="warning", message=out["warning"],
                              outbox=out["outbox"], uid=record["uid"])
        return code, ""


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


def run_dir_name(procedure_name: str) -> str:
    """A directory name from a procedure's name: letters, digits, '.', '_' and '-' only, no leading dot, at most
    64 characters (a name such as ``../../x`` or ``a/b`` must not place the run outside ``runs/``)."""
    import re

    name = re.sub(r"[^A-Za-z0-9._-]+", "-", procedure_name).strip("-.") or "run"
    return name[:64]


def new_run_dir(root: str | Path, procedure_name: str, taken=()) -> Path:
    """A fresh run directory under ``root``: ``<UTC time>-<procedure>`` (the name sanitised by
    :func:`run_dir_name`), with ``-2``, ``-3`` ... when taken (on disk or in ``taken``, names of runs not written
    yet)."""
    import datetime as _dt

    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = Path(root) / f"{stamp}-{run_dir_name(procedure_name)}"
    path, k = base, 1
    while path.exists() or path.name in taken:
        k += 1
        path = Path(f"{base}-{k}")
    return path

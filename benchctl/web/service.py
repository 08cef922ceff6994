"""The station behind ``benchctl serve``: one run at a time, the procedures it offers, its recent runs."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import yaml

from benchctl.runner import new_run_dir
from benchctl.web.session import ABORT_SOURCE, WebOperator, WebReporter, WebRun

log = logging.getLogger(__name__)


class StationBusy(RuntimeError):
    """The station already runs a procedure (HTTP 409)."""


class StationService:
    """``config``: a StationConfig (None: the simulated station); runs go to ``runs_dir``, results to ``store``
    (SQLite path, None for none); ``procedures_dir``: the procedures the page offers."""

    def __init__(self, config=None, runs_dir: str | Path = "runs", procedures_dir: str | Path = "procedures",
                 store: str | Path | None = "default"):
        from benchctl.station import simulated_station_config

        self.config = config or simulated_station_config()
        self.runs_dir = Path(runs_dir)
        self.procedures_dir = Path(procedures_dir)
        self.store = self.runs_dir.resolve() / "results.sqlite" if store == "default" else store
        self.runs: dict[str, WebRun] = {}
        self._lock = threading.Lock()
        self._current: tuple[WebRun, threading.Thread] | None = None

    # ------------------------------------------------------------------ what the page offers
    def procedures(self) -> list[dict]:
        from benchctl.procedure import ProcedureError, load_procedure

        out = []
        for path in sorted(self.procedures_dir.glob("*.yaml")):
            try:
                proc = load_procedure(path)
            except (ProcedureError, OSError) as exc:
                out.append({"path": str(path), "name": path.stem, "error": str(exc)})
                continue
            out.append({"path": str(path), "name": proc.name, "mountings": len(proc.mountings),
                        "bench_time_s": proc.bench_time_s()})
        return out

    def recent(self, limit: int = 20) -> list[dict]:
        """The station's recent runs, newest first, from their run.yaml (this server's and earlier ones)."""
        metas = []
        for meta_path in self.runs_dir.glob("*/run.yaml"):
            try:
                metas.append((meta_path.stat().st_mtime, meta_path))
            except OSError:
                continue
        out = []
        for _, meta_path in sorted(metas, reverse=True)[:limit]:
            try:
                meta = yaml.safe_load(meta_path.read_text(encoding="utf-8")) or {}
            except (OSError, yaml.YAMLError):
                continue
            run_dir = meta_path.parent
            result = meta.get("result") or {}
            out.append({"id": run_dir.name, "created": meta.get("created"), "status": meta.get("status"),
                        "procedure": (meta.get("procedure") or {}).get("name"),
                        "dut": (meta.get("imu") or {}).get("serial"), "operator": meta.get("operator"),
                        "verdict": result.get("verdict"),
                        "report": f"/runs/{run_dir.name}/report.html" if (run_dir / "report.html").exists() else None})
        return out

    def run_dir_of(self, name: str) -> Path | None:
        """The run directory called ``name`` under runs_dir (no path tricks), or None."""
        if not name or "/" in name or "\\" in name or name.startswith("."):
            return None
        path = self.runs_dir / name
        return path if (path / "run.yaml").exists() else None

    # ------------------------------------------------------------------ one run at a time
    @property
    def current(self) -> WebRun | None:
        return self._current[0] if self._current else None

    def busy(self) -> bool:
        return self._current is not None and self._current[1].is_alive()

    def start(self, procedure_path: str, dut: str = "", operator: str = "") -> WebRun:
        """Start a run in a worker thread. StationBusy if one is running; ValueError for a bad procedure."""
        from benchctl.procedure import ProcedureError, load_procedure

        try:
            procedure = load_procedure(procedure_path)
        except ProcedureError as exc:
            raise ValueError(str(exc)) from None
        except OSError as exc:
            raise ValueError(f"{procedure_path}: cannot read the procedure ({exc.strerror})") from None
        with self._lock:
            if self.busy():
                raise StationBusy(f"the station is running {self.current.id}; one run at a time")
            run_dir = new_run_dir(self.runs_dir, procedure.name, self.runs)
            run = WebRun(id=run_dir.name, procedure=procedure.name, dut=dut, operator=operator, run_dir=run_dir,
                         bench_total_s=procedure.bench_time_s(), total_mountings=len(procedure.mountings))
            thread = threading.Thread(target=self._run, args=(run, procedure), name=f"run-{run.id}", daemon=True)
            self.runs[run.id] = run
            self._current = (run, thread)
            thread.start()
        return run

    def _run(self, run: WebRun, procedure) -> None:
        from benchctl.runner import Runner
        from benchctl.station import build_station

        try:
            station = build_station(self.config, procedure.site, sample_rate_hz=procedure.sample_rate_hz)
            with station:
                runner = Runner(procedure, station, run.run_dir, operator=WebOperator(run), reporter=WebReporter(run),
                                interrupts=run.interrupts, operator_name=run.operator, dut=run.dut or None,
                                store_path=self.store)
                run.runner = runner
                result = runner.run()
                table = self._table_at_end(station)
            status = _status_of(result, run)
            with run.cond:
                run.status, run.message, run.table = status, result.message, table
                run.verdict = result.verdict
                run.changed()
        except Exception as exc:  # noqa: BLE001 - a station that cannot start is a failed run, said plainly
            log.exception("run %s failed", run.id)
            with run.cond:
                run.status, run.message = "failed", f"{type(exc).__name__}: {exc}"
                run.changed()

    @staticmethod
    def _table_at_end(station, wait_wall_s: float = 10.0) -> dict:
        """The table as the run left it: rate (rad/s) and enabled, once the shaft is at rest; on the simulated
        station also the emulated drive's own view (idle, rate)."""
        deadline = time.monotonic() + wait_wall_s
        while True:
            state = station.table.state()
            if abs(state.rate_rad_s) < 1e-3 or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        out = {"rate_rad_s": float(state.rate_rad_s), "enabled": bool(state.enabled)}
        if station.drive_emulator is not None:
            snap = station.drive_emulator.snapshot()
            out["emulator"] = {"idle": bool(snap.idle), "rate_rad_s": float(snap.rate_rad_s)}
        out["at_rest"] = abs(out["rate_rad_s"]) < 1e-3 and not out["enabled"]
        return out

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Abort a run still going (server stopping) and wait for its safe end."""
        if self.busy():
            run, thread = self._current
            run.abort()
            thread.join(timeout_s)


def _status_of(result, run: WebRun) -> str:
    if result.status == "complete":
        return "complete" if result.verdict is not None else "failed"
    if run.abort_requested or result.message.startswith(("operator aborted", "aborted by")) \
            or ABORT_SOURCE in result.message:
        return "aborted"
    return "failed"

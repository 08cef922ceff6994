"""Fault injection on a simulated bench whose devices outlive the controller process.

``Bench`` holds the simulated world and its emulated devices (the MTi on a pty, the ODrive behind an emulated
serial CAN adapter on another pty) in *this* process; each run or resume is a separate controller process
(forked from a multiprocessing forkserver that has benchctl imported already, so a process costs tens of ms)
that reaches them through the real drivers, exactly as ``benchctl run`` reaches real hardware. A SIGKILL of
that process therefore leaves what a crash leaves on a real bench: a drive still under its last command until
its own watchdog stops it, an IMU still streaming into its port, and a run directory as the kernel had it.
All processes share one virtual clock (the same epoch and speed on the system's monotonic clock).

Used by ``tests/test_fault_matrix.py`` and ``benchmarks/fault_matrix.py``.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

SPEED = 30.0  # virtual s per wall s: two processes and two ptys per run keep up at this on a loaded host
# the emulated drive's watchdog, s of wall time: a dead controller's table is stopped then. Long enough that a
# controller starved of the CPU on a loaded host (tens of processes on two cores) still feeds it in time.
WATCHDOG_WALL_S = 2.5
PRELOAD = ["benchctl.runner", "benchctl.station", "benchctl.solve", "benchctl.calib.fft", "benchctl.report",
           "drivers.odrive_can", "drivers.xsens_serial", "can.interfaces.slcan", "fault_harness"]
_CONTEXT = None


def context():
    """The forkserver context, started once with benchctl imported (a fresh process would re-import it)."""
    global _CONTEXT
    if _CONTEXT is None:
        _CONTEXT = multiprocessing.get_context("forkserver")
        _CONTEXT.set_forkserver_preload(PRELOAD)
    return _CONTEXT


def _timings(speed: float) -> tuple[float, float]:
    """(period, timeout) in virtual s, as benchctl.station builds the simulated station."""
    period = max(0.1, 0.01 * speed)
    return period, max(5 * period, 2.0 * speed)


@dataclass
class Endpoints:
    """What a controller process needs to reach the bench (picklable)."""

    imu_port: str
    can_port: str
    device_id: int
    seed: int
    speed: float
    clock_wall0: float


class Bench:
    """The simulated world with its emulated IMU and drive, served to controller processes (module docstring)."""

    def __init__(self, seed: int = 3, speed: float = SPEED):
        import can

        from benchctl.clock import VirtualClock
        from benchctl.station import SIM_VEL_RAMP_RATE_ENDPOINT
        from sim import physics
        from sim.odrive_device import EmulatedODrive
        from sim.slcan_adapter import SlcanAdapter
        from sim.xsens_device import serial_emulator_on_tempdir

        self.seed, self.speed = seed, speed
        self.clock = VirtualClock(speed=speed)
        self.world = physics.World.default(seed=seed, grade="mems", site=physics.Site(gravity_m_s2=9.81))
        self.world.fixture_sigma_deg = 2.0
        period, _ = _timings(speed)
        channel = f"fault-bench-{uuid.uuid4().hex}"
        self._buses = [can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)]
        self.drive = EmulatedODrive(self._buses[0], node=0, clock=self.clock, shaft=self.world.shaft,
                                    vel_ramp_rate_endpoint=SIM_VEL_RAMP_RATE_ENDPOINT,
                                    watchdog_timeout_s=WATCHDOG_WALL_S * speed, heartbeat_period_s=period,
                                    encoder_period_s=period / 2).start()
        self.adapter = SlcanAdapter(self._buses[1]).start()
        self.device_id = 0x03700000 + seed % 0x10000
        self.imu = serial_emulator_on_tempdir(self.world.imu_raw, self.clock, device_id=self.device_id)
        port = self.imu.start()
        self.endpoints = Endpoints(self.imu.link_path or port, self.adapter.port, self.device_id, seed, speed,
                                   self.clock._wall0)
        self.remounts = 0

    def truth(self):
        """The world's true calibration (what RUN/sim-truth.yaml holds on the simulated station)."""
        from benchctl.calib.model import truth_calibration

        e = self.world.errors
        return truth_calibration(e.S_f, e.b_f, e.S_w, e.b_w, source={"simulation": {"seed": self.seed}})

    def write_truth(self, run_dir: Path) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        truth = self.truth()
        truth.imu = {"serial": f"{self.device_id:08X}"}
        truth.write(run_dir / "sim-truth.yaml")

    def at_rest(self, idle: bool = False, timeout_wall_s: float = WATCHDOG_WALL_S + 3.0):
        """The drive's state once the shaft is at rest (after a SIGKILL in a spin: the watchdog's doing) and,
        ``idle``, the drive unpowered too (the watchdog disarms one left in closed loop at rest as well), or the
        last state seen when that does not come within ``timeout_wall_s``."""
        deadline = time.monotonic() + timeout_wall_s
        snap = self.drive.snapshot()
        while time.monotonic() < deadline and not (snap.rate_rad_s == 0.0 and (snap.idle or not idle)):
            time.sleep(0.005)
            snap = self.drive.snapshot()
        return snap

    def start_controller(self, procedure_file: Path, run_dir: Path, resume: bool) -> "Controller":
        parent, child = context().Pipe()
        proc = context().Process(target=_controller_main, args=(self.endpoints, str(procedure_file), str(run_dir),
                                                                resume, child), daemon=True)
        proc.start()
        child.close()
        return Controller(self, proc, parent)

    def close(self) -> None:
        for closer in (self.imu.close, self.adapter.close, self.drive.close, *(b.shutdown for b in self._buses)):
            try:
                closer()
            except Exception:  # noqa: BLE001 - tear everything down
                pass


class Controller:
    """One controller process: serves its remount requests (the simulated operator turns the world's IMU)."""

    def __init__(self, bench: Bench, proc, conn):
        self.bench, self.proc, self.conn = bench, proc, conn
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            while True:
                axis = self.conn.recv()
                self.bench.world.remount(axis)
                self.bench.remounts += 1
                self.conn.send("ok")
        except (EOFError, OSError):
            return

    def kill(self) -> None:
        os.kill(self.proc.pid, 9)  # SIGKILL: no handler, no finally, no flush
        self.proc.join(10)
        self.conn.close()

    def wait(self, timeout_s: float = 900.0) -> int:  # a loaded host (load 25 on 2 cores) takes minutes
        self.proc.join(timeout_s)
        if self.proc.exitcode is None:
            self.kill()
            raise TimeoutError(f"controller still running after {timeout_s} s")
        self.conn.close()
        return self.proc.exitcode


def _controller_main(endpoints: Endpoints, procedure_file: str, run_dir: str, resume: bool, conn) -> None:
    """A controller process: the real drivers on the bench's ports, the runner, then exit with its code."""
    from benchctl.clock import VirtualClock
    from benchctl.interrupts import Interrupts
    from benchctl.operators import AutoOperator
    from benchctl.procedure import load_procedure
    from benchctl.resume import resume_info
    from benchctl.runner import ResumeState, Runner
    from benchctl.station import SIM_VEL_RAMP_RATE_ENDPOINT, Station, simulated_station_config
    from drivers.odrive_can import ODriveCanTable
    from drivers.xsens_serial import XsensSerialImu

    class RemoteWorldStation(Station):
        def remount(self, axis):
            conn.send(axis)
            conn.recv()

    clock = VirtualClock(speed=endpoints.speed)
    clock._wall0 = endpoints.clock_wall0  # one time line with the bench process
    period, timeout = _timings(endpoints.speed)
    imu = XsensSerialImu(port=endpoints.imu_port, clock=clock, timeout_s=timeout, min_wall_timeout_s=2.0)
    table = ODriveCanTable(interface="slcan", channel=endpoints.can_port, node=0, clock=clock,
                           vel_ramp_rate_endpoint=SIM_VEL_RAMP_RATE_ENDPOINT, heartbeat_timeout_s=timeout,
                           feed_period_s=period / 2, connect_timeout_s=4 * timeout, estimate_max_age_s=period,
                           bus_kwargs={"sleep_after_open": 0},
                           firmware="0.6")  # stated, as a station file would: identification over a loaded
                           # pty races its own wait, and it is not what these cases are about
    config = simulated_station_config(seed=endpoints.seed, speed=endpoints.speed)
    station = RemoteWorldStation(config, clock, imu, table, closers=[imu.close, table.close],
                                 site={"gravity": 9.81, "latitude_deg": None, "shaft_azimuth_deg": None,
                                       "earth_rate": False})
    try:
        procedure = load_procedure(procedure_file)
        state = ResumeState(resume_info(run_dir)["completed"]) if resume else None
        with station:
            result = Runner(procedure, station, run_dir, operator=AutoOperator(), interrupts=Interrupts(),
                            operator_name="fault-matrix", resume=state, store_path=None).run()
    except BaseException as exc:  # noqa: BLE001 - the exit code says it, as benchctl run would
        from benchctl.errors import exit_code_of

        os._exit(exit_code_of(exc)[0])
    os._exit(result.exit_code)


# ============================================================================================== observations
def journal_lines(run_dir: Path) -> int:
    try:
        with open(Path(run_dir) / "journal.jsonl", "rb") as fh:
            return fh.read().count(b"\n")
    except OSError:
        return 0


def _keys(entries):
    """(event, mounting, step) of each journal entry, the mounting and step being the ones under way."""
    mounting = step = None
    for e in entries:
        if "mounting" in e and e["event"] in ("prompt", "mounting_start", "answer"):
            mounting, step = e["mounting"], None
        if e["event"] == "step_start":
            step = e["step"]
        yield ({"run_resume": "run_start"}.get(e["event"], e["event"]), mounting, step)
        if e["event"] == "mounting_end":
            mounting = step = None


def reference_points(run_dir: Path) -> dict:
    """Each event of an uninterrupted run's journal -> its index: the points a kill is placed at."""
    index: dict = {}
    for i, key in enumerate(_keys(_entries(Path(run_dir) / "journal.jsonl"))):
        index.setdefault(key, i + 1)
    return index


def _entries(path: Path, start: int = 0) -> list[dict]:
    import json

    try:
        lines = path.read_bytes().split(b"\n")[start:-1]  # whole lines only
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            pass  # a line torn by an earlier kill (a resume repairs it)
    return out


def kill_at_point(controller: Controller, run_dir: Path, points: dict, point: int,
                  poll_wall_s: float = 0.002) -> bool:
    """SIGKILL the controller when its journal reaches what was line ``point`` of the uninterrupted run
    (``points``: :func:`reference_points`): the same event of the same mounting and step, wherever this
    controller started from. False if it ended first."""
    path = Path(run_dir) / "journal.jsonl"
    start = journal_lines(run_dir)
    while controller.proc.is_alive():
        for key in _keys(_entries(path, start)):
            if points.get(key, 0) >= point:
                controller.kill()
                return True
        time.sleep(poll_wall_s)
    controller.wait()
    return False


def published(run_dir: Path) -> dict:
    """What run.yaml publishes now: {mounting number: [(kind, start, end)]} of the mountings it lists complete,
    and the rows of imu.csv inside each (bytes), to check later that none of it was lost."""
    path = Path(run_dir) / "run.yaml"
    if not path.exists():
        return {}
    meta = yaml.safe_load(path.read_text())
    done = set((meta.get("progress") or {}).get("completed_mountings") or [])
    segments = [s for s in meta.get("segments") or [] if s["mounting"] in done]
    rows = _rows(Path(run_dir) / "imu.csv")
    out = {}
    for m in sorted(done):
        segs = [(s["kind"], s["start"], s["end"]) for s in segments if s["mounting"] == m]
        out[m] = (segs, [rows_between(rows, start, end) for _, start, end in segs])
    return out


def _rows(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines()[1:] if path.exists() else []


def rows_between(rows: list[bytes], start: float, end: float) -> bytes:
    t = np.array([float(r.split(b",", 1)[0]) for r in rows]) if rows else np.empty(0)
    lo, hi = np.searchsorted(t, start, "left"), np.searchsorted(t, end, "right")
    return b"\n".join(rows[lo:hi])

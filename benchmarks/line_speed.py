"""Several IMUs per run on the simulated station: bench time per IMU for N = 1, 2, 4, 8, and what 8 IMUs at
400 Hz cost (process CPU) and whether they stream at 400 Hz.

    .venv/bin/python benchmarks/line_speed.py --repeats 2      # all three parts (about 20 min on a loaded machine)
    .venv/bin/python benchmarks/line_speed.py --part bench     # one of: bench, rate400, driver400

``bench``: ``benchctl run`` of procedures/eol-short.yaml (6 mountings, 100 Hz) through the Runner on the
simulated station with N emulated MTis (virtual clock x``--speed``), ``--repeats`` runs each: the run's wall time
(recording, then solving every DUT), the virtual bench time it took, both per IMU, and whether the IMUs kept up
(the largest lag of a DUT's samples behind the virtual clock, lost samples, segments recorded again). Medians
over the repeats.

``rate400``: the simulated station with 8 emulated MTis and a 400 Hz procedure (one mounting, stop / spin /
stop of 10 s) at x1 (the real clock) and faster: each DUT's sample rate in its segments (on its IMU clock and
per wall second), lost samples, the largest lag, the baud rate the drivers chose, and the process CPU by thread
(the emulators, the recorders that read the drivers and write the recordings, the rest), i.e. what limits it.

``driver400``: the bench controller's side alone, as on a real line: 8 emulated MTis in processes of their own
(``python -m sim.serve_xsens``), 8 ``XsensSerialImu`` drivers at 400 Hz (baud switching) with 8 recorders writing
``benchctl-recording/1`` directories, real clock, ``--seconds``: this process's CPU per second of wall time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.operators import AutoOperator  # noqa: E402
from benchctl.procedure import load_procedure  # noqa: E402
from benchctl.recording import read_recording  # noqa: E402
from benchctl.run_layout import dut_dirs, is_multi_run  # noqa: E402
from benchctl.runner import Runner  # noqa: E402
from benchctl.station import build_station, simulated_station_config  # noqa: E402

TICKS = os.sysconf("SC_CLK_TCK")

PROCEDURE_400 = """\
format: benchctl-procedure/1
name: rate-400
sample_rate: 400 Hz
site: {gravity: 9.81, earth_rate: false}
defaults: {accel: 2 rad/s^2, settle: 1 s}
mountings:
  - {name: +z, axis: "+z", prompt: "z up", steps: [{stop: {duration: 10 s}}, {spin: {rate: 2 rad/s, duration: 10 s}}, {stop: {duration: 10 s}}]}
solve: {methods: [fft]}
limits:
  accelerometer: {scale_error: 0.05, misalignment: 0.05, bias: 0.5 m/s^2}
  gyroscope: {scale_error: 0.05, misalignment: 0.05, bias: 0.05 rad/s}
"""


# ---------------------------------------------------------------------------------------------- measuring
class LagWatch:
    """Every 0.2 s of wall time: how far each recorder's newest sample lags behind the virtual clock (s of IMU
    clock); and the CPU of each kind of thread (threads end with the run: their last reading is kept)."""

    def __init__(self, runner, period_s: float = 0.2):
        self.runner, self.period_s = runner, period_s
        self.max_lag: dict[int, float] = {}
        self.cpu: dict[str, float] = {}
        self._cpu_by_tid: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="lag-watch", daemon=True)

    def __enter__(self):
        self._read_cpu()  # the main thread's earlier work (imports, earlier runs) is not this run's
        self._cpu_at_start = {tid: seconds for tid, (_, seconds) in self._cpu_by_tid.items()}
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def _watch(self) -> None:
        while not self._stop.wait(self.period_s):
            now = self.runner.clock.now()
            for ch in self.runner.channels:
                rec = ch.recorder
                if rec is not None and rec.latest_t is not None and ch.active and not rec.paused:
                    lag = rec.imu_time_of(now) - rec.latest_t
                    self.max_lag[ch.index] = max(self.max_lag.get(ch.index, 0.0), lag)
            self._read_cpu()

    def _read_cpu(self) -> None:
        names = {t.native_id: t.name for t in threading.enumerate()}
        for tid in os.listdir("/proc/self/task"):
            try:
                fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            self._cpu_by_tid[int(tid)] = (names.get(int(tid), "other"), (int(fields[11]) + int(fields[12])) / TICKS)

    def cpu_by_kind(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for tid, (name, seconds) in self._cpu_by_tid.items():
            seconds -= self._cpu_at_start.get(tid, 0.0)
            kind = ("emulated MTis" if name.startswith("xsens-emulator") else
                    "recorders (driver read, recording write)" if name.startswith("imu-recorder") else
                    "runner, table and the rest")
            out[kind] = out.get(kind, 0.0) + seconds
        return out


def simulated_run(procedure, n_imus: int, speed: float | None, seed: int, out_dir: Path, solve: bool = True):
    """One run on the simulated station; what it took and how each DUT's recording came out."""
    config = simulated_station_config(seed=seed, imus=n_imus, speed=speed or 1.0)
    t0, cpu0 = time.perf_counter(), time.process_time()
    with build_station(config, procedure.site, realtime=speed is None,
                       sample_rate_hz=procedure.sample_rate_hz) as station:
        events: list[dict] = []
        virtual: dict[str, float] = {}

        class Collect:  # every event, and the virtual clock when the run starts and when the table is off
            def event(self, entry):
                events.append(entry)
                if entry["event"] in ("run_start", "table_disabled"):
                    virtual[entry["event"]] = station.clock.now()

            def progress(self, state):
                pass

            def close(self):
                pass

        runner = Runner(procedure, station, out_dir, operator=AutoOperator(), reporter=Collect(), solve=solve,
                        store_path=None)
        with LagWatch(runner) as watch:
            result = runner.run()
        # an aborted run (a host that cannot keep up) still says how far it came
        virtual_s = virtual.get("table_disabled", station.clock.now()) - virtual["run_start"]
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    from benchctl.control import parse_time

    def at(entry) -> float:
        return parse_time(entry["wall"]).timestamp()

    first = {}
    for e in events:
        first.setdefault(e["event"], at(e))
    recorded_s = first.get("table_disabled", first["run_end"]) - first["run_start"]
    # after the table: each DUT solved (its first method), then its report.html written (the operator's figures)
    solve_s = report_s = 0.0
    mark = first["table_disabled"]
    for e in events:
        if e["event"] in ("solved", "solve_error", "report", "report_error") and at(e) >= mark:
            if e["event"].startswith("report"):
                report_s += at(e) - mark
            else:
                solve_s += at(e) - mark
            mark = at(e)
    dirs = [d for _, d in dut_dirs(out_dir)] if is_multi_run(out_dir) else [out_dir]
    rates, lost = [], 0
    for ch in runner.channels:
        lost += ch.recorder.lost_samples if ch.recorder else 0
    for d in dirs:
        rec = read_recording(d)
        for seg in rec.segments:
            sl = rec.segment_samples(seg)
            rates.append((sl.stop - sl.start - 1) / (seg.end - seg.start))
    rates = rates or [float("nan")]
    baud = sorted({e["baudrate"] for e in events if e["event"] == "imu_baudrate"})
    return {"wall_s": wall, "recorded_wall_s": recorded_s, "solve_wall_s": solve_s, "report_wall_s": report_s,
            "virtual_s": virtual_s,
            "cpu_s": cpu, "cpu_by_kind": watch.cpu_by_kind(), "max_lag_s": max(watch.max_lag.values(), default=0.0),
            "lost": lost, "retries": sum(e["event"] == "segment_retry" for e in events),
            "lag_warnings": sum(e["event"] == "imu_lag" for e in events), "rate_min_hz": min(rates),
            "rate_median_hz": statistics.median(rates), "baudrates": baud, "status": result.status,
            "verdicts": [d.verdict for d in result.duts] if result.duts else [result.verdict],
            "message": result.message}


# ---------------------------------------------------------------------------------------------- parts
def part_bench(args) -> None:
    procedure = load_procedure(ROOT / "procedures" / "eol-short.yaml")
    print(f"bench time per IMU: {procedure.name} ({len(procedure.mountings)} mountings, "
          f"{procedure.bench_time_s():.0f} s of planned bench time, {procedure.sample_rate_hz:g} Hz), simulated "
          f"station x{args.speed:g}, {args.repeats} runs each, medians")
    print("| N | wall s | of it recording | solving | report.html | wall s per IMU | virtual bench s | per IMU | "
          "largest lag s | lag warnings | lost samples | segments again | verdicts |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for n in args.imus:
        rows = []
        for r in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix="line-speed-") as tmp:
                rows.append(simulated_run(procedure, n, args.speed, 10 + r, Path(tmp) / "run"))
        med = {k: statistics.median(row[k] for row in rows) for k in
               ("wall_s", "recorded_wall_s", "solve_wall_s", "report_wall_s", "virtual_s", "max_lag_s")}
        verdicts = [v for row in rows for v in row["verdicts"]]
        print(f"| {n} | {med['wall_s']:.1f} | {med['recorded_wall_s']:.1f} | {med['solve_wall_s']:.1f} | "
              f"{med['report_wall_s']:.1f} | {med['wall_s'] / n:.1f} | {med['virtual_s']:.0f} | "
              f"{med['virtual_s'] / n:.0f} | {med['max_lag_s']:.1f} | {sum(r['lag_warnings'] for r in rows)} | "
              f"{sum(r['lost'] for r in rows)} | {sum(r['retries'] for r in rows)} | "
              f"{verdicts.count('PASS')}/{len(verdicts)} PASS |")
        for row in rows:
            if row["status"] != "complete":
                print(f"    N = {n}: run {row['status']}: {row['message']}")
        sys.stdout.flush()


def part_rate400(args) -> None:
    with tempfile.TemporaryDirectory(prefix="line-400-") as tmp:
        path = Path(tmp) / "rate-400.yaml"
        path.write_text(PROCEDURE_400)
        procedure = load_procedure(path)
        print(f"\n8 emulated MTis, a 400 Hz procedure ({procedure.bench_time_s():.0f} s of bench time), simulated "
              "station, recording only (no solve)")
        print("| clock | wall s | samples/s per DUT in segments (IMU clock) | least | largest lag s | lost | "
              "baud | process CPU, % of a core | emulators | recorders | rest |")
        print("|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|")
        for speed in args.speeds_400:
            row = simulated_run(procedure, 8, None if speed == 1 else speed, 3, Path(tmp) / f"run-{speed:g}",
                                solve=False)
            share = {k: 100 * v / row["wall_s"] for k, v in row["cpu_by_kind"].items()}
            print(f"| {'real (x1)' if speed == 1 else f'virtual x{speed:g}'} | {row['wall_s']:.1f} | "
                  f"{row['rate_median_hz']:.1f} | {row['rate_min_hz']:.1f} | {row['max_lag_s']:.2f} | {row['lost']} | "
                  f"{'/'.join(str(b) for b in row['baudrates']) or '-'} | {100 * row['cpu_s'] / row['wall_s']:.0f} | "
                  f"{share.get('emulated MTis', 0):.0f} | "
                  f"{share.get('recorders (driver read, recording write)', 0):.0f} | "
                  f"{share.get('runner, table and the rest', 0):.0f} |")
            if row["status"] != "complete":
                print(f"    run {row['status']}: {row['message']}")
            sys.stdout.flush()


def part_driver400(args) -> None:
    from benchctl.clock import RealClock
    from benchctl.imu_recorder import ImuRecorder
    from benchctl.recording import RecordingWriter
    from drivers.xsens_serial import XsensSerialImu

    print(f"\nthe bench controller alone: 8 XsensSerialImu at 400 Hz, each MTi emulated in a process of its own, "
          f"{args.seconds:g} s on the real clock, 8 recorders writing their recordings")
    servers, imus, recorders = [], [], []
    events: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="line-drv-") as tmp:
        try:
            for i in range(8):
                proc = subprocess.Popen([sys.executable, "-m", "sim.serve_xsens", "--seed", str(i + 1)], cwd=ROOT,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                servers.append(proc)
            clock = RealClock()
            for i, proc in enumerate(servers):
                port = proc.stdout.readline().strip()
                imu = XsensSerialImu(port=port, clock=clock, timeout_s=2.0)
                imu.open()
                imu.configure(400.0)
                events.extend(e for e in imu.take_events() if e.get("event") == "imu_baudrate")
                imus.append(imu)
                writer = RecordingWriter(Path(tmp) / f"dut{i}", {"status": "running", "sample_rate_hz": 400.0},
                                         ("temp", "counter", "status"))
                recorders.append((ImuRecorder(imu, writer, 400.0, lambda *a, **k: None, clock=clock), writer))
            for imu, (rec, _) in zip(imus, recorders):
                imu.start()
                rec.start()
            time.sleep(2.0)  # streaming steadily before the measurement
            n0 = [rec.n_samples for rec, _ in recorders]
            t0, cpu0 = time.perf_counter(), time.process_time()
            time.sleep(args.seconds)
            wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
            n1 = [rec.n_samples for rec, _ in recorders]
            lost = sum(rec.lost_samples for rec, _ in recorders)
        finally:
            for rec, writer in recorders:
                rec.stop()
                writer.close()
            for imu in imus:
                imu.close()
            for proc in servers:
                proc.stdin.close()
                proc.wait(timeout=10)
    rates = [(b - a) / wall for a, b in zip(n0, n1)]
    print("| samples/s per IMU (median, least) | lost | baud | this process's CPU, % of one core |")
    print("|---|---:|---|---:|")
    print(f"| {statistics.median(rates):.1f}, {min(rates):.1f} | {lost} | "
          f"{'/'.join(sorted({str(e.get('baudrate')) for e in events})) or '-'} | {100 * cpu / wall:.1f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("bench", "rate400", "driver400"), action="append")
    p.add_argument("--imus", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--speed", type=float, default=10.0, help="bench: virtual clock speed-up")
    p.add_argument("--speeds-400", type=float, nargs="+", default=[1, 2, 5], help="rate400: clock speed-ups")
    p.add_argument("--seconds", type=float, default=20.0, help="driver400: seconds measured")
    args = p.parse_args(argv)
    parts = args.part or ["bench", "rate400", "driver400"]
    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 cores shared)")
    for part in parts:
        {"bench": part_bench, "rate400": part_rate400, "driver400": part_driver400}[part](args)
    print(f"load average at end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

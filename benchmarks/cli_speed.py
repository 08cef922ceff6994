"""Every command as a user waits for it: the whole process against the floor of its own work (issue 15).

Usage: python benchmarks/cli_speed.py [--repeats 7] [--only NAME,...] [--data DIR] [--skip-run]

Each row runs a command and its floor in turn (the order alternating from pair to pair, so that a load that
comes and goes falls on both), ``--repeats`` pairs; it prints the median wall time of each and the median of
the per-pair ratios, and the same for the CPU time of the process (user + system, which a shared machine
disturbs less). Floors: ``python -c pass`` for --help; ``python -c "import numpy, scipy"`` for check and crlb;
``python -c "import numpy, scipy, yaml; numpy.loadtxt(imu.csv)"`` on the same recording for solve. The EKF row
is warm (its numba cache built before the first pair). The recordings (paper-T160 and the same plan at
T = 640 s, seed 1) are simulated into --data (default: a temporary folder) unless they are there. Last, the
simulated station: ``benchctl run procedures/paper-T40.yaml --yes`` end to end against the procedure's bench
time (``--skip-run`` leaves it out).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
BENCHCTL = [PY, "-m", "benchctl.cli"]


def timed(cmd: list[str], cwd: Path) -> tuple[float, float]:
    """(wall s, CPU s of the process and its children) of one run; a failing command stops the benchmark."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    code = os.waitstatus_to_exitcode(status)
    if code not in (0, 1):  # crlb/check exit 1 for a plan that cannot calibrate: still a measurement
        raise SystemExit(f"{' '.join(cmd)} exited {code}: {err.strip()[-500:]}")
    return wall, usage.ru_utime + usage.ru_stime


def pairs(cmd: list[str], floor: list[str], repeats: int, cwd: Path) -> dict:
    """Medians over ``repeats`` pairs run in turn (the first run of each discarded: it fills the page cache)."""
    timed(cmd, cwd), timed(floor, cwd)
    c, f = [], []
    for i in range(repeats):
        if i % 2:
            f.append(timed(floor, cwd)), c.append(timed(cmd, cwd))
        else:
            c.append(timed(cmd, cwd)), f.append(timed(floor, cwd))
    med = statistics.median
    return {"wall": med(x[0] for x in c), "floor_wall": med(x[0] for x in f),
            "ratio": med(a[0] / b[0] for a, b in zip(c, f)),
            "cpu": med(x[1] for x in c), "floor_cpu": med(x[1] for x in f),
            "cpu_ratio": med(a[1] / b[1] for a, b in zip(c, f))}


def recordings(data: Path) -> dict[int, Path]:
    """paper-T160 and its T = 640 s version, simulated once (seed 1)."""
    out = {}
    for T in (160, 640):
        run = data / f"T{T}"
        out[T] = run
        if (run / "imu.csv").is_file():
            continue
        text = (ROOT / "procedures" / "paper-T160.yaml").read_text()
        proc = data / f"paper-T{T}.yaml"
        proc.write_text(text.replace("160 s", f"{T} s").replace("name: paper-T160", f"name: paper-T{T}"))
        subprocess.run(BENCHCTL + ["simulate", str(proc), "--seed", "1", "--out", str(run)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
    return out


def rows(runs: dict[int, Path], out: Path) -> list[tuple[str, list[str], list[str], str]]:
    """(name, command, floor, target) of every row."""
    def floor_load(run):
        return [PY, "-c", f"import numpy, scipy, yaml; numpy.loadtxt({str(run / 'imu.csv')!r}, delimiter=',', "
                          "skiprows=1)"]

    def solve(T, method):
        return BENCHCTL + ["solve", str(runs[T]), "--method", method, "--out", str(out / f"T{T}-{method}.yaml")]

    scipy_floor = [PY, "-c", "import numpy, scipy"]
    return [
        ("--help", BENCHCTL + ["--help"], [PY, "-c", "pass"], ""),
        ("check paper-T160", BENCHCTL + ["check", "procedures/paper-T160.yaml"], scipy_floor, ""),
        ("crlb paper-T160", BENCHCTL + ["crlb", "procedures/paper-T160.yaml"], scipy_floor, "3"),
        ("solve T160 fft", solve(160, "fft"), floor_load(runs[160]), "1.6"),
        ("solve T160 auto", solve(160, "auto"), floor_load(runs[160]), "3"),
        ("solve T160 ekf (warm)", solve(160, "ekf"), floor_load(runs[160]), "3"),
        ("solve T160 mle", solve(160, "mle"), floor_load(runs[160]), ""),
        ("solve T640 fft", solve(640, "fft"), floor_load(runs[640]), ""),
        ("solve T640 auto", solve(640, "auto"), floor_load(runs[640]), ""),
        ("solve T640 ekf (warm)", solve(640, "ekf"), floor_load(runs[640]), ""),
    ]


def simulated_run(cwd: Path, out: Path) -> tuple[float, float, float]:
    """(wall s, bench time s, real-time factor) of ``benchctl run procedures/paper-T40.yaml --yes``."""
    from benchctl.procedure import load_procedure

    bench_s = load_procedure(ROOT / "procedures" / "paper-T40.yaml").bench_time_s()
    wall, _ = timed(BENCHCTL + ["run", str(ROOT / "procedures" / "paper-T40.yaml"), "--yes", "--out",
                                str(out / f"run-{time.time_ns()}")], cwd)
    return wall, bench_s, bench_s / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="pairs per row (default 7)")
    ap.add_argument("--only", help="comma-separated row names (substrings), e.g. 'fft,crlb'")
    ap.add_argument("--data", type=Path, help="folder for the simulated recordings (kept; default: temporary)")
    ap.add_argument("--skip-run", action="store_true", help="leave out the simulated station's run")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or Path(tmp)
        data.mkdir(parents=True, exist_ok=True)
        out = Path(tmp) / "out"
        out.mkdir()
        runs = recordings(data)
        table = rows(runs, out)
        if args.only:
            keys = args.only.split(",")
            table = [r for r in table if any(k in r[0] for k in keys)]
        if any("ekf" in r[0] for r in table):  # warm: numba's cache built (and the first-run cost shown)
            wall, _ = timed(table[[r[0] for r in table].index(next(r[0] for r in table if "ekf" in r[0]))][1], ROOT)
            print(f"(EKF warm-up solve before the pairs: {wall:.2f} s wall)")
        print(f"{args.repeats} pairs per row, medians; ratio = median over the pairs of command / floor\n")
        print("| command | wall s | floor wall s | ratio | target | CPU s | floor CPU s | CPU ratio |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        results = {}
        for name, cmd, floor, target in table:
            r = pairs(cmd, floor, args.repeats, ROOT)
            results[name] = r
            print(f"| {name} | {r['wall']:.3f} | {r['floor_wall']:.3f} | {r['ratio']:.2f} | "
                  f"{'<= ' + target if target else ''} | {r['cpu']:.3f} | {r['floor_cpu']:.3f} | "
                  f"{r['cpu_ratio']:.2f} |", flush=True)
        growth = [(m, results.get(f"solve T160 {m}"), results.get(f"solve T640 {m}"))
                  for m in ("fft", "auto", "ekf (warm)")]
        growth = [(m, a, b) for m, a, b in growth if a and b]
        if growth:
            print("\ncost growth from T = 160 s to T = 640 s (3.94x the samples; a ratio at most that is linear "
                  "or better)")
            print("| method | CPU T160 s | CPU T640 s | CPU ratio | wall ratio | floor (loadtxt) CPU ratio |")
            print("|---|---:|---:|---:|---:|---:|")
            for m, a, b in growth:
                print(f"| {m} | {a['cpu']:.3f} | {b['cpu']:.3f} | {b['cpu'] / a['cpu']:.2f} | "
                      f"{b['wall'] / a['wall']:.2f} | {b['floor_cpu'] / a['floor_cpu']:.2f} |")
        if not args.skip_run:
            got = [simulated_run(ROOT, out) for _ in range(3)]
            wall = statistics.median(g[0] for g in got)
            print(f"\nbenchctl run procedures/paper-T40.yaml --yes (simulated station, end to end): "
                  f"{got[0][1]:.0f} s of bench time in {wall:.1f} s wall (median of 3): "
                  f"{got[0][1] / wall:.0f}x real time")


if __name__ == "__main__":
    main()

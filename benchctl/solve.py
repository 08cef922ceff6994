"""``benchctl solve``: a recording into a ``benchctl-calibration/1`` file with a readable summary.

Methods: ``fft`` (spectral, closed form), ``ekf`` (generalized Kalman filter), ``mle`` (maximum likelihood,
started from the FFT solution unless ``--init`` says otherwise) and ``auto`` (FFT, then maximum likelihood).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchctl.calib.model import GAUGES, Calibration
from benchctl.recording import RecordingError, read_recording
from benchctl.report import write_report

METHODS = ("auto", "fft", "ekf", "mle")


class SolveError(RuntimeError):
    """A solver could not produce a result (not observable, diverged); the message says what to try."""


def solve_recording(recording, method: str = "auto", gauge: str = "symmetric", init: str | Calibration = "auto",
                    lever_arm: bool | str = "auto", noise: tuple[float, float] | None = None) -> Calibration:
    """Calibrate one recording. ``init``: 'nominal', 'fft', 'auto' (the method's own default) or a Calibration.
    ``noise``: (sigma_f m/s^2, sigma_w rad/s) white noise per sample for the EKF (default: from the stops)."""
    from benchctl.calib.fft import solve_fft

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "fft":
        cal = solve_fft(recording, gauge=gauge, lever_arm=lever_arm)
    elif method == "ekf":
        from benchctl.calib.ekf import solve_ekf

        start = solve_fft(recording, lever_arm=False) if init == "fft" else (
            init if isinstance(init, Calibration) else None)
        cal = solve_ekf(recording, gauge=gauge, init=start, lever_arm=bool(lever_arm is True), noise=noise)
    else:  # mle, auto
        from benchctl.calib.fft import NotObservable as FftRefused
        from benchctl.calib.mle import solve_mle

        pipeline = "fft -> mle"
        if isinstance(init, Calibration):
            start, pipeline = init, "given start -> mle"
        elif init == "nominal":
            start, pipeline = None, "nominal start -> mle"
        else:
            try:
                start = solve_fft(recording, lever_arm=lever_arm)
            except FftRefused as exc:
                # e.g. a stop that is not at rest: the ML fit (which converges from nominal values on these
                # plans) is still tried, and the result says so
                start, pipeline = None, f"fft refused ({exc}) -> mle from nominal start"
        cal = solve_mle(recording, init=start, gauge=gauge, lever_arm=lever_arm)
        cal.extra["pipeline"] = pipeline
    imu = recording.meta.get("imu") or {}
    cal.imu = {k: imu[k] for k in ("serial", "model") if k in imu}
    cal.source = {"run": str(recording.path), "created": recording.meta.get("created")}
    for key in ("procedure", "station", "operator", "software"):
        if key in recording.meta:
            cal.source[key] = recording.meta[key]
    return cal


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run directory (benchctl-recording/1)")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="solver (default: auto = FFT, then maximum likelihood from it)")
    p.add_argument("--gauge", choices=GAUGES, default="symmetric", help="frame convention of the result")
    p.add_argument("--init", choices=("auto", "nominal", "fft"), default="auto",
                   help="starting point of the iterative solvers (ekf default: nominal; mle: fft)")
    p.add_argument("--lever-arm", choices=("auto", "on", "off"), default="auto",
                   help="estimate the accelerometer offset from the shaft (auto: when the plan separates it)")
    p.add_argument("--out", help="calibration file to write (default RUN/calibration.yaml, or "
                   "RUN/calibration-METHOD.yaml when the run already has one)")
    p.add_argument("--store", metavar="DB", help="also add the result to this results database (SQLite)")
    p.add_argument("--noise", type=_noise_pair, metavar="SIGMA_F,SIGMA_W",
                   help="ekf: white noise per sample, m/s^2 and rad/s (default: estimated from the stops)")


def _noise_pair(text: str) -> tuple[float, float]:
    try:
        sigma_f, sigma_w = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected SIGMA_F,SIGMA_W (accelerometer m/s^2, gyro rad/s per sample), got {text!r}") from None
    if not (sigma_f > 0 and sigma_w > 0):
        raise argparse.ArgumentTypeError(f"noise must be positive, got {text!r}")
    return sigma_f, sigma_w


def run(args: argparse.Namespace) -> int:
    from benchctl.calib.fft import NotObservable

    try:
        recording = read_recording(args.run)
    except (RecordingError, OSError) as exc:
        print(f"benchctl solve: {exc}", file=sys.stderr)
        return 2
    lever = {"auto": "auto", "on": True, "off": False}[args.lever_arm]
    try:
        if args.noise and args.method != "ekf":
            print(f"benchctl solve: --noise applies to --method ekf only (got {args.method})", file=sys.stderr)
            return 2
        cal = solve_recording(recording, args.method, args.gauge, args.init, lever, noise=args.noise)
    except (NotObservable, SolveError, RuntimeError, ValueError) as exc:
        print(f"benchctl solve: {args.method}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.run) / "calibration.yaml"
    if not args.out and out.exists():
        # the run already has its result (the runner's, with the verdict in run.yaml): a re-solve goes beside
        # it under the runner's name for comparisons instead of replacing it
        out = out.with_name(f"calibration-{args.method}.yaml")
        print(f"benchctl solve: {args.run} already has calibration.yaml; writing {out.name} beside it "
              "(--out to choose)", file=sys.stderr)
    cal.write(out)
    report_path = out.with_name("report.html") if out.name == "calibration.yaml" else out.with_suffix(".html")
    truth_path = Path(args.run) / "sim-truth.yaml"
    truth = Calibration.read(truth_path) if truth_path.exists() else None
    report = write_report(report_path, cal, recording=recording, trace=trace_record(recording), truth=truth)
    print(f"IMU {cal.imu.get('serial', '?')}, run {args.run}")
    print(cal.summary())
    if truth is not None:  # a simulated run: how far the result is from the truth, in its own sigma
        from benchctl.calib.model import truth_comparison

        print(truth_comparison(cal, truth))
    print(f"wrote {out} and {report}")
    if args.store:
        from benchctl.store import ResultStore

        with ResultStore(args.store) as store:
            print(f"stored as result {store.add(cal, run_dir=str(args.run))} in {args.store}")
    return 0


def trace_record(recording) -> dict:
    """The traceability fields of a recording's metadata, flattened for a report."""
    meta = recording.meta
    out = {"run": str(recording.path), "created": meta.get("created")}
    for key in ("imu", "station", "procedure", "operator", "software"):
        value = meta.get(key)
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        elif value is not None:
            out[key] = value
    return out

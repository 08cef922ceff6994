"""``benchctl solve``: a recording into a ``benchctl-calibration/1`` file with a readable summary."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchctl.calib.model import GAUGES, Calibration
from benchctl.recording import RecordingError, read_recording
from benchctl.report import earlier_results, write_report
from benchctl.solve import METHODS, SolveError, solve_recording, trace_record


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run directory (benchctl-recording/1, or a several-DUT run: each RUN/<serial>/ is "
                               "solved)")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="solver (default: auto = FFT, then maximum likelihood from it, on a turntable recording; "
                   "multipos, the multi-position solver, on any other: poses and rotations, a vertical shaft, "
                   "short spins)")
    p.add_argument("--gauge", choices=GAUGES, default="symmetric", help="frame convention of the result")
    p.add_argument("--init", choices=("auto", "nominal", "fft"), default="auto",
                   help="starting point of the iterative solvers (ekf default: nominal; mle: fft)")
    p.add_argument("--lever-arm", choices=("auto", "on", "off"), default="auto",
                   help="estimate the accelerometer offset from the shaft (auto: when the plan separates it)")
    p.add_argument("--out", help="calibration file to write (default RUN/calibration.yaml, or "
                   "RUN/calibration-METHOD.yaml when the run already has one)")
    p.add_argument("--store", metavar="DB", help="also add the result to this results database (SQLite file or "
                   "postgresql:// URL)")
    p.add_argument("--g-sensitivity", choices=("auto", "on", "off"), default="auto",
                   help="estimate the gyros' g-sensitivity G (auto: when a likelihood-ratio test finds it; mle/auto)")
    p.add_argument("--drift", choices=("auto", "on", "off"), default="auto",
                   help="model the biases' random walk (auto: when the stops' drift test finds it; mle/auto)")
    p.add_argument("--temperature", choices=("auto", "on", "off"), default="auto",
                   help="estimate bias temperature coefficients (auto: when the run spans 2 K or more; mle/auto)")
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
    from benchctl.run_layout import dut_dirs, is_multi_run

    if not is_multi_run(args.run):
        return _solve_one(args, Path(args.run))
    if args.out:
        print(f"benchctl solve: {args.run} holds several DUTs; --out names one file (each DUT's result goes into "
              "its own directory)", file=sys.stderr)
        return 2
    try:
        duts = dut_dirs(args.run)
    except RecordingError as exc:
        print(f"benchctl solve: {exc}", file=sys.stderr)
        return 2
    if not duts:
        print(f"benchctl solve: {args.run}: no DUT has a recording yet", file=sys.stderr)
        return 2
    codes = []
    for position, path in duts:
        print(f"== {position}: {path}")
        codes.append(_solve_one(args, path))
    return max(codes)


def _solve_one(args: argparse.Namespace, run_dir: Path) -> int:
    from benchctl.calib.fft import NotObservable

    try:
        recording = read_recording(run_dir)
    except (RecordingError, OSError) as exc:
        print(f"benchctl solve: {exc}", file=sys.stderr)
        return 2
    lever = {"auto": "auto", "on": True, "off": False}[args.lever_arm]
    try:
        if args.noise and args.method != "ekf":
            print(f"benchctl solve: --noise applies to --method ekf only (got {args.method})", file=sys.stderr)
            return 2
        history = None
        if args.method == "ekf":  # the report plots the EKF's estimates over time
            from benchctl.calib.ekf import EstimateHistory

            history = EstimateHistory()
        cal = solve_recording(recording, args.method, args.gauge, args.init, lever, noise=args.noise,
                              g_sensitivity=args.g_sensitivity, drift=args.drift, temperature=args.temperature,
                              warn=lambda line: print(f"benchctl solve: warning: {line}", file=sys.stderr),
                              history=history)
    except (NotObservable, SolveError, RuntimeError, ValueError) as exc:
        print(f"benchctl solve: {args.method}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else run_dir / "calibration.yaml"
    if not args.out and out.exists():
        # the run already has its result (the runner's, with the verdict in run.yaml): a re-solve goes beside
        # it under the runner's name for comparisons instead of replacing it
        out = out.with_name(f"calibration-{args.method}.yaml")
        print(f"benchctl solve: {run_dir} already has calibration.yaml; writing {out.name} beside it "
              "(--out to choose)", file=sys.stderr)
    cal.write(out)
    report_path = out.with_name("report.html") if out.name == "calibration.yaml" else out.with_suffix(".html")
    truth_path = run_dir / "sim-truth.yaml"
    truth = Calibration.read(truth_path) if truth_path.exists() else None
    from benchctl.procedure import ProcedureError, load_procedure

    limits = None
    proc_file = (recording.meta.get("procedure") or {}).get("file")
    if proc_file:  # the run's own acceptance limits, for the limits figure
        try:
            limits = load_procedure(proc_file).limits
        except (ProcedureError, OSError):
            pass
    report = write_report(report_path, cal, recording=recording, trace=trace_record(recording), truth=truth,
                          limits=limits, ekf_history=history, earlier=earlier_results(args.store, cal))
    print(f"IMU {cal.imu.get('serial', '?')}, run {run_dir}")
    if cal.extra.get("pipeline"):
        print(f"solved with {cal.extra['pipeline']}")
    print(cal.summary())
    if cal.method == "multipos":
        _print_multipos(cal, recording)
    if truth is not None:  # a simulated run: how far the result is from the truth, in its own sigma
        from benchctl.calib.model import truth_comparison

        print(truth_comparison(cal, truth))
    print(f"wrote {out} and {report}")
    if args.store:
        from benchctl.errors import BenchctlError
        from benchctl.store import ResultStore, describe

        try:
            with ResultStore(args.store) as store:
                print(f"stored as result {store.add(cal, run_dir=str(run_dir))} in {describe(args.store)}")
        except BenchctlError as exc:
            print(f"benchctl solve: {exc}", file=sys.stderr)
            return exc.exit_code
    return 0


def _print_multipos(cal, recording) -> None:
    """What the multi-position solver decided (frame, gyros, motions left out) and the consistency
    scores on the recording's own poses and motions."""
    from benchctl.calib.consistency import consistency_scores, format_scores

    if not cal.extra.get("gyroscope_calibrated", True):
        print("ACCELEROMETER ONLY: the motions of this recording do not determine the gyros; the gyroscope "
              "section of the file is the identity and is not a calibration")
    for note in cal.extra.get("notes", []):
        print(f"note: {note}")
    print(format_scores(consistency_scores(recording, cal)))

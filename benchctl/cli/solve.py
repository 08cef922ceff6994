"""``benchctl solve``: a recording into a ``benchctl-calibration/1`` file with a readable summary."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchctl.calib.model import GAUGES, Calibration
from benchctl.recording import read_recording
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
                   help="estimate the gyros' g-sensitivity G (auto: when a likelihood-ratio test finds it; fft, ekf, "
                   "mle, auto)")
    p.add_argument("--drift", choices=("auto", "on", "off"), default="auto",
                   help="model the biases' random walk (auto: when the stops' drift test finds it; fft, ekf, mle, "
                   "auto)")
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
    if not (0 < sigma_f <= 1 and 0 < sigma_w <= 1):
        raise argparse.ArgumentTypeError(f"expected two noise levels > 0 and <= 1 (m/s^2, rad/s per sample), "
                                         f"got {text!r}")
    return sigma_f, sigma_w


def _read_truth(path: Path):
    """The simulator's truth beside a simulated run, or None (an unreadable one is said, not fatal: the result
    does not depend on it)."""
    if not path.exists():
        return None
    try:
        return Calibration.read(path)
    except (ValueError, OSError) as exc:
        print(f"benchctl solve: note: {path} not compared ({exc})", file=sys.stderr)
        return None


def run(args: argparse.Namespace) -> int:
    from benchctl.run_layout import dut_dirs, is_multi_run

    from benchctl.errors import InputError, exit_code_of

    if not is_multi_run(args.run):
        return _solve_one(args, Path(args.run))
    if args.out:
        raise InputError(f"{args.run} holds several DUTs; --out names one file (each DUT's result goes into its own "
                         "directory)")
    duts = dut_dirs(args.run)
    if not duts:
        raise InputError(f"{args.run}: no DUT has a recording yet")
    codes = []
    for position, path in duts:
        print(f"== {position}: {path}")
        try:
            codes.append(_solve_one(args, path))
        except Exception as exc:  # noqa: BLE001 - one DUT's failure is said; the others are still solved
            code, message = exit_code_of(exc)
            print(f"benchctl solve: {position}: {message}", file=sys.stderr)
            codes.append(code)
    return max(codes)


def _solve_one(args: argparse.Namespace, run_dir: Path) -> int:
    from benchctl.calib.fft import NotObservable
    from benchctl.errors import InputError

    recording = read_recording(run_dir)
    if args.noise and args.method != "ekf":
        raise InputError(f"--noise applies to --method ekf only (got {args.method})")
    lever = {"auto": "auto", "on": True, "off": False}[args.lever_arm]
    try:
        history = None
        if args.method == "ekf":  # the report plots the EKF's estimates over time
            from benchctl.calib.ekf import EstimateHistory
            from benchctl.calib.ekf_warmup import cache_is_warm

            history = EstimateHistory()
            if not cache_is_warm():
                print("benchctl solve: compiling the EKF's kernel once (about 20 s; "
                      "'python -m benchctl.calib.ekf_warmup' does it ahead)", file=sys.stderr)
        cal = solve_recording(recording, args.method, args.gauge, args.init, lever, noise=args.noise,
                              g_sensitivity=args.g_sensitivity, drift=args.drift, temperature=args.temperature,
                              warn=lambda line: print(f"benchctl solve: warning: {line}", file=sys.stderr),
                              history=history)
    except (NotObservable, SolveError, RuntimeError, ValueError, ArithmeticError) as exc:
        # a recording the solver cannot calibrate: said with the method, never a result that is not one
        raise InputError(f"{args.method}: {exc}") from exc
    out = Path(args.out) if args.out else run_dir / "calibration.yaml"
    if not args.out and out.exists():
        # the run already has its result (the runner's, with the verdict in run.yaml): a re-solve goes beside
        # it under the runner's name for comparisons instead of replacing it
        out = out.with_name(f"calibration-{args.method}.yaml")
        print(f"benchctl solve: {run_dir} already has calibration.yaml; writing {out.name} beside it "
              "(--out to choose)", file=sys.stderr)
    cal.write(out)
    report_path = out.with_name("report.html") if out.name == "calibration.yaml" else out.with_suffix(".html")
    truth = _read_truth(run_dir / "sim-truth.yaml")
    from benchctl.procedure import ProcedureError, load_procedure

    limits = None
    procedure_meta = recording.meta.get("procedure")
    proc_file = procedure_meta.get("file") if isinstance(procedure_meta, dict) else None
    if isinstance(proc_file, str) and proc_file:  # the run's own acceptance limits, for the limits figure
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

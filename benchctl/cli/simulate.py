"""``benchctl simulate``: a procedure through the truth model into a recording, with the truth beside it."""

from __future__ import annotations

import argparse
from pathlib import Path

from benchctl.cli.common import number
from benchctl.errors import InputError
from benchctl.plan_check import refusal, station_plan_problems
from benchctl.procedure import load_procedure
from benchctl.recording import write_recording
from benchctl.simulate import simulate_procedure
from benchctl.station import simulated_station_config
from sim import physics


MAX_SIMULATED_SAMPLES = 20_000_000  # samples held in memory at once (about 1.6 GB with every column)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("procedure", nargs="?", help="procedure file (YAML); or --plan")
    p.add_argument("--plan", choices=("multipos", "ferraris", "vertical-table"),
                   help="simulate a plan without a horizontal turntable instead of a procedure: multipos (a rest, then "
                   "--poses static poses reached by hand-like rotations), ferraris (six poses, three 360 deg "
                   "rotations about the vertical, sectioned as imucal does), vertical-table (stops and 1.25-turn "
                   "spins about the vertical, with the table's angle feedback)")
    p.add_argument("--poses", type=number("--poses", low=2, high=10_000, integer=True), default=30,
                   help="--plan multipos: number of poses")
    p.add_argument("--units", choices=("si", "counts"), default="si",
                   help="--plan: raw outputs in SI or in integer-like counts about an offset")
    p.add_argument("--seed", type=number("--seed", low=0, high=2**32 - 1, integer=True), default=1,
                   help="random seed (truth, fixture errors, noise)")
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--truth", help="where to write the truth (calibration file; default RUN/sim-truth.yaml)")
    p.add_argument("--grade", choices=sorted(physics.SensorErrors.GRADES), default="mems",
                   help="spread of the true sensor errors")
    p.add_argument("--earth-rate", action="store_true", help="the truth contains the Earth rate, and the "
                   "recording's site says so (solvers model it)")
    p.add_argument("--tilt-deg", type=number("--tilt-deg", low=-90, high=90, unit="deg"), default=0.0,
                   help="shaft elevation above horizontal, deg")
    p.add_argument("--lever-arm", type=number("--lever-arm", low=0, high=1, unit="m"), default=0.0, metavar="M",
                   help="accelerometer offset from the shaft axis, m (random direction)")
    p.add_argument("--wobble", type=number("--wobble", low=0, high=0.5, unit="rad"), default=0.0, metavar="RAD",
                   help="table angle non-uniformity, rad (theta = phi + A sin(phi + psi))")
    p.add_argument("--sigma-f", type=number("--sigma-f", low=0, high=1, unit="m/s^2"), default=1e-3,
                   help="accelerometer white noise per sample, m/s^2")
    p.add_argument("--sigma-w", type=number("--sigma-w", low=0, high=0.1, unit="rad/s"), default=1e-3,
                   help="gyro white noise per sample, rad/s")
    p.add_argument("--fixture-deg", type=number("--fixture-deg", low=0, high=45, unit="deg"), default=2.0,
                   help="1-sigma fixture error per axis, deg")
    p.add_argument("--g-sensitivity", type=number("--g-sensitivity", low=0, high=0.01, unit="(rad/s)/(m/s^2)"),
                   default=0.0, metavar="X",
                   help="gyro g-sensitivity G, entries ~ N(0, X) (rad/s)/(m/s^2) (0.1 deg/s/g is about 1.8e-4)")
    p.add_argument("--bias-rw", type=_pair("--bias-rw", high=0.1), default=(0.0, 0.0), metavar="F[,W]",
                   help="bias random walk of the accelerometers (m/s^2/sqrt(s)) and gyros (rad/s/sqrt(s)); one "
                   "number for both")
    p.add_argument("--self-heating", type=number("--self-heating", low=0, high=100, unit="K"), default=0.0,
                   metavar="K", help="the IMU warms by K kelvin from power-on (time constant 300 s); its biases "
                   "follow with random temperature coefficients")
    p.add_argument("--temp-coeff", type=_pair("--temp-coeff", high=0.1), default=None, metavar="F,W",
                   help="1-sigma of the bias temperature coefficients, m/s^2/K and rad/s/K (default by grade)")
    p.add_argument("--accel-range", type=number("--accel-range", low=1, high=10_000, unit="m/s^2"), default=None,
                   metavar="M_S2", help="accelerometer measurement range, m/s^2 (outputs saturate, status bits 8-10 "
                   "set)")
    p.add_argument("--gyro-range", type=number("--gyro-range", low=0.1, high=1000, unit="rad/s"), default=None,
                   metavar="RAD_S", help="gyro measurement range, rad/s (outputs saturate, status bits 11-13 set)")


def _pair(name: str, high: float):
    """argparse type of ``F`` or ``F,W``: one or two finite numbers in [0, high] (one number serves both)."""
    one = number(name, low=0, high=high)

    def parse(text: str) -> tuple[float, float]:
        parts = text.split(",")
        if len(parts) not in (1, 2):
            raise argparse.ArgumentTypeError(f"{name}: expected F or F,W (numbers >= 0 and <= {high:g}), "
                                             f"got {text!r}")
        values = [one(x) for x in parts]
        return (values[0], values[-1])

    parse.__name__ = name
    return parse


def run(args: argparse.Namespace) -> int:
    if (args.plan is None) == (args.procedure is None):
        raise InputError("give a procedure file or --plan (one of them)")
    if args.plan:
        return _run_plan(args)
    procedure = load_procedure(args.procedure)  # errors: one line and their exit code from benchctl.cli.main
    problems = station_plan_problems(procedure, simulated_station_config())
    if problems:  # what the simulated station could not run is not simulated either
        raise InputError(refusal(problems))
    n = procedure.bench_time_s() * procedure.sample_rate_hz
    if not n <= MAX_SIMULATED_SAMPLES:
        raise InputError(f"{args.procedure}: the simulation would hold {n:.3g} samples at once (at most "
                         f"{MAX_SIMULATED_SAMPLES:.3g}); expected a shorter plan or a lower sample rate")
    recording, truth = simulate_procedure(
        procedure, seed=args.seed, grade=args.grade, earth_rate=args.earth_rate, tilt_deg=args.tilt_deg,
        lever_arm_m=args.lever_arm, wobble_rad=args.wobble, sigma_f=args.sigma_f, sigma_w=args.sigma_w,
        fixture_deg=args.fixture_deg, g_sensitivity=args.g_sensitivity, bias_rw=args.bias_rw,
        self_heating_k=args.self_heating, temp_coeff=args.temp_coeff, accel_range=args.accel_range,
        gyro_range=args.gyro_range)
    out = Path(args.out)
    write_recording(out, recording.meta, recording.t, recording.accel, recording.gyro, recording.segments,
                    extra=recording.extra)
    truth_path = Path(args.truth) if args.truth else out / "sim-truth.yaml"
    truth.source["run"] = str(out)
    truth.write(truth_path)
    n_spin = sum(s.kind == "spin" for s in recording.segments)
    print(f"wrote {out}: {len(recording.t)} samples at {recording.sample_rate_hz:g} Hz, "
          f"{len(recording.segments)} segments ({n_spin} spins), {len(procedure.mountings)} mountings")
    print(f"truth: {truth_path}")
    return 0


def _run_plan(args: argparse.Namespace) -> int:
    """--plan: a plan of sim/multipos.py into a recording (table.csv too when the plan has a table)."""
    from benchctl.recording import RecordingWriter
    from benchctl.simulate_plans import simulate_plan

    recording, truth = simulate_plan(args.plan, seed=args.seed, grade=args.grade, sigma_f=args.sigma_f,
                                     sigma_w=args.sigma_w, earth_rate=args.earth_rate, n_poses=args.poses,
                                     units=args.units)
    out = Path(args.out)
    with RecordingWriter(out, recording.meta) as writer:
        writer.append_imu(recording.t, recording.accel, recording.gyro)
        if recording.table is not None:
            writer.append_table(recording.table[:, 0], recording.table[:, 1], recording.table[:, 2])
        for seg in recording.segments:
            writer.add_segment(seg)
    truth_path = Path(args.truth) if args.truth else out / "sim-truth.yaml"
    truth.source["run"] = str(out)
    truth.write(truth_path)
    kinds = ", ".join(f"{sum(s.kind == k for s in recording.segments)} {k}s" for k in
                      sorted({s.kind for s in recording.segments}))
    print(f"wrote {out}: {len(recording.t)} samples at {recording.sample_rate_hz:g} Hz, {kinds} ({args.plan} plan)")
    print(f"truth: {truth_path}")
    return 0

"""``benchctl simulate``: a procedure through the truth model into a recording, with the truth beside it."""

from __future__ import annotations

import argparse
from pathlib import Path

from benchctl.cli.common import number
from benchctl.errors import InputError
from benchctl.plan_check import refusal, station_plan_problems
from benchctl.procedure import load_procedure
from benchctl.station import simulated_station_config
from benchctl.recording import write_recording
from benchctl.simulate import simulate_procedure
from sim import physics


MAX_SIMULATED_SAMPLES = 20_000_000  # samples held in memory at once (about 1.6 GB with every column)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("procedure", help="procedure file (YAML)")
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


def run(args: argparse.Namespace) -> int:
    procedure = load_procedure(args.procedure)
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
        fixture_deg=args.fixture_deg)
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

"""``benchctl crlb (PROCEDURE | RUN)``: the Cramer-Rao lower bound of J1-J3 for a plan or a recording.

Exit status: 0 when every calibration parameter is observable, 2 when the plan cannot calibrate (the
unobservable parameters are named) or the input is unreadable, or when the bound would need more memory than
it may take (:func:`benchctl.plan_check.bound_work_problems`, checked before anything is allocated).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from benchctl.cli.common import number

MAX_HARMONICS = 16  # the solver fits at most 4 (calib/mle.py); each adds 2 parameters per spin

UNITS = {"accelerometer": ("1", "rad", "m/s^2"), "gyroscope": ("1", "rad", "rad/s")}
MEANING = {"J1": "scale factors", "J2": "misalignments", "J3": "biases"}


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="PROCEDURE|RUN", help="procedure file (YAML) or run directory")
    p.add_argument("--sigma-f", type=number("--sigma-f", low=0, low_open=True, high=1, unit="m/s^2"), default=None,
                   metavar="S",
                   help="accelerometer white noise per sample, m/s^2 (procedure default 1e-3; run: from the data)")
    p.add_argument("--sigma-w", type=number("--sigma-w", low=0, low_open=True, high=1, unit="rad/s"), default=None,
                   metavar="S",
                   help="gyro white noise per sample, rad/s (procedure default 1e-3; run: from the data)")
    p.add_argument("--lever-arm", action="store_true", help="bound of the model that also estimates the lever arm")
    p.add_argument("--harmonics", type=number("--harmonics", low=0, high=MAX_HARMONICS, integer=True), default=0,
                   metavar="H", help=f"bound of the model with H rate harmonics per spin (default 0: uniform rate; "
                                     f"at most {MAX_HARMONICS})")
    p.add_argument("--json", action="store_true", help="print the J's (and diagnostics) as JSON")


def run(args: argparse.Namespace) -> int:
    from benchctl.calib.crlb import crlb_for_procedure, crlb_for_recording

    from benchctl.errors import InputError

    source = Path(args.source)
    if source.is_dir() or source.name == "run.yaml":
        from benchctl.recording import read_recording

        from benchctl.solve import turntable_misfit

        recording = read_recording(source)
        misfit = turntable_misfit(recording)
        if misfit:  # poses and motions: the bound of the multi-position model at its estimate
            from benchctl.calib.multipos_crlb import bound

            sigma = None if args.sigma_f is None and args.sigma_w is None else (
                args.sigma_f or float("nan"), args.sigma_w or float("nan"))
            result = bound(recording, sigma=_fill_sigma(recording, sigma))
            what = f"run {source} (multi-position model: {misfit})"
        else:
            result = crlb_for_recording(recording, sigma_f=args.sigma_f, sigma_w=args.sigma_w,
                                        lever_arm=args.lever_arm, harmonics=args.harmonics)
            what = f"run {source}"
    else:
        from benchctl.plan_check import bound_work_problems
        from benchctl.procedure import load_procedure

        from benchctl.calib.multipos_crlb import bound_for_procedure, procedure_misfit

        procedure = load_procedure(source)
        work = bound_work_problems(procedure)
        if work:
            raise InputError(str(work[0]))
        sigma = (1e-3 if args.sigma_f is None else args.sigma_f, 1e-3 if args.sigma_w is None else args.sigma_w)
        misfit = procedure_misfit(procedure)
        if misfit:  # what auto solves its recording with (a vertical shaft, short spins): multipos's bound
            result = bound_for_procedure(procedure, sigma_f=sigma[0], sigma_w=sigma[1])
            what = f"procedure {procedure.name} ({source}; multi-position model: {misfit})"
        else:
            result = crlb_for_procedure(procedure, sigma_f=sigma[0], sigma_w=sigma[1], lever_arm=args.lever_arm,
                                        harmonics=args.harmonics)
            what = f"procedure {procedure.name} ({source})"
    if args.json:
        print(json.dumps(result.to_dict(), indent=2))
    else:
        print(render(result, what))
    if not result.ok:
        raise InputError(f"{source}: the plan cannot calibrate: {len(result.problems)} problem(s), listed above")
    return 0


def _fill_sigma(recording, sigma):
    """(sigma_f, sigma_w) with a missing one from the poses' scatter; None when neither is given."""
    if sigma is None:
        return None
    import numpy as np

    from benchctl.calib.experiment import as_experiment, poses_and_motions
    from benchctl.calib.multipos import _pose_noise

    exp = as_experiment(recording)
    sf, sw = _pose_noise(exp, poses_and_motions(exp)[0])
    return (sf if np.isnan(sigma[0]) else sigma[0], sw if np.isnan(sigma[1]) else sigma[1])


def render(result, what: str) -> str:
    """The bound as a technician reads it: one line per J with its unit, then the problems."""
    lines = [f"Cramer-Rao lower bound for {what}",
             f"noise per sample: accelerometer {_fmt_vec(result.sigma_f)} m/s^2, gyro {_fmt_vec(result.sigma_w)} "
             f"rad/s; {result.n_samples} samples; model: "
             f"{'lever arm, ' if result.lever_arm else ''}{result.harmonics} rate harmonic(s) per spin",
             f"Fisher information: rank {result.rank} of {result.n_params}, condition {result.condition:.3g}"]
    for triad in ("accelerometer", "gyroscope"):
        for (j, value), unit in zip(result.J[triad].items(), UNITS[triad]):
            shown = "unobservable" if not math.isfinite(value) else f"{value:.3g} {unit}".rstrip(" 1")
            lines.append(f"  {triad:13s} {j} {MEANING[j]:13s} >= {shown}")
    if result.problems:
        lines.append("problems:")
        lines += [f"  - {p}" for p in result.problems]
    else:
        lines.append("every calibration parameter is observable")
    return "\n".join(lines)


def _fmt_vec(v) -> str:
    import numpy as np

    v = np.atleast_1d(v)
    return f"{v[0]:.3g}" if np.allclose(v, v[0], rtol=1e-3) else "[" + ", ".join(f"{x:.3g}" for x in v) + "]"

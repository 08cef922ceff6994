"""What every command shares: argument types, and the one place where an error becomes a message and an exit
code (the codes and error classes: :mod:`benchctl.errors`).

Exit codes mean one thing each: 0 pass (or marginal, or a command that did its job), 1 the DUT failed its
limits, 2 aborted or bad input (a file, a number, an option), 3 the bench's own fault (disk full, database,
a driver). :func:`benchctl.errors.exit_code_of` decides which an exception is; :func:`benchctl.cli.main`
prints it as one line. A traceback reaches the user only with ``BENCHCTL_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import math
import os

from benchctl.errors import exit_code_of  # noqa: F401  the mapping main() applies, re-exported for commands

def debug() -> bool:
    return os.environ.get("BENCHCTL_DEBUG", "") not in ("", "0")


# ============================================================================================== argument types
def number(name: str, *, low: float | None = None, high: float | None = None, low_open: bool = False,
           integer: bool = False, unit: str = ""):
    """argparse type of a finite number in [low, high] (``low_open``: low excluded); nan, inf, 1e999 and values
    out of range are refused naming the option, the range and the unit."""
    def bound_text() -> str:
        u = f" {unit}" if unit else ""
        if low is not None and high is not None:
            return f"{'>' if low_open else '>='} {low:g}{u} and <= {high:g}{u}"
        if low is not None:
            return f"{'>' if low_open else '>='} {low:g}{u}"
        if high is not None:
            return f"<= {high:g}{u}"
        return "finite"

    kind = "a whole number" if integer else "a number"

    def parse(text: str):
        try:
            value = int(text, 10) if integer else float(text)
        except (ValueError, OverflowError):
            value = None
        ok = value is not None and (integer or math.isfinite(value))
        if ok and low is not None:
            ok = value > low if low_open else value >= low
        if ok and high is not None:
            ok = value <= high
        if not ok:
            raise argparse.ArgumentTypeError(f"{name}: expected {kind} {bound_text()}, got {text!r}")
        return value

    parse.__name__ = name  # argparse names the type in some messages
    parse.bounds = (low, high, low_open, integer)  # for the property tests: what it promises to return
    return parse


def bus_option(text: str) -> tuple[str, object]:
    """argparse type of ``--bus-opt KEY=VALUE`` (python-can bus options): numbers and true/false converted."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--bus-opt expects KEY=VALUE, got {text!r}")
    for convert in (int, float):
        try:
            converted = convert(value)
        except (ValueError, OverflowError):
            continue
        if isinstance(converted, float) and not math.isfinite(converted):
            raise argparse.ArgumentTypeError(f"--bus-opt {key}: expected a finite number, got {value!r}")
        return key, converted
    return key, {"true": True, "false": False}.get(value.lower(), value)


def add_detector_options(p: argparse.ArgumentParser) -> None:
    """The static-interval detector's options (benchctl/segmentation.py), for ``segment`` and ``import``."""
    g = p.add_argument_group("static-interval detector (segments for data without them)")
    g.add_argument("--rest", type=number("--rest", low=0, low_open=True, high=86400, unit="s"), metavar="S",
                   help="length of the initial rest, s (default: found from the first window; the thresholds come "
                        "from its noise)")
    g.add_argument("--threshold", type=number("--threshold", low=0, low_open=True, high=1e6), metavar="K",
                   help="static when the windowed noise power is below K x the rest's (default 5)")
    g.add_argument("--sweep", action="store_true", help="choose K by Tedaldi's sweep (K = 2..10, smallest "
                   "accelerometer fit residual)")
    g.add_argument("--window", type=number("--window", low=0, low_open=True, high=3600, unit="s"), metavar="S",
                   help="window of the moving statistics, s (default 1)")
    g.add_argument("--min-pose", type=number("--min-pose", low=0, low_open=True, high=86400, unit="s"), metavar="S",
                   help="shortest pose kept, s (default 1)")


def detector_options(args: argparse.Namespace):
    from benchctl.importers import DetectOptions

    return DetectOptions(rest_s=args.rest, window_s=args.window, threshold=args.threshold,
                         min_pose_s=args.min_pose, sweep=args.sweep)


def driver_option(text: str) -> tuple[str, object]:
    """argparse type of ``--opt KEY=VALUE`` (a driver's constructor argument): the value read as YAML, so
    ``rates=[50,100]``, ``time_wrap=4294967296`` and ``prefix=$IMU,`` all mean what they say."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"--opt expects KEY=VALUE with KEY a driver option name, got {text!r}")
    try:
        parsed = yaml.safe_load(value) if value.strip() else ""
    except yaml.YAMLError:
        parsed = value
    return key, value if isinstance(parsed, (dict, type(None))) and value else parsed

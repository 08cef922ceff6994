"""What every command shares: argument types (exit codes and error classes: :mod:`benchctl.errors`)."""

from __future__ import annotations

import argparse


def bus_option(text: str) -> tuple[str, object]:
    """argparse type of ``--bus-opt KEY=VALUE`` (python-can bus options): numbers and true/false converted."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--bus-opt expects KEY=VALUE, got {text!r}")
    for convert in (int, float):
        try:
            return key, convert(value)
        except ValueError:
            pass
    return key, {"true": True, "false": False}.get(value.lower(), value)


def add_detector_options(p: argparse.ArgumentParser) -> None:
    """The static-interval detector's options (benchctl/segmentation.py), for ``segment`` and ``import``."""
    g = p.add_argument_group("static-interval detector (segments for data without them)")
    g.add_argument("--rest", type=float, metavar="S", help="length of the initial rest, s (default: found from the "
                   "first window; the thresholds come from its noise)")
    g.add_argument("--threshold", type=float, metavar="K", help="static when the windowed noise power is below K x "
                   "the rest's (default 5)")
    g.add_argument("--sweep", action="store_true", help="choose K by Tedaldi's sweep (K = 2..10, smallest "
                   "accelerometer fit residual)")
    g.add_argument("--window", type=float, metavar="S", help="window of the moving statistics, s (default 1)")
    g.add_argument("--min-pose", type=float, metavar="S", help="shortest pose kept, s (default 1)")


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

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

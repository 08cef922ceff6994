"""Command-line interface: one module per command in this package, the shared parsing in :mod:`.common`.

Each command module provides ``configure_parser(parser)`` and ``run(args) -> int`` (the exit code, one of
:mod:`benchctl.errors`' ``EXIT_*``). A command raises what goes wrong (``BenchctlError``, ``OSError``, a
module's located ``ValueError``...); :func:`main` alone turns it into one line on stderr and the exit code that
means it (:func:`benchctl.cli.common.exit_code_of`). Modules are imported only when their command runs (or for
``--help``), so ``benchctl imu`` does not pay for scipy.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from benchctl import __version__
from benchctl.errors import EXIT_ABORTED

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("benchctl.cli.run", "run a procedure on a station (simulated by default)"),
    "check": ("benchctl.cli.check", "validate a procedure file and print its plan and predicted accuracy"),
    "simulate": ("benchctl.cli.simulate", "simulate a procedure into a recording, with the truth beside it"),
    "solve": ("benchctl.cli.solve", "solve a recording into a calibration file"),
    "crlb": ("benchctl.cli.crlb", "Cramer-Rao lower bound of J1-J3 for a procedure or a recording"),
    "plan": ("benchctl.cli.plan", "the shortest procedure whose bound meets a calibration spec (plan spec)"),
    "imu": ("benchctl.cli.imu", "talk to an IMU by hand: info, record"),
    "table": ("benchctl.cli.table", "drive the turntable by hand: status, spin, stop"),
    "results": ("benchctl.cli.results", "the results database: list, show, history, export, chart, selfcheck, sync"),
    "serve": ("benchctl.cli.serve", "the operator's station in the browser, with its JSON API"),
    "import": ("benchctl.cli.import_data", "import another tool's IMU data (imucal, imu_tk, CSV, ROS bag) as a run"),
    "export": ("benchctl.cli.export", "a calibration in another tool's format: imucal, kalibr, C header, JSON"),
    "apply": ("benchctl.cli.apply", "calibrated samples: a calibration applied to a CSV of raw samples"),
    "segment": ("benchctl.cli.segment", "find the poses and rotations of a run without segments (static detector)"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every command listed and only ``only``'s options configured (its module imported):
    ``benchctl --help`` lists the commands from :data:`COMMANDS` and imports none of them."""
    parser = argparse.ArgumentParser(prog="benchctl", description="IMU calibration on a single-axis turntable.")
    parser.add_argument("--version", action="version", version=f"benchctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only == name:
            module = importlib.import_module(module_name)
            module.configure_parser(p)
            p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; every error that ends it becomes one line on stderr and its exit code
    (:func:`benchctl.cli.common.exit_code_of`)."""
    argv = sys.argv[1:] if argv is None else argv
    # Import only the module of the command being run (first word naming a command).
    only = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(only)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed the usage and what was wrong (or the help)
        return exc.code if isinstance(exc.code, int) else EXIT_ABORTED
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    try:
        return int(args._module.run(args) or 0)
    except SystemExit as exc:  # a command's own usage message (argparse exits 2 by itself, before this)
        if exc.code is None or isinstance(exc.code, int):
            raise
        print(exc.code, file=sys.stderr)
        return EXIT_ABORTED
    except BaseException as exc:  # noqa: BLE001 - the one place every command's errors end up
        from benchctl.cli.common import debug, exit_code_of

        code, message = exit_code_of(exc)
        if debug():
            traceback.print_exc()
        name = getattr(args._module, "error_prefix", lambda a: a.command)(args)
        print(f"benchctl {name}: {message}", file=sys.stderr)
        return code

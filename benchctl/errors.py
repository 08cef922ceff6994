"""Exit codes and the error classes that carry them, shared by the commands and the runner.

Exit codes (DESIGN.md section 8) mean one thing each, for line scripts: 0 pass or marginal, 1 the DUT failed
its limits, 2 aborted or bad input, 3 the bench's own fault (disk, database, driver).
"""

from __future__ import annotations

EXIT_PASS = 0
EXIT_FAIL = 1
EXIT_ABORTED = 2  # also: bad input (a file, a number, an option)
EXIT_BENCH_FAULT = 3


class BenchctlError(Exception):
    """An error a command reports in one line (no traceback); ``exit_code`` says which kind it is."""

    exit_code = EXIT_ABORTED


class InputError(BenchctlError, ValueError):
    """Bad input: the message names the file, line or field and what was expected."""


class BenchFault(BenchctlError):
    """The bench's own fault (disk full, database unreachable, a driver fault), not the DUT's verdict."""

    exit_code = EXIT_BENCH_FAULT


class RunAborted(BenchctlError):
    """The run cannot go on (operator abort, fault); the message says why."""

"""Exit codes and the error classes that carry them, shared by the commands and the runner.

Exit codes (DESIGN.md section 8) mean one thing each, for line scripts: 0 pass or marginal, 1 the DUT failed
its limits, 2 aborted or bad input, 3 the bench's own fault (disk, database, driver).
"""

from __future__ import annotations

import errno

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


# errno values that say the machine ran out of something or broke, not that the user named a wrong path
RESOURCE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS, errno.ENOMEM, errno.EMFILE, errno.ENFILE,
                   errno.EFBIG}


def is_resource_fault(exc: BaseException) -> bool:
    """An OSError from the machine's own resources (disk full, read-only disk, I/O error, out of memory)."""
    return isinstance(exc, OSError) and exc.errno in RESOURCE_ERRNOS


def describe_os_error(exc: OSError) -> str:
    """``disk full (No space left on device): runs/x/imu.csv`` rather than ``[Errno 28] ...``."""
    what = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only file system",
            errno.EIO: "I/O error", errno.EFBIG: "file too large"}.get(exc.errno, "")
    text = exc.strerror or str(exc)
    name = f": {exc.filename}" if getattr(exc, "filename", None) else ""
    return f"{what} ({text}){name}" if what else f"{text}{name}"


def exit_code_of(exc: BaseException) -> tuple[int, str]:
    """(exit code, one-line message) for an exception that ends a command."""
    import sqlite3

    from drivers.base import DriverError

    if isinstance(exc, BenchctlError):
        return exc.exit_code, str(exc)
    if isinstance(exc, OSError):
        code = EXIT_BENCH_FAULT if is_resource_fault(exc) else EXIT_ABORTED
        return code, describe_os_error(exc)
    if isinstance(exc, DriverError):
        return EXIT_BENCH_FAULT, f"{type(exc).__name__}: {exc}"
    if isinstance(exc, sqlite3.Error):
        return EXIT_BENCH_FAULT, f"results database: {type(exc).__name__}: {exc}"
    if isinstance(exc, MemoryError):
        return EXIT_BENCH_FAULT, "out of memory"
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_ABORTED, "interrupted (Ctrl-C)"
    if isinstance(exc, ValueError):  # the modules' located errors (procedure, station, recording, calibration)
        return EXIT_ABORTED, str(exc)
    return EXIT_BENCH_FAULT, (f"internal error: {type(exc).__name__}: {exc} (a bug in benchctl; "
                              "BENCHCTL_DEBUG=1 shows the traceback)")

"""The EKF's numba kernels compiled ahead of the first solve (issue 15 item 4).

numba compiles the filter's block recursion (``ekf._run_blocks`` and the two kernels it calls) on first use,
about 20 s of CPU, and keeps the machine code in its on-disk cache (``cache=True``: ``__pycache__`` beside
``ekf.py``, or ``NUMBA_CACHE_DIR``); every later process loads it in well under a second. A cache that travels
(built elsewhere, shipped in the wheel) would be refused here: numba keys its entries on the source file's
stamp and the host CPU's name and features. So the compile moves to a cheaper moment instead: ``benchctl run``
starts :func:`start_background` when its procedure solves with the EKF, and the compile runs in a niced child
process while the station records (minutes of bench time against ~20 s of compile); the runner waits for it
(:func:`wait`) just before its EKF solve, which then loads the cache. ``python -m benchctl.calib.ekf_warmup``
does the same by hand (e.g. after an install).

The warm-up solves a tiny simulated recording written to disk and read back like a real run, so the kernels
are specialised for exactly the array types a real solve passes them.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
from pathlib import Path

WAIT_S = 180.0  # longest wait for a background compile before the runner's EKF solve compiles on its own

_TINY_PROCEDURE = """\
format: benchctl-procedure/1
name: ekf-warmup
sample_rate: 100 Hz
site: {gravity: 9.81, latitude_deg: 55.7, shaft_azimuth_deg: 0.0, earth_rate: false}
defaults: {accel: 1 rad/s^2, settle: 1 s}
mountings:
%s
solve: {methods: [ekf], gauge: symmetric}
"""
_MOUNTING = """\
  - name: %s-along-shaft
    axis: +%s
    prompt: warm-up
    steps:
      - stop: {duration: 8 s}
      - spin: {rate: 2 rad/s, duration: 8 s}
      - stop: {duration: 8 s}
"""


def _kernel():
    """The filter's entry kernel; the two it calls are compiled (and cached) with it."""
    from benchctl.calib import ekf

    return ekf._run_blocks


def cache_is_warm() -> bool:
    """True when numba's cache holds a compiled kernel for the current source (numba's own index, which it
    checks against the source file's stamp); False when it does not, or cannot be asked."""
    try:
        return bool(_kernel()._cache._cache_file._load_index())
    except (AttributeError, ImportError, OSError):  # no numba, or its internals moved: assume cold
        return False


def warm() -> None:
    """Compile (or load) the kernels by solving a tiny simulated recording read back from disk."""
    from benchctl.calib.ekf import solve_ekf
    from benchctl.procedure import load_procedure
    from benchctl.recording import read_recording, write_recording
    from benchctl.simulate import simulate_procedure

    with tempfile.TemporaryDirectory(prefix="benchctl-ekf-warmup-") as tmp:
        path = Path(tmp) / "warmup.yaml"
        path.write_text(_TINY_PROCEDURE % "".join(_MOUNTING % (a, a) for a in "xyz"))
        rec, _ = simulate_procedure(load_procedure(path), seed=1)
        run = Path(tmp) / "run"
        write_recording(run, rec.meta, rec.t, rec.accel, rec.gyro, rec.segments, extra=rec.extra)
        try:
            solve_ekf(read_recording(run))
        except (ValueError, RuntimeError):  # a refused tiny solve has still compiled the kernels
            pass


def _in_tree_cache_looks_warm() -> bool:
    """A cheap look, without importing numba: the in-tree cache has an index of the kernel newer than ekf.py.
    (Only a hint for skipping the child; the child asks numba itself.)"""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return False
    source = Path(__file__).with_name("ekf.py")
    cache = source.parent / "__pycache__"
    try:
        stamp = source.stat().st_mtime
        return any(p.stat().st_mtime >= stamp for p in cache.glob("ekf._run_blocks-*.nbi"))
    except OSError:
        return False


def start_background() -> subprocess.Popen | None:
    """Start the warm-up in a niced child process unless numba is absent or its cache already looks warm."""
    if importlib.util.find_spec("numba") is None or _in_tree_cache_looks_warm():
        return None
    try:
        return subprocess.Popen([sys.executable, "-m", "benchctl.calib.ekf_warmup", "--if-cold"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                preexec_fn=lambda: os.nice(10), start_new_session=True)
    except OSError:
        return None


def wait(child: subprocess.Popen | None, timeout_s: float = WAIT_S) -> None:
    """Wait for a background warm-up to finish (then the caller's solve loads the cache); past the timeout
    it is stopped and the solve compiles on its own."""
    if child is None:
        return
    try:
        child.wait(timeout_s)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--if-cold" in argv and cache_is_warm():
        return 0
    warm()
    return 0 if cache_is_warm() else 1


if __name__ == "__main__":
    raise SystemExit(main())

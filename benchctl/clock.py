"""Clocks: the real one, and a virtual one that runs a simulated bench faster than real time.

Anything that waits (runner, emulators, drivers' supervision) takes a clock with ``now()`` (s) and
``sleep(seconds)``; ``sim`` and ``drivers`` use the same two methods by duck typing, so they need not import
``benchctl``.

The virtual clock is a *scaled* clock: virtual time advances ``speed`` times faster than wall time. That keeps
every thread (IMU emulator, drive emulator, runner) on one consistent time line without a central scheduler;
samples are still stamped on the IMU's own exact sample clock, so data are not affected by the scaling.
"""

from __future__ import annotations

import threading
import time

from drivers.base import WallClock


class RealClock(WallClock):
    """Wall-clock time (monotonic, s): the drivers' own clock."""


class VirtualClock:
    """Time that runs ``speed`` times faster than the wall clock, starting at ``start_s``."""

    def __init__(self, speed: float = 50.0, start_s: float = 0.0):
        if speed <= 0:
            raise ValueError(f"virtual clock speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._start_s = float(start_s)
        self._wall0 = time.monotonic()
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._start_s + (time.monotonic() - self._wall0) * self.speed

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self.speed)

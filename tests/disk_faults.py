"""A disk that fills up, for tests: ENOSPC on the writes to one file once a byte budget is spent.

``DiskFull(monkeypatch, "imu.csv", budget)`` wraps every file of that name (or a temporary file named after it,
``calibration.yaml.XXXX.tmp``) opened for writing in this process: writes go through until ``budget`` bytes in
all were written to such files, then the part that still fits is written and ``OSError(ENOSPC)`` raised, as a
full file system does, for every later write too until ``free()``.
"""

from __future__ import annotations

import builtins
import errno
import os
import threading
from pathlib import Path


class DiskFull:
    def __init__(self, monkeypatch, name: str, budget_bytes: int):
        self.name, self.budget = name, budget_bytes
        self.written = 0
        self.full = False
        self.hits = 0
        self._lock = threading.Lock()
        real_open, real_fdopen = builtins.open, os.fdopen

        def matches(path) -> bool:
            base = Path(path).name
            return base == name or base.startswith(name + ".")

        def fake_open(file, mode="r", *args, **kwargs):
            fh = real_open(file, mode, *args, **kwargs)
            if isinstance(file, (str, os.PathLike)) and any(c in mode for c in "wax+") and matches(file):
                return _FullFile(fh, self)
            return fh

        def fake_fdopen(fd, mode="r", *args, **kwargs):
            fh = real_fdopen(fd, mode, *args, **kwargs)
            if any(c in mode for c in "wax+") and matches(os.readlink(f"/proc/self/fd/{fd}")):
                return _FullFile(fh, self)
            return fh

        monkeypatch.setattr(builtins, "open", fake_open)
        monkeypatch.setattr(os, "fdopen", fake_fdopen)

    def free(self) -> None:
        """Space freed: writes go through again."""
        with self._lock:
            self.full, self.budget = False, float("inf")

    def _take(self, size: int) -> int:
        """How many of ``size`` bytes fit; marks the disk full when not all do."""
        with self._lock:
            room = 0 if self.full else max(0, int(min(self.budget - self.written, size)))
            self.written += room
            if room < size:
                self.full = True
                self.hits += 1
            return room


class _FullFile:
    def __init__(self, fh, disk: DiskFull):
        self._fh, self._disk = fh, disk

    def write(self, data):
        room = self._disk._take(len(data))
        if room:
            self._fh.write(data[:room])
        if room < len(data):
            try:
                self._fh.flush()  # what fitted reaches the file, as on a real disk
            except OSError:
                pass
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), getattr(self._fh, "name", None))
        return len(data)

    def __getattr__(self, attr):
        return getattr(self._fh, attr)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()

    def __iter__(self):
        return iter(self._fh)

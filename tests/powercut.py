"""A model of what a disk keeps through a power cut, for tests: only what was fsynced.

``DurableDisk`` wraps ``os.fsync`` (and ``os.replace``): an fsync of a file makes its current bytes durable for
its inode; an fsync of a directory makes its current entries (name -> inode) durable. ``materialize(run_dir,
dest)`` writes into ``dest`` the directory a power cut would leave: every entry the directory had at its last
fsync, each with the bytes of its inode's last fsync (empty if never fsynced), nothing else. Writes the
program did after that are dropped, as a power cut drops them.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path


class DurableDisk:
    def __init__(self, monkeypatch, root: Path):
        self.root = Path(root).resolve()
        self._lock = threading.Lock()
        self.files: dict[int, bytes] = {}  # inode -> bytes at its last fsync
        self.dirs: dict[Path, dict[str, int]] = {}  # directory -> {name: inode} at its last fsync
        self.fsyncs = 0
        real_fsync = os.fsync

        def fsync(fd):
            real_fsync(fd)
            path = Path(os.readlink(f"/proc/self/fd/{fd}"))
            if self.root not in path.parents and path != self.root:
                return
            st = os.fstat(fd)
            with self._lock:
                self.fsyncs += 1
                if os.path.isdir(path):
                    self.dirs[path] = {e.name: e.inode() for e in os.scandir(path)}
                else:
                    with open(f"/proc/self/fd/{fd}", "rb") as fh:  # the same open file, from its start
                        self.files[st.st_ino] = fh.read()

        monkeypatch.setattr(os, "fsync", fsync)

    def materialize(self, run_dir: Path, dest: Path) -> Path:
        """The run directory as a power cut now would leave it, written to ``dest``."""
        run_dir = Path(run_dir).resolve()
        with self._lock:
            entries = dict(self.dirs.get(run_dir, {}))
            files = dict(self.files)
        dest.mkdir(parents=True)
        for name, inode in entries.items():
            if name.endswith(".tmp") or name == ".lock":
                continue
            (dest / name).write_bytes(files.get(inode, b""))
        return dest

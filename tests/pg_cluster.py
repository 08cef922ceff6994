"""A throwaway PostgreSQL cluster for tests: initdb in a temporary directory, the server listening on a Unix socket
in that directory only (no TCP port: tests running at the same time never collide), stopped and removed after.

Debian's ``postgresql`` package puts the binaries in ``/usr/lib/postgresql/<major>/bin``; ``.ci/run`` installs it.
The server refuses to run as root, so as root it runs as the ``postgres`` user the package creates.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
from pathlib import Path


def pg_bindir() -> Path | None:
    """The newest installed PostgreSQL's bin directory, or None."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


class PgCluster:
    PORT = 5432  # only names the socket file (.s.PGSQL.5432) in our own directory; no TCP listener

    def __init__(self, bindir: Path):
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="benchctl-pg-"))
        self.data = self.root / "data"
        self.socket_dir = self.root / "sock"
        self.socket_dir.mkdir()
        self._as_user: list[str] = []
        if os.geteuid() == 0:
            self._as_user = ["runuser", "-u", "postgres", "--"]
            shutil.chown(self.root, "postgres")
            shutil.chown(self.socket_dir, "postgres")
        self._run("initdb", "-D", str(self.data), "-U", "bench", "--auth=trust", "-E", "UTF8", "--no-sync")
        self.start()
        self._run("createdb", "-h", str(self.socket_dir), "-p", str(self.PORT), "-U", "bench", "line")

    @property
    def url(self) -> str:
        return f"postgresql://bench@/line?host={self.socket_dir}&port={self.PORT}"

    def _run(self, tool: str, *args: str) -> None:
        subprocess.run(self._as_user + [str(self.bindir / tool), *args], check=True, capture_output=True,
                       timeout=120)

    def start(self) -> None:
        options = (f"-c listen_addresses='' -k {self.socket_dir} -p {self.PORT} -c fsync=off "
                   "-c max_connections=40 -c shared_buffers=16MB")
        self._run("pg_ctl", "-D", str(self.data), "-o", options, "-l", str(self.root / "server.log"), "-w",
                  "-t", "60", "start")

    def stop(self) -> None:
        self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")

    def close(self) -> None:
        try:
            self.stop()
        except subprocess.CalledProcessError:
            pass  # already stopped
        shutil.rmtree(self.root, ignore_errors=True)

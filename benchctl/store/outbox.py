"""A station's local outbox: results kept as files until the results database has them.

Each result is one JSON file ``<created>-<uid>.json``, written to a temporary name, fsynced and renamed (a crash
leaves either the whole file or none). :meth:`Outbox.flush` delivers the files oldest first and removes each only
after the database committed it; the database's unique ``uid`` makes a second delivery (a crash between the
commit and the removal, two processes flushing at once) store nothing. So every result is stored exactly once.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from benchctl.recording import fsync_dir


class Outbox:
    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory)

    def put(self, record: dict) -> Path:
        """Keep one result record (raises OSError when the disk cannot)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = "".join(c for c in str(record.get("created_at", "")) if c.isdigit())[:20]
        path = self.dir / f"{stamp}-{record['uid']}.json"
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(record, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        fsync_dir(self.dir)
        return path

    def pending(self) -> list[Path]:
        """The results still to deliver, oldest first."""
        return sorted(self.dir.glob("*.json")) if self.dir.is_dir() else []

    def flush(self, store) -> dict[str, int]:
        """Deliver every pending result to ``store`` (a :class:`~benchctl.store.ResultStore`); returns
        {uid: id} of what was delivered. Stops at the first database error (raised), leaving the rest."""
        delivered: dict[str, int] = {}
        if not self.dir.is_dir():
            return delivered
        with open(self.dir / ".lock", "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one flusher at a time per outbox (the database dedups anyway)
            for path in self.pending():
                try:
                    record = json.loads(path.read_text(encoding="utf-8"))
                except FileNotFoundError:
                    continue  # delivered by another process meanwhile
                except (OSError, ValueError):
                    path.rename(path.with_suffix(".unreadable"))  # kept for a person to look at, not retried
                    continue
                delivered[record["uid"]] = store.add_record(record)
                path.unlink(missing_ok=True)
        return delivered

"""Results database: one row per stored calibration, in an SQLite file (``results.sqlite`` by default).

A row keeps what traceability needs (DUT serial, station, operator, procedure and its sha256, software version,
run directory, timestamps), the verdict, and the whole ``benchctl-calibration/1`` document as JSON, so a result
can be found by serial and rebuilt exactly.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from benchctl.calib.model import Calibration

SCHEMA = """
CREATE TABLE IF NOT EXISTS calibration (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stored_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now')),
    dut_serial TEXT NOT NULL,
    station TEXT,
    operator TEXT,
    procedure TEXT,
    procedure_sha256 TEXT,
    software TEXT,
    run_dir TEXT,
    method TEXT,
    gauge TEXT,
    verdict TEXT,
    document TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS calibration_serial ON calibration (dut_serial, stored_at);
"""


@dataclass(frozen=True)
class StoredResult:
    id: int
    stored_at: str
    dut_serial: str
    verdict: str | None
    run_dir: str | None
    calibration: Calibration


class ResultStore:
    """An SQLite results database; use as a context manager or call ``close``."""

    def __init__(self, path: str | Path = "results.sqlite"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path)
        self._db.executescript(SCHEMA)

    def add(self, calibration: Calibration, verdict: str | None = None, run_dir: str | None = None) -> int:
        """Store one result; returns its id. Traceability fields come from the calibration's imu/source."""
        src = calibration.source
        proc = src.get("procedure") or {}
        station = src.get("station") or {}
        software = src.get("software") or {}
        with self._db:
            cur = self._db.execute(
                "INSERT INTO calibration (dut_serial, station, operator, procedure, procedure_sha256, software, "
                "run_dir, method, gauge, verdict, document) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (str(calibration.imu.get("serial", "unknown")),
                 station.get("id") if isinstance(station, dict) else str(station),
                 src.get("operator"), proc.get("name") if isinstance(proc, dict) else str(proc),
                 proc.get("sha256") if isinstance(proc, dict) else None,
                 json.dumps(software) if software else None, run_dir or src.get("run"),
                 calibration.method, calibration.gauge, verdict, json.dumps(calibration.to_dict())))
        return int(cur.lastrowid)

    def history(self, dut_serial: str) -> list[StoredResult]:
        """Every stored result of one DUT, oldest first."""
        rows = self._db.execute(
            "SELECT id, stored_at, dut_serial, verdict, run_dir, document FROM calibration WHERE dut_serial = ? "
            "ORDER BY id", (dut_serial,)).fetchall()
        return [StoredResult(r[0], r[1], r[2], r[3], r[4], Calibration.from_dict(json.loads(r[5]), f"{self.path}#{r[0]}"))
                for r in rows]

    def close(self) -> None:
        self._db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

"""Results database: one row per stored calibration, in SQLite (a file, ``results.sqlite`` by default) or
PostgreSQL (a ``postgresql://`` URL: one database for a line of stations), through one schema
(:mod:`.schema`) and Alembic's versioned migrations (``migrations/versions``), run on open.

A row keeps what traceability needs (DUT serial, station, fixture position, operator, procedure and its sha256,
software version, run directory, when the run made it), the verdict, and the whole ``benchctl-calibration/1``
document as JSON, so a result can be found by serial and rebuilt exactly. Each result carries a ``uid`` made
where the result was made; the database holds a uid once, so a result delivered twice (:mod:`.outbox`) is
stored once.

Public API (the runner, ``benchctl results``, the web operator): :class:`ResultStore` (``add``, ``add_record``,
``history``, ``query``, ``recent_runs``, ``get``), :func:`result_record`, :class:`StoredResult`,
:func:`deliver` (outbox first, then the database).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchctl.calib.model import Calibration
from benchctl.errors import BenchFault, InputError

MIGRATIONS = Path(__file__).with_name("migrations")
CONNECT_TIMEOUT_S = 3  # a PostgreSQL server that does not answer: the outbox keeps the result after this


class StoreUnavailable(BenchFault):
    """The database cannot be reached or written (the outbox, when there is one, keeps the result)."""


@dataclass(frozen=True)
class StoredResult:
    """One stored calibration. Times are ISO 8601 UTC text."""

    id: int
    stored_at: str
    dut_serial: str
    verdict: str | None
    run_dir: str | None
    calibration: Calibration
    uid: str | None = None
    created_at: str | None = None
    station: str | None = None
    position: str | None = None
    operator: str | None = None
    procedure: str | None = None
    method: str | None = None


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def is_url(target: str | os.PathLike) -> bool:
    return "://" in str(target)


def engine_url(target: str | os.PathLike) -> str:
    """SQLAlchemy URL of ``target``: a ``postgresql://`` URL (psycopg driver), an ``sqlite:///`` URL, or a path
    of an SQLite file. Any other scheme is refused (it must never pass for a file name)."""
    text = str(target)
    if not is_url(text):
        return "sqlite:///" + str(Path(text).resolve())
    scheme = text.split("://", 1)[0].lower()
    if scheme in ("postgresql", "postgres"):
        return "postgresql+psycopg://" + text.split("://", 1)[1]
    if scheme in ("postgresql+psycopg", "sqlite"):
        return text
    raise InputError(f"--store {text!r}: unknown database URL scheme {scheme!r}; expected an SQLite file path, "
                     "sqlite:///PATH or postgresql://USER@HOST:PORT/DB")


def describe(target: str | os.PathLike) -> str:
    """``target`` fit for a message: a URL without its password."""
    text = str(target)
    if is_url(text) and "@" in text:
        scheme, rest = text.split("://", 1)
        creds, host = rest.rsplit("@", 1)
        return f"{scheme}://{creds.split(':', 1)[0]}@{host}"
    return text


def result_record(calibration: Calibration, verdict: str | None = None, run_dir: str | None = None, *,
                  position: str | None = None, uid: str | None = None, created_at: str | None = None) -> dict:
    """One result as the plain dict the outbox keeps and the database stores (traceability from the
    calibration's imu/source)."""
    src = calibration.source
    proc = src.get("procedure") or {}
    station = src.get("station") or {}
    software = src.get("software") or {}
    return {
        "uid": uid or uuid.uuid4().hex,
        "created_at": created_at or utc_now(),
        "dut_serial": str(calibration.imu.get("serial", "unknown")),
        "station": station.get("id") if isinstance(station, dict) else (str(station) if station else None),
        "position": position or (calibration.imu.get("position") if isinstance(calibration.imu, dict) else None),
        "operator": src.get("operator"),
        "procedure": proc.get("name") if isinstance(proc, dict) else (str(proc) if proc else None),
        "procedure_sha256": proc.get("sha256") if isinstance(proc, dict) else None,
        "software": json.dumps(software) if software else None,
        "run_dir": run_dir or src.get("run"),
        "method": calibration.method,
        "gauge": calibration.gauge,
        "verdict": verdict,
        "document": json.dumps(calibration.to_dict()),
    }


class ResultStore:
    """The results database at ``target`` (SQLite path or URL, PostgreSQL URL); use as a context manager or call
    ``close``. Opening brings the schema to the newest migration (serialised between processes)."""

    def __init__(self, target: str | os.PathLike = "results.sqlite", *, connect_timeout_s: float = CONNECT_TIMEOUT_S):
        import sqlalchemy as sa

        from benchctl.store import schema

        self.target = str(target)
        self.path = None if is_url(target) else Path(target)  # the SQLite file, when it is one
        url = engine_url(target)
        self.dialect = "postgresql" if url.startswith("postgresql") else "sqlite"
        if self.dialect == "sqlite":
            db_file = Path(url[len("sqlite:///"):])
            try:
                db_file.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreUnavailable(f"results database {db_file}: cannot create its folder "
                                       f"({exc.strerror})") from None
            self._engine = sa.create_engine(url, connect_args={"timeout": 60.0})
            sa.event.listen(self._engine, "connect", _sqlite_on_connect)
            sa.event.listen(self._engine, "begin", lambda conn: conn.exec_driver_sql("BEGIN"))
        else:
            self._engine = sa.create_engine(url, connect_args={"connect_timeout": int(max(1, connect_timeout_s))},
                                            pool_pre_ping=True)
        self._table = schema.calibration
        try:
            self._migrate()
        except Exception as exc:
            self._engine.dispose()
            if isinstance(exc, sa.exc.SQLAlchemyError):
                raise StoreUnavailable(f"results database {describe(target)}: {_reason(exc)}") from None
            raise

    # ------------------------------------------------------------------ schema
    def _migrate(self) -> None:
        """Alembic ``upgrade head`` on one connection, under a lock held by every process that opens the
        database (PostgreSQL: an advisory lock; SQLite: a file lock beside the database), so two stations that
        start on an empty database do not both create it."""
        import sqlalchemy as sa
        from alembic import command
        from alembic.config import Config
        from alembic.runtime.migration import MigrationContext
        from alembic.script import ScriptDirectory

        config = Config()
        config.set_main_option("script_location", str(MIGRATIONS))
        head = ScriptDirectory.from_config(config).get_current_head()
        with self._engine.connect() as conn:
            if MigrationContext.configure(conn).get_current_revision() == head:
                return
        import contextlib
        import fcntl

        with contextlib.ExitStack() as stack:
            if self.dialect == "sqlite":
                lock = stack.enter_context(open(str(self._engine.url.database) + ".migrate-lock", "a+"))
                fcntl.flock(lock, fcntl.LOCK_EX)
            conn = stack.enter_context(self._engine.begin())
            if self.dialect == "postgresql":
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(7517001)"))
            config.attributes["connection"] = conn
            command.upgrade(config, "head")

    # ------------------------------------------------------------------ writing
    def add(self, calibration: Calibration, verdict: str | None = None, run_dir: str | None = None, *,
            position: str | None = None, uid: str | None = None) -> int:
        """Store one result; returns its id. Traceability fields come from the calibration's imu/source."""
        return self.add_record(result_record(calibration, verdict, run_dir, position=position, uid=uid))

    def add_record(self, record: dict) -> int:
        """Store one :func:`result_record`; returns its id. A uid already stored is not stored again (the id of
        the row that has it is returned)."""
        import sqlalchemy as sa

        if self.dialect == "postgresql":
            from sqlalchemy.dialects.postgresql import insert
        else:
            from sqlalchemy.dialects.sqlite import insert
        t = self._table
        row = {k: record.get(k) for k in t.c.keys() if k not in ("id", "stored_at")}
        row["stored_at"] = utc_now()
        try:
            with self._engine.begin() as conn:
                conn.execute(insert(t).values(**row).on_conflict_do_nothing(index_elements=["uid"]))
                return int(conn.execute(sa.select(t.c.id).where(t.c.uid == row["uid"])).scalar_one())
        except sa.exc.SQLAlchemyError as exc:
            raise StoreUnavailable(f"results database {describe(self.target)}: {_reason(exc)}") from None

    # ------------------------------------------------------------------ reading
    def query(self, *, dut: str | None = None, station: str | None = None, procedure: str | None = None,
              since: str | None = None, until: str | None = None, verdict: str | None = None,
              limit: int | None = None, newest_first: bool = False) -> list[StoredResult]:
        """Stored results that match every filter given (``since``/``until``: ISO dates or times, on the time
        the run made the result), oldest first (or newest first)."""
        import sqlalchemy as sa

        t = self._table
        stmt = sa.select(t)
        for column, value in ((t.c.dut_serial, dut), (t.c.station, station), (t.c.procedure, procedure),
                              (t.c.verdict, verdict)):
            if value is not None:
                stmt = stmt.where(column == value)
        if since is not None:
            stmt = stmt.where(t.c.created_at >= since)
        if until is not None:
            stmt = stmt.where(t.c.created_at <= until)
        order = (t.c.created_at.desc(), t.c.id.desc()) if newest_first else (t.c.created_at, t.c.id)
        stmt = stmt.order_by(*order)
        if limit is not None:
            stmt = stmt.limit(int(limit))
        try:
            with self._engine.connect() as conn:
                rows = conn.execute(stmt).mappings().all()
        except sa.exc.SQLAlchemyError as exc:
            raise StoreUnavailable(f"results database {describe(self.target)}: {_reason(exc)}") from None
        return [self._result(r) for r in rows]

    def history(self, dut_serial: str) -> list[StoredResult]:
        """Every stored result of one DUT, oldest first."""
        return self.query(dut=dut_serial)

    def recent_runs(self, station: str | None = None, limit: int = 20) -> list[StoredResult]:
        """The newest results (of one station, when given), newest first."""
        return self.query(station=station, limit=limit, newest_first=True)

    def get(self, result_id: int) -> StoredResult | None:
        import sqlalchemy as sa

        with self._engine.connect() as conn:
            row = conn.execute(sa.select(self._table).where(self._table.c.id == int(result_id))).mappings().first()
        return None if row is None else self._result(row)

    def count(self) -> int:
        import sqlalchemy as sa

        with self._engine.connect() as conn:
            return int(conn.execute(sa.select(sa.func.count()).select_from(self._table)).scalar_one())

    def _result(self, r) -> StoredResult:
        cal = Calibration.from_dict(json.loads(r["document"]), f"{describe(self.target)}#{r['id']}")
        return StoredResult(r["id"], r["stored_at"], r["dut_serial"], r["verdict"], r["run_dir"], cal,
                            uid=r["uid"], created_at=r["created_at"], station=r["station"], position=r["position"],
                            operator=r["operator"], procedure=r["procedure"], method=r["method"])

    def close(self) -> None:
        self._engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _sqlite_on_connect(dbapi_conn, _record) -> None:
    # WAL: readers never block the writer, several stations' processes write one file one after another;
    # isolation_level None: SQLAlchemy's own BEGIN (and ours, EXCLUSIVE) are what the driver sends.
    dbapi_conn.isolation_level = None
    dbapi_conn.execute("PRAGMA journal_mode=WAL")
    dbapi_conn.execute("PRAGMA busy_timeout=60000")


def _reason(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc
    return " ".join(str(orig).split())[:300]


def deliver(record: dict, target: str | os.PathLike | None, outbox_dir: str | os.PathLike | None) -> dict:
    """Keep one result: first in the outbox (a local file, before any network is tried), then deliver the whole
    outbox to the database. Returns {"stored": id or None, "outbox": path or None, "warning": text or None}.

    Raises :class:`BenchFault` only when nothing can keep the result (no outbox file and no database).
    """
    from benchctl.store.outbox import Outbox

    kept = None
    outbox_error = None
    box = Outbox(outbox_dir) if outbox_dir is not None else None
    if box is not None:
        try:
            kept = box.put(record)
        except OSError as exc:
            outbox_error = f"outbox {outbox_dir}: {exc.strerror or exc}"
    if target is None:
        if kept is None:
            raise BenchFault(f"result {record['uid']} kept nowhere: {outbox_error or 'no database and no outbox'}")
        return {"stored": None, "outbox": str(kept), "warning": None}
    try:
        with ResultStore(target) as store:
            if box is not None and kept is not None:
                delivered = box.flush(store)
                return {"stored": delivered.get(record["uid"]), "outbox": None, "delivered": len(delivered),
                        "warning": None}
            return {"stored": store.add_record(record), "outbox": None, "warning": outbox_error}
    except StoreUnavailable as exc:
        if kept is None:
            raise BenchFault(f"result not kept: {exc}; and {outbox_error or 'no outbox'}") from None
        return {"stored": None, "outbox": str(kept),
                "warning": f"{exc}; the result waits in {kept} (benchctl results sync delivers it)"}

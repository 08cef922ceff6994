"""The results database against SQLite and a real PostgreSQL server (a throwaway cluster, tests/pg_cluster.py):
schema by migrations (a first-round SQLite file upgrades in place), 8 processes writing at once lose and
duplicate nothing, the outbox keeps results while the server is down and delivers each exactly once when it is
back, and a URL is never taken for a file name."""

from __future__ import annotations

import json
import multiprocessing
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from benchctl.calib.model import Calibration
from benchctl.errors import BenchFault, InputError
from benchctl.store import ResultStore, StoreUnavailable, deliver, result_record
from benchctl.store.outbox import Outbox

from pg_cluster import PgCluster, pg_bindir

N_PROCESSES, PER_PROCESS = 8, 20


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    """One real result (a simulated run solved by FFT); the tests store it under many serials."""
    from benchctl.cli import main
    from benchctl.recording import read_recording
    from benchctl.solve import solve_recording

    root = Path(__file__).resolve().parents[1]
    run = tmp_path_factory.mktemp("store") / "run"
    assert main(["simulate", str(root / "procedures" / "paper-T40.yaml"), "--seed", "2", "--out", str(run)]) == 0
    cal = solve_recording(read_recording(run), method="fft")
    cal.source.update(station={"id": "bench-1"}, procedure={"name": "paper-T40", "sha256": "ab" * 32},
                      operator="ann")
    return cal


@pytest.fixture(scope="module")
def postgres():
    bindir = pg_bindir()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries not installed (Debian: apt-get install postgresql; .ci/run does)")
    cluster = PgCluster(bindir)
    yield cluster
    cluster.close()


@pytest.fixture(params=["sqlite", "postgresql"])
def target(request, tmp_path):
    """An empty results database of each kind."""
    if request.param == "sqlite":
        return str(tmp_path / "line" / "results.sqlite")
    cluster = request.getfixturevalue("postgres")
    import sqlalchemy as sa

    engine = sa.create_engine(cluster.url.replace("postgresql://", "postgresql+psycopg://"))
    with engine.begin() as conn:  # each test on an empty schema
        conn.execute(sa.text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
    engine.dispose()
    return cluster.url


def _record(cal, serial, verdict="PASS", **kw):
    cal.imu = {"serial": serial}
    return result_record(cal, verdict, f"runs/{serial}", **kw)


def test_store_round_trip_and_queries(target, calibration):
    with ResultStore(target) as store:
        a = store.add_record(_record(calibration, "DUT-1", created_at="2026-01-02T10:00:00Z"))
        b = store.add_record(_record(calibration, "DUT-2", "FAIL", created_at="2026-01-03T10:00:00Z",
                                     position="P2"))
        store.add_record(_record(calibration, "DUT-1", created_at="2026-01-04T10:00:00Z"))
        assert a != b and store.count() == 3
        (first, second) = store.history("DUT-1")
        assert first.id == a and first.created_at < second.created_at
        assert np.array_equal(first.calibration.S_f, calibration.S_f)  # the whole document, exactly
        assert np.array_equal(first.calibration.b_w_std, calibration.b_w_std)
        assert first.station == "bench-1" and first.procedure == "paper-T40" and first.operator == "ann"
        assert [r.dut_serial for r in store.query(since="2026-01-03")] == ["DUT-2", "DUT-1"]
        assert [r.id for r in store.query(verdict="FAIL")] == [b] and store.get(b).position == "P2"
        assert [r.created_at[:10] for r in store.recent_runs("bench-1", limit=2)] == ["2026-01-04", "2026-01-03"]
        assert store.query(station="elsewhere") == [] and store.history("nobody") == []


def _writer(target, worker, calibration_doc, queue):
    """One station process: PER_PROCESS results, each delivered twice (a retry after an unknown outcome)."""
    try:
        cal = Calibration.from_dict(calibration_doc, "doc")
        ids = []
        with ResultStore(target) as store:
            for k in range(PER_PROCESS):
                record = _record(cal, f"W{worker}-{k}")
                ids.append(store.add_record(record))
                assert store.add_record(record) == ids[-1]
        queue.put((worker, ids))
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        queue.put((worker, repr(exc)))


def test_eight_processes_writing_at_once_lose_and_duplicate_nothing(target, calibration):
    """8 processes open the (empty: they also race to create the schema) database and write at once."""
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    doc = calibration.to_dict()
    procs = [ctx.Process(target=_writer, args=(target, w, doc, queue)) for w in range(N_PROCESSES)]
    for p in procs:
        p.start()
    results = dict(queue.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=30)
    assert all(isinstance(v, list) for v in results.values()), results
    with ResultStore(target) as store:
        rows = store.query()
    serials = [r.dut_serial for r in rows]
    expected = {f"W{w}-{k}" for w in range(N_PROCESSES) for k in range(PER_PROCESS)}
    assert len(rows) == N_PROCESSES * PER_PROCESS and set(serials) == expected  # nothing lost, nothing twice
    assert sorted(i for ids in results.values() for i in ids) == sorted(r.id for r in rows)


def test_outbox_keeps_results_while_the_server_is_down_and_delivers_each_once(postgres, calibration, tmp_path):
    outbox = tmp_path / "outbox"
    with ResultStore(postgres.url) as store:
        before = store.count()
    postgres.stop()
    try:
        # the server is gone: each result waits in the outbox, the caller is warned, nothing is raised
        kept = [deliver(_record(calibration, f"OFF-{k}"), postgres.url, outbox) for k in range(3)]
        assert all(k["stored"] is None and k["warning"] and "outbox" in k["warning"] for k in kept)
        assert len(Outbox(outbox).pending()) == 3
        with pytest.raises(StoreUnavailable):
            ResultStore(postgres.url)
    finally:
        postgres.start()
    # back: the next result delivers the three waiting ones too, oldest first
    out = deliver(_record(calibration, "ON-0"), postgres.url, outbox)
    assert out["stored"] is not None and out["delivered"] == 4 and Outbox(outbox).pending() == []
    # a crash after the commit, before the file was removed: the same file delivered again stores nothing
    record = _record(calibration, "ON-1")
    Outbox(outbox).put(record)
    with ResultStore(postgres.url) as store:
        first = Outbox(outbox).flush(store)
        Outbox(outbox).put(record)
        again = Outbox(outbox).flush(store)
        assert first == again and store.count() == before + 5
        serials = [r.dut_serial for r in store.query()][-5:]
    assert sorted(serials) == ["OFF-0", "OFF-1", "OFF-2", "ON-0", "ON-1"]


def test_a_result_kept_nowhere_is_a_bench_fault(tmp_path, calibration):
    blocked = tmp_path / "file"
    blocked.write_text("")  # a file where the outbox folder should be: nothing can be written there
    with pytest.raises(BenchFault) as err:
        deliver(_record(calibration, "X"), "postgresql://bench@/line?host=/nonexistent&port=1", blocked / "outbox")
    assert err.value.exit_code == 3 and "not kept" in str(err.value)
    # an outbox that works: no fault, the result waits
    out = deliver(_record(calibration, "X"), "postgresql://bench@/line?host=/nonexistent&port=1", tmp_path / "ob")
    assert out["stored"] is None and len(Outbox(tmp_path / "ob").pending()) == 1


def test_a_url_is_never_taken_for_a_file_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StoreUnavailable, match=r"postgresql://bench@127.0.0.1:1/line"):
        ResultStore("postgresql://bench:secret@127.0.0.1:1/line")
    with pytest.raises(InputError, match=r"unknown database URL scheme 'mysql'"):
        ResultStore("mysql://bench@127.0.0.1/line")
    assert not any(tmp_path.iterdir())  # no folder named 'postgresql:' (the first round's silent SQLite file)


def test_a_first_round_sqlite_file_upgrades_in_place(tmp_path, calibration):
    path = tmp_path / "results.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""CREATE TABLE calibration (id INTEGER PRIMARY KEY AUTOINCREMENT,
        stored_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now')), dut_serial TEXT NOT NULL,
        station TEXT, operator TEXT, procedure TEXT, procedure_sha256 TEXT, software TEXT, run_dir TEXT,
        method TEXT, gauge TEXT, verdict TEXT, document TEXT NOT NULL);""")
    db.execute("INSERT INTO calibration (dut_serial, verdict, document) VALUES (?, ?, ?)",
               ("OLD-1", "PASS", json.dumps(calibration.to_dict())))
    db.commit()
    db.close()
    with ResultStore(path) as store:
        (old,) = store.history("OLD-1")
        assert old.uid == f"legacy-{old.id}" and old.created_at == old.stored_at
        store.add_record(_record(calibration, "NEW-1"))
        assert store.count() == 2
    version = sqlite3.connect(path).execute("SELECT version_num FROM alembic_version").fetchone()[0]
    assert version == "0002"

"""The results database's tables (SQLAlchemy Core), the same for SQLite and PostgreSQL.

One row per stored calibration. ``uid`` is made where the result is made (the station, before any network is
tried), unique in the database: delivering a result again (the outbox after a crash, two stations flushing at
once) inserts nothing. ``created_at`` is when the run made the result (charts and history use it);
``stored_at`` when the database got it (later, for a result that waited in an outbox).
"""

from __future__ import annotations

import sqlalchemy as sa

metadata = sa.MetaData()

calibration = sa.Table(
    "calibration", metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("uid", sa.String(64), nullable=True),
    sa.Column("stored_at", sa.Text, nullable=False),
    sa.Column("created_at", sa.Text, nullable=True),
    sa.Column("dut_serial", sa.Text, nullable=False),
    sa.Column("station", sa.Text),
    sa.Column("position", sa.Text),
    sa.Column("operator", sa.Text),
    sa.Column("procedure", sa.Text),
    sa.Column("procedure_sha256", sa.Text),
    sa.Column("software", sa.Text),
    sa.Column("run_dir", sa.Text),
    sa.Column("method", sa.Text),
    sa.Column("gauge", sa.Text),
    sa.Column("verdict", sa.Text),
    sa.Column("document", sa.Text, nullable=False),
)

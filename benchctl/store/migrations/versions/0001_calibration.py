"""The first round's table: one row per calibration (kept as it was, so its SQLite files upgrade in place).

Revision ID: 0001
Revises:
"""
import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None


def upgrade():
    if sa.inspect(op.get_bind()).has_table("calibration"):
        return  # a results.sqlite of the first round (no alembic_version yet): already this schema
    op.create_table(
        "calibration",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("stored_at", sa.Text, nullable=False),
        sa.Column("dut_serial", sa.Text, nullable=False),
        sa.Column("station", sa.Text),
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
    op.create_index("calibration_serial", "calibration", ["dut_serial", "stored_at"])


def downgrade():
    op.drop_table("calibration")

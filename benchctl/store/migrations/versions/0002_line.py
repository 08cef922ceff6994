"""A line of stations: a result's uid (unique: delivered once), when the run made it, the fixture position.

Revision ID: 0002
Revises: 0001
"""
import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"


def upgrade():
    with op.batch_alter_table("calibration") as batch:
        batch.add_column(sa.Column("uid", sa.String(64), nullable=True))
        batch.add_column(sa.Column("created_at", sa.Text, nullable=True))
        batch.add_column(sa.Column("position", sa.Text, nullable=True))
    # rows of the first round get a uid of their own and their stored time as the time they were made
    op.execute("UPDATE calibration SET uid = 'legacy-' || CAST(id AS TEXT), created_at = stored_at "
               "WHERE uid IS NULL")
    op.create_index("calibration_uid", "calibration", ["uid"], unique=True)
    op.create_index("calibration_station", "calibration", ["station", "created_at"])
    op.create_index("calibration_procedure", "calibration", ["procedure", "created_at"])


def downgrade():
    op.drop_index("calibration_procedure", "calibration")
    op.drop_index("calibration_station", "calibration")
    op.drop_index("calibration_uid", "calibration")
    with op.batch_alter_table("calibration") as batch:
        batch.drop_column("position")
        batch.drop_column("created_at")
        batch.drop_column("uid")

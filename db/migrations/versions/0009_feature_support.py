"""map_features.n_sensed and map_features.provisional: each feature's tour support and layer

Every feature now carries ``n_tours`` (tours that drew it), ``n_sensed`` (tours that passed it)
and a calibrated ``confidence``; a feature below its category's publish threshold goes to the
release's provisional layer instead of the map. Rows written before stay in the map with
``n_sensed`` 0.

Revision ID: 0009
Revises: 0008
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("map_features", sa.Column("n_sensed", sa.Integer(), nullable=False, server_default="0"))
    op.add_column("map_features", sa.Column("provisional", sa.Boolean(), nullable=False, server_default=sa.false()))


def downgrade() -> None:
    with op.batch_alter_table("map_features") as batch:
        batch.drop_column("provisional")
        batch.drop_column("n_sensed")

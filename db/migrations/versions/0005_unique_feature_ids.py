"""map_features: a feature id is unique within its release

Publication areas of one full release are written by concurrent tasks (PostgreSQL): two of
them could give the same parent id to two new features. The unique index makes the second
insert fail, and the area task retries against what the first one wrote. The plain index on
``feature_id`` stays (lookups across releases).

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("uq_map_features_release_feature", "map_features", ["release_id", "feature_id"], unique=True)


def downgrade() -> None:
    op.drop_index("uq_map_features_release_feature", table_name="map_features")

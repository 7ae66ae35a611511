"""map_changes and regions.freshness: time-aware fusion and the changes a release detected

``regions.freshness`` holds a region's age rule (NULL: the defaults). ``map_changes`` lists, per
release, the changes of the world its tours show (added, removed, moved), each with its place,
its time and its evidence. Releases written before list no change. ``tile_fusions.method_key``
widens to 200 characters for the age rule's digest.

Revision ID: 0010
Revises: 0009
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("regions", sa.Column("freshness", sa.JSON(), nullable=True))
    # the cache key now ends in the region's age rule (``|age:<digest>``)
    with op.batch_alter_table("tile_fusions") as batch:
        batch.alter_column("method_key", type_=sa.String(200), existing_type=sa.String(120), existing_nullable=False)
    op.create_table(
        "map_changes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("release_id", sa.Integer(), nullable=False),
        sa.Column("first_release_id", sa.Integer(), nullable=False),
        sa.Column("category", sa.String(length=20), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("tile_ix", sa.Integer(), nullable=False),
        sa.Column("tile_iy", sa.Integer(), nullable=False),
        sa.Column("outline_wkb", sa.LargeBinary(), nullable=False),
        sa.Column("since_ns", sa.BigInteger(), nullable=False),
        sa.Column("before_ns", sa.BigInteger(), nullable=False),
        sa.Column("n_before", sa.Integer(), nullable=False),
        sa.Column("n_after", sa.Integer(), nullable=False),
        sa.Column("evidence_nats", sa.Float(), nullable=False),
        sa.Column("area_m2", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(
            ["release_id"], ["map_releases.id"], name="fk_map_changes_release_id_map_releases", ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_map_changes"),
    )
    op.create_index("ix_map_changes_release_id", "map_changes", ["release_id"])
    op.create_index("ix_map_changes_release_tile", "map_changes", ["release_id", "tile_ix", "tile_iy"])


def downgrade() -> None:
    op.drop_index("ix_map_changes_release_tile", table_name="map_changes")
    op.drop_index("ix_map_changes_release_id", table_name="map_changes")
    op.drop_table("map_changes")
    with op.batch_alter_table("tile_fusions") as batch:
        batch.alter_column("method_key", type_=sa.String(120), existing_type=sa.String(200), existing_nullable=False)
    with op.batch_alter_table("regions") as batch:
        batch.drop_column("freshness")

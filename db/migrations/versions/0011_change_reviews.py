"""change_reviews: mappers confirm or reject detected changes

One row per decision (who, when, on which release, why); the change is named by the release that
first listed it, its tile, class and kind, so the decision follows it into later releases.

Revision ID: 0011
Revises: 0010
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "change_reviews",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("region_id", sa.Integer(), nullable=False),
        sa.Column("release_id", sa.Integer(), nullable=False),
        sa.Column("first_release_id", sa.Integer(), nullable=False),
        sa.Column("tile_ix", sa.Integer(), nullable=False),
        sa.Column("tile_iy", sa.Integer(), nullable=False),
        sa.Column("category", sa.String(length=20), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("outline_wkb", sa.LargeBinary(), nullable=False),
        sa.Column("decision", sa.String(length=16), nullable=False),
        sa.Column("reviewer", sa.String(length=100), nullable=False),
        sa.Column("comment", sa.Text(), server_default="", nullable=False),
        sa.Column("n_after", sa.Integer(), nullable=False),
        sa.Column("decided_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["region_id"], ["regions.id"], name="fk_change_reviews_region_id_regions", ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["release_id"], ["map_releases.id"], name="fk_change_reviews_release_id_map_releases", ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_change_reviews"),
    )
    op.create_index("ix_change_reviews_region_id", "change_reviews", ["region_id"])
    op.create_index(
        "ix_change_reviews_change", "change_reviews", ["region_id", "first_release_id", "tile_ix", "tile_iy"]
    )


def downgrade() -> None:
    op.drop_index("ix_change_reviews_change", table_name="change_reviews")
    op.drop_index("ix_change_reviews_region_id", table_name="change_reviews")
    op.drop_table("change_reviews")

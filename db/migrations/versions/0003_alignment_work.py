"""alignment work tables: per-tour models and sample chunks by cell, runs, block sums

The alignment runs as tasks over spatial blocks: each task reads only its area's sample chunks
and the run's state, and writes its block's sums (docs/alignment.md, "Distributed alignment").

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "alignment_tours",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("tour_pk", sa.Integer(), nullable=False),
        sa.Column("config_key", sa.String(length=64), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["tour_pk"], ["tours.id"], name=op.f("fk_alignment_tours_tour_pk_tours"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_alignment_tours")),
        sa.UniqueConstraint("tour_pk", "config_key", name="uq_alignment_tours_tour_pk_config_key"),
    )
    op.create_index(op.f("ix_alignment_tours_tour_pk"), "alignment_tours", ["tour_pk"])
    op.create_table(
        "alignment_chunks",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("tour_pk", sa.Integer(), nullable=False),
        sa.Column("config_key", sa.String(length=64), nullable=False),
        sa.Column("cell_ix", sa.Integer(), nullable=False),
        sa.Column("cell_iy", sa.Integer(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("n_query", sa.Integer(), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["tour_pk"], ["tours.id"], name=op.f("fk_alignment_chunks_tour_pk_tours"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_alignment_chunks")),
        sa.UniqueConstraint("tour_pk", "config_key", "cell_ix", "cell_iy", name="uq_alignment_chunks_tour_cell"),
    )
    op.create_index(op.f("ix_alignment_chunks_tour_pk"), "alignment_chunks", ["tour_pk"])
    op.create_index("ix_alignment_chunks_area", "alignment_chunks", ["config_key", "cell_ix", "cell_iy"])
    op.create_table(
        "alignment_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("region_id", sa.Integer(), nullable=False),
        sa.Column("config_key", sa.String(length=64), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("tours", sa.JSON(), nullable=False),
        sa.Column("blocks", sa.JSON(), nullable=False),
        sa.Column("state", sa.LargeBinary(), nullable=True),
        sa.Column("stats", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["region_id"], ["regions.id"], name=op.f("fk_alignment_runs_region_id_regions"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_alignment_runs")),
    )
    op.create_index(op.f("ix_alignment_runs_region_id"), "alignment_runs", ["region_id"])
    op.create_table(
        "alignment_block_sums",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("reduction", sa.Integer(), nullable=False),
        sa.Column("block_ix", sa.Integer(), nullable=False),
        sa.Column("block_iy", sa.Integer(), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"],
            ["alignment_runs.id"],
            name=op.f("fk_alignment_block_sums_run_id_alignment_runs"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_alignment_block_sums")),
        sa.UniqueConstraint("run_id", "reduction", "block_ix", "block_iy", name="uq_alignment_block_sums_pass_block"),
    )
    op.create_index(op.f("ix_alignment_block_sums_run_id"), "alignment_block_sums", ["run_id"])


def downgrade() -> None:
    for table in ("alignment_block_sums", "alignment_runs", "alignment_chunks", "alignment_tours"):
        op.drop_table(table)

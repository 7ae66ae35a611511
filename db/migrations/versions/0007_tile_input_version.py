"""tiles.input_version: a release marks a tile clean only at the version its plan saw

Before, a tour ingested while a refuse ran changed its tiles' inputs after they were fused, and
the refuse failed ("N tiles were not fused for their current inputs"), leaving its release
``building``; a rebuild marked every tile clean at the end, including ones a tour had made dirty
meanwhile. Every change of a tile's observations now increments its version; a release marks
clean only the tiles still at the version it planned, and the others stay dirty for the next.

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("tiles", sa.Column("input_version", sa.Integer(), nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("tiles") as batch:
        batch.drop_column("input_version")

"""model_versions.approved_at: models an operator approved to run

A model's card travels with the file it vouches for, so a replaced model with a recomputed card
was accepted. A model now runs only if its sha256 is pinned in the package (the shipped ones)
or approved here (``gnmap models approve PATH``).

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("model_versions", sa.Column("approved_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("model_versions") as batch:
        batch.drop_column("approved_at")

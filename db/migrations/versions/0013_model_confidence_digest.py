"""model_versions.confidence_digest: an approval covers the model and its confidence model

What decides which features are published is the model and the confidence model beside it (its
weights and publish thresholds). An operator's approval now records the confidence model's digest
(``pipeline.fusion.confidence.ConfidenceModel.digest``) with the model's sha256; a release runs a
model only with the confidence model it was approved with. Rows approved before have none: such a
model runs only without a confidence file until it is approved again.

Revision ID: 0013
Revises: 0012
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0013"
down_revision = "0012"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("model_versions", sa.Column("confidence_digest", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("model_versions") as batch:
        batch.drop_column("confidence_digest")

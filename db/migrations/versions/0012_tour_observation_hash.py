"""tours.observation_sha256: a tour resubmitted under another id is a duplicate

The hash of a tour's record without its ids (``pipeline.ingest.records.observation_sha256``),
indexed. Rows ingested before are filled from their stored record, by the same rule, written
out here so that the migration does not change when the code does.

Revision ID: 0012
Revises: 0011
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None


def _without_ids(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _without_ids(v) for k, v in obj.items() if k != "tour_id"}
    if isinstance(obj, list):
        return [_without_ids(v) for v in obj]
    return obj


def _hash(raw_record: str) -> str:
    obj = _without_ids(json.loads(raw_record))
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def upgrade() -> None:
    op.add_column("tours", sa.Column("observation_sha256", sa.String(length=64), nullable=True))
    op.create_index("ix_tours_observation_sha256", "tours", ["observation_sha256"])
    conn = op.get_bind()
    tours = sa.table(
        "tours",
        sa.column("id", sa.Integer),
        sa.column("raw_record", sa.Text),
        sa.column("observation_sha256", sa.String),
    )
    last = 0
    while True:  # in batches: a city's tours do not fit in memory at once
        rows = conn.execute(
            sa.select(tours.c.id, tours.c.raw_record).where(tours.c.id > last).order_by(tours.c.id).limit(500)
        ).all()
        if not rows:
            break
        for row_id, raw in rows:
            conn.execute(tours.update().where(tours.c.id == row_id).values(observation_sha256=_hash(raw)))
        last = rows[-1][0]


def downgrade() -> None:
    op.drop_index("ix_tours_observation_sha256", table_name="tours")
    with op.batch_alter_table("tours") as batch:
        batch.drop_column("observation_sha256")

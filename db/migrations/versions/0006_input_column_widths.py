"""tours, rejected_inputs: columns as wide as the validator's limits

The format allows a 256-character ``tour_id`` and ``vehicle_id`` and a 64-character
``started_at`` (``pipeline.ingest.element_checks``); the columns were ``VARCHAR(200)`` and
``VARCHAR(40)``, so PostgreSQL refused valid tours that SQLite took. File names become ``TEXT``
(a path can be 4096 bytes). SQLite does not enforce ``VARCHAR`` widths and its ``ALTER TABLE``
cannot change a type (Alembic would copy the whole table), so this migration changes nothing
there: both backends already accept the same values after it.

Downgrade cuts values that no longer fit.

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

# (table, column, new type, old type); frozen here: later limits get a migration of their own.
_CHANGES = [
    ("tours", "tour_id", sa.String(256), sa.String(200)),
    ("tours", "vehicle_id", sa.String(256), sa.String(200)),
    ("tours", "started_at", sa.String(64), sa.String(40)),
    ("tours", "source_file", sa.Text(), sa.String(1000)),
    ("rejected_inputs", "tour_id", sa.String(256), sa.String(200)),
    ("rejected_inputs", "source_file", sa.Text(), sa.String(1000)),
]


def upgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        return
    for table, column, new, old in _CHANGES:
        op.alter_column(table, column, type_=new, existing_type=old)


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        return
    for table, column, new, old in reversed(_CHANGES):
        op.alter_column(table, column, type_=old, existing_type=new, postgresql_using=f"left({column}, {old.length})")

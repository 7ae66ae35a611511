"""map_features: bounding box columns (release CRS metres) for the incremental re-fusion

An incremental release loads only the parent's features near the re-fused tiles and copies the
rest inside the database, so its cost does not grow with the city.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import shapely
import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

_COLUMNS = ("min_x_m", "min_y_m", "max_x_m", "max_y_m")


def upgrade() -> None:
    with op.batch_alter_table("map_features") as batch:
        for name in _COLUMNS:
            batch.add_column(sa.Column(name, sa.Float(), nullable=True))
    op.create_index("ix_map_features_release_bbox", "map_features", ["release_id", "min_x_m", "max_x_m"])
    # Backfill the boxes of existing features from their geometry.
    features = sa.table(
        "map_features", sa.column("id", sa.Integer), sa.column("geometry_wkb", sa.LargeBinary),
        *(sa.column(n, sa.Float) for n in _COLUMNS),
    )  # fmt: skip
    conn = op.get_bind()
    rows = conn.execute(sa.select(features.c.id, features.c.geometry_wkb)).all()
    if rows:
        bounds = shapely.bounds(shapely.from_wkb([r.geometry_wkb for r in rows]))
        conn.execute(
            features.update().where(features.c.id == sa.bindparam("fid")),
            [
                {"fid": r.id, **{n: float(v) for n, v in zip(_COLUMNS, b, strict=True)}}
                for r, b in zip(rows, bounds, strict=True)
            ],
        )


def downgrade() -> None:
    op.drop_index("ix_map_features_release_bbox", table_name="map_features")
    with op.batch_alter_table("map_features") as batch:
        for name in reversed(_COLUMNS):
            batch.drop_column(name)

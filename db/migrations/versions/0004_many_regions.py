"""many regions: tours, tiles and releases belong to a region (region_id), tiles are unique per
(region_id, ix, iy); regions record whether ingest created them; a settings table

Until 0004 a database held one region and its rows were keyed by their CRS string, so two cities
of one UTM zone shared a grid. The backfill gives every existing row the region of its CRS (the
oldest region of that CRS; an existing database has 0 or 1). Rows whose CRS no region has (a
region row deleted by hand) get a region made for that CRS, named ``default`` when free, so the
new column can be NOT NULL. The ``crs`` columns stay: they are the CRS of the row's geometry.

The downgrade restores the 0003 schema. It refuses (before changing anything) when two regions
share a CRS and hold rows, since 0003 cannot tell their tiles apart.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

from datetime import UTC, datetime

import pyproj
import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

_TABLES = ("tours", "tiles", "map_releases")
# the grid every region had before 0004 (pipeline.core.tiles.TileGrid's defaults then)
_TILE_SIZE_M, _RESOLUTION_M, _HALO_PX = 51.2, 0.2, 16

_regions = sa.table(
    "regions",
    sa.column("id", sa.Integer), sa.column("name", sa.String), sa.column("crs", sa.String),
    sa.column("lon_min_deg", sa.Float), sa.column("lat_min_deg", sa.Float),
    sa.column("lon_max_deg", sa.Float), sa.column("lat_max_deg", sa.Float),
    sa.column("tile_size_m", sa.Float), sa.column("resolution_m", sa.Float), sa.column("halo_px", sa.Integer),
    sa.column("auto_created", sa.Boolean), sa.column("created_at", sa.DateTime(timezone=True)),
)  # fmt: skip


def _rows_table(name: str) -> sa.TableClause:
    return sa.table(name, sa.column("id", sa.Integer), sa.column("crs", sa.String), sa.column("region_id", sa.Integer))


def _bounds_of(crs: str) -> tuple[float, float, float, float]:
    """The CRS's area of use grown by 1 deg, as ingest chose it until 0004; the world if unknown."""
    try:
        area = pyproj.CRS.from_user_input(crs).area_of_use
    except pyproj.exceptions.CRSError:
        area = None
    if area is None:
        return (-180.0, -90.0, 180.0, 90.0)
    return (area.west - 1.0, area.south - 1.0, area.east + 1.0, area.north + 1.0)


def upgrade() -> None:
    op.create_table(
        "settings",
        sa.Column("key", sa.String(length=100), nullable=False),
        sa.Column("value", sa.JSON(), nullable=False),
        sa.PrimaryKeyConstraint("key", name=op.f("pk_settings")),
    )
    with op.batch_alter_table("regions") as batch:
        batch.add_column(sa.Column("auto_created", sa.Boolean(), nullable=True))
    for name in _TABLES:
        with op.batch_alter_table(name) as batch:
            batch.add_column(sa.Column("region_id", sa.Integer(), nullable=True))

    conn = op.get_bind()
    # every region before 0004 was created by ingest from its first tour
    conn.execute(_regions.update().values(auto_created=True))
    regions = conn.execute(sa.select(_regions.c.id, _regions.c.crs).order_by(_regions.c.id)).all()
    for name in _TABLES:
        t = _rows_table(name)
        for region_id, crs in regions:  # the oldest region of a CRS wins
            conn.execute(t.update().where(t.c.crs == crs, t.c.region_id.is_(None)).values(region_id=region_id))
    orphan_crs: set[str] = set()
    for name in _TABLES:
        t = _rows_table(name)
        orphan_crs |= set(conn.execute(sa.select(t.c.crs).where(t.c.region_id.is_(None)).distinct()).scalars())
    taken = {n for (n,) in conn.execute(sa.select(_regions.c.name))}
    for crs in sorted(orphan_crs):
        name = "default" if "default" not in taken else f"default-{crs}"
        taken.add(name)
        lo_lon, lo_lat, hi_lon, hi_lat = _bounds_of(crs)
        conn.execute(
            _regions.insert().values(
                name=name, crs=crs, lon_min_deg=lo_lon, lat_min_deg=lo_lat, lon_max_deg=hi_lon, lat_max_deg=hi_lat,
                tile_size_m=_TILE_SIZE_M, resolution_m=_RESOLUTION_M, halo_px=_HALO_PX, auto_created=True,
                created_at=datetime.now(UTC),
            )
        )  # fmt: skip
        region_id = conn.execute(sa.select(_regions.c.id).where(_regions.c.name == name)).scalar_one()
        for table in _TABLES:
            t = _rows_table(table)
            conn.execute(t.update().where(t.c.crs == crs, t.c.region_id.is_(None)).values(region_id=region_id))

    with op.batch_alter_table("regions") as batch:
        batch.alter_column("auto_created", existing_type=sa.Boolean(), nullable=False)
    for name in _TABLES:
        with op.batch_alter_table(name) as batch:
            batch.alter_column("region_id", existing_type=sa.Integer(), nullable=False)
            batch.create_foreign_key(op.f(f"fk_{name}_region_id_regions"), "regions", ["region_id"], ["id"])
            if name == "tiles":
                batch.drop_constraint("uq_tiles_crs_ix_iy", type_="unique")
                batch.create_unique_constraint("uq_tiles_region_id_ix_iy", ["region_id", "ix", "iy"])
            else:  # tiles: the unique constraint's index leads with region_id
                batch.create_index(op.f(f"ix_{name}_region_id"), ["region_id"], unique=False)


def downgrade() -> None:
    conn = op.get_bind()
    shared = conn.execute(
        sa.select(_regions.c.crs, sa.func.count())
        .where(_regions.c.id.in_(sa.union(*(sa.select(_rows_table(n).c.region_id) for n in _TABLES))))
        .group_by(_regions.c.crs)
        .having(sa.func.count() > 1)
    ).all()
    if shared:
        raise RuntimeError(
            f"cannot downgrade to 0002: regions sharing a CRS hold rows ({', '.join(c for c, _ in shared)});"
            " 0002 keys a region's tiles by CRS and would merge their grids"
        )
    for name in _TABLES:
        with op.batch_alter_table(name) as batch:
            if name == "tiles":
                batch.drop_constraint("uq_tiles_region_id_ix_iy", type_="unique")
                batch.create_unique_constraint("uq_tiles_crs_ix_iy", ["crs", "ix", "iy"])
            else:
                batch.drop_index(op.f(f"ix_{name}_region_id"))
            batch.drop_constraint(op.f(f"fk_{name}_region_id_regions"), type_="foreignkey")
            batch.drop_column("region_id")
    with op.batch_alter_table("regions") as batch:
        batch.drop_column("auto_created")
    op.drop_table("settings")

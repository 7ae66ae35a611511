"""Map release export as an OGC GeoPackage 1.3 (region CRS, one layer per category), and its reader.

* :func:`export_geopackage`: a GeoPackage written with the standard-library ``sqlite3``, following
  OGC 12-128r18 (GeoPackage 1.3): tables ``ped_crossing`` (POLYGON), ``divider`` and ``boundary``
  (LINESTRING) in the region's metric CRS (metres), each with an R-tree spatial index
  (``gpkg_rtree_index`` extension), written atomically.
* :func:`read_geopackage`: the inverse (GeoPackage binary header parsed, WKB via shapely).

Geometry conventions: a crossing is written as a Polygon whose exterior ring is closed and
counter-clockwise (x east, y north), so a clockwise outline comes back reversed; dividers and
boundaries are LineStrings with their vertices unchanged. ``docs/exports.md`` documents the file.
"""

from __future__ import annotations

import os
import sqlite3
import struct
from collections.abc import Iterable, Sequence
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import shapely
from pyproj.enums import WktVersion

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.files import atomic_write
from pipeline.core.projection import WGS84
from pipeline.core.tours import utc_text
from pipeline.export.features import ExportFeature, batches
from pipeline.release.changes import ChangeRow

#: ``PRAGMA application_id`` of a GeoPackage: ASCII "GPKG".
GPKG_APPLICATION_ID = 0x47504B47
#: ``PRAGMA user_version`` of a GeoPackage 1.3.0 file.
GPKG_USER_VERSION = 10300
#: GeoPackage geometry type name of each layer (also the declared type of its ``geom`` column).
GEOMETRY_TYPE: dict[Category, str] = {
    Category.PED_CROSSING: "POLYGON",
    Category.DIVIDER: "LINESTRING",
    Category.BOUNDARY: "LINESTRING",
}
#: ``srs_id`` used for a layer CRS that has no integer authority code.
CUSTOM_SRS_ID = 100000

# GeoPackage binary header: magic, version, flags, srs_id, envelope [minx, maxx, miny, maxy].
_GP_MAGIC = b"GP"
_GP_HEADER = np.dtype([("magic", "S2"), ("version", "u1"), ("flags", "u1"), ("srs_id", "<i4"), ("envelope", "<f8", 4)])
_GP_FLAG_LITTLE_ENDIAN = 0x01
_GP_ENVELOPE_XY = 1 << 1
_GP_FLAG_EMPTY = 0x10
_GP_FLAG_EXTENDED = 0x20
#: Envelope size in bytes by the flags' envelope contents indicator (bits 1-3).
_GP_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}
_TYPE_ID = {
    Category.PED_CROSSING: shapely.GeometryType.POLYGON,
    Category.DIVIDER: shapely.GeometryType.LINESTRING,
    Category.BOUNDARY: shapely.GeometryType.LINESTRING,
}


class GeoPackageError(ValueError):
    """A file that is not a GeoPackage as :func:`export_geopackage` writes it (the message says why)."""


#: The table of a release's changes of the world (``changes=`` of :func:`export_geopackage`).
CHANGES_TABLE = "changes"


def export_geopackage(
    features: Iterable[ExportFeature],
    crs: str,
    path: str | os.PathLike[str],
    changes: Sequence[ChangeRow] | None = None,
    release_id: int | None = None,
) -> int:
    """Write a release as a GeoPackage 1.3 with one feature table per category, in the region CRS.
    With ``changes`` (and the ``release_id`` they belong to), also a POLYGON table
    :data:`CHANGES_TABLE`: one row per change of the world, its outline and the attributes of the
    GeoJSON changes layer (``docs/exports.md``), so that the GeoPackage holds the release whole.

    Tables ``ped_crossing`` (POLYGON), ``divider`` and ``boundary`` (LINESTRING), always all three
    (possibly empty), each with columns ``fid`` (INTEGER PRIMARY KEY), ``geom`` (GeoPackage binary
    geometry, srs_id of ``crs``, xy envelope), ``feature_id`` TEXT UNIQUE, ``release`` INTEGER,
    ``n_tours`` INTEGER, ``confidence`` REAL, ``n_sensed`` INTEGER, plus an R-tree index ``rtree_<table>_geom``.
    ``gpkg_contents`` holds each layer's bounds (NULL when empty). Crossing rings are closed and
    written counter-clockwise; geometric validity (e.g. a self-intersecting outline) is not checked,
    as GeoPackage does not require it. The file appears whole (temporary file, then rename) or not at all.

    Args:
        features: the release; ``xy_m`` in ``crs`` metres.
        crs: the region's metric CRS (e.g. ``"EPSG:32632"``); a geographic CRS is refused.
        path: the output file (``.gpkg``).

    Returns:
        The number of features written.

    Raises:
        ValueError: geographic or unknown CRS, or duplicate ``feature_id`` (nothing is written).
    """
    layer_crs = pyproj.CRS.from_user_input(crs)
    if layer_crs.is_geographic:
        raise ValueError(f"{crs} is geographic: GeoPackage layers are written in the region's metric CRS")
    srs = _srs_row(layer_crs)
    srs_id = int(srs[1])
    ids: set[str] = set()
    next_fid = dict.fromkeys(CATEGORIES, 1)
    bounds: dict[Category, FloatArray] = {}
    with atomic_write(path) as tmp, closing(sqlite3.connect(tmp)) as db:
        db.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
        db.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
        _create_schema(db, srs, srs_id)
        for batch in batches(features, ids):
            for category in CATEGORIES:
                group = [f for f in batch if f.element.category is category]
                if not group:
                    continue
                box = _insert_rows(db, category, group, srs_id, next_fid[category])
                next_fid[category] += len(group)
                old = bounds.get(category)
                bounds[category] = (
                    box if old is None else np.r_[np.minimum(old[:2], box[:2]), np.maximum(old[2:], box[2:])]
                )
        for category, box in bounds.items():
            _set_bounds(db, category.value, box)
        for category in CATEGORIES:
            db.executescript(_rtree_triggers(category.value))
        if changes is not None:
            _write_changes(db, changes, srs_id, release_id)
        db.commit()
    return sum(n - 1 for n in next_fid.values())


_CHANGE_COLUMNS = (
    '"category" TEXT NOT NULL, "kind" TEXT NOT NULL, "since" TEXT, "last_before" TEXT, '
    '"n_before" INTEGER NOT NULL, "n_after" INTEGER NOT NULL, "evidence_nats" REAL NOT NULL, '
    '"area_m2" REAL NOT NULL, "release" INTEGER, "first_release" INTEGER NOT NULL, "new" INTEGER NOT NULL, '
    '"tile_ix" INTEGER NOT NULL, "tile_iy" INTEGER NOT NULL'
)


def _write_changes(db: sqlite3.Connection, changes: Sequence[ChangeRow], srs_id: int, release_id: int | None) -> None:
    """The changes table (POLYGON, with its R-tree and triggers), declared with its bounds."""
    table = CHANGES_TABLE
    db.execute(
        f'CREATE TABLE "{table}" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "geom" POLYGON, {_CHANGE_COLUMNS})'
    )
    _declare_layer(db, table, "POLYGON", srs_id, "GNMap changes of the world the release detected")
    if changes:
        polygons = np.array([shapely.orient_polygons(c.outline) for c in changes], dtype=object)
        blobs, box = _geometry_blobs(polygons, srs_id)
        rows = [
            (
                fid,
                blob,
                c.category,
                c.kind,
                utc_text(c.since_ns),
                utc_text(c.before_ns),
                c.n_before,
                c.n_after,
                float(c.evidence_nats),
                round(float(c.area_m2), 2),
                release_id,
                c.first_release_id,
                int(c.first_release_id == release_id),
                c.tile_ix,
                c.tile_iy,
            )
            for fid, blob, c in zip(range(1, len(changes) + 1), blobs, changes, strict=True)
        ]
        db.executemany(f'INSERT INTO "{table}" VALUES ({", ".join("?" * 15)})', rows)
        _index_rows(db, table, range(1, len(changes) + 1), box)
        _set_bounds(db, table, np.r_[box[:, :2].min(axis=0), box[:, 2:].max(axis=0)])
    db.executescript(_rtree_triggers(table))


def _set_bounds(db: sqlite3.Connection, table: str, box: FloatArray) -> None:
    """A layer's (xmin, ymin, xmax, ymax) in gpkg_contents."""
    db.execute(
        "UPDATE gpkg_contents SET min_x = ?, min_y = ?, max_x = ?, max_y = ? WHERE table_name = ?",
        (*map(float, box), table),
    )


def read_geopackage_changes(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The changes table of a GeoPackage (:func:`export_geopackage` with ``changes``): per row its
    attributes and ``outline`` (a shapely Polygon, release CRS); empty when the file has none."""
    uri = f"{Path(path).resolve().as_uri()}?mode=ro"
    with closing(sqlite3.connect(uri, uri=True)) as db:
        db.row_factory = sqlite3.Row
        tables = {r[0] for r in db.execute("SELECT table_name FROM gpkg_contents")}
        if CHANGES_TABLE not in tables:
            return []
        out = []
        for row in db.execute(f'SELECT * FROM "{CHANGES_TABLE}" ORDER BY fid'):
            record = dict(row)
            blob = record.pop("geom")
            _, offset, _ = parse_gpkg_header(blob)
            record["outline"] = shapely.from_wkb(blob[offset:])
            record["new"] = bool(record["new"])
            out.append(record)
        return out


def read_geopackage(path: str | os.PathLike[str]) -> dict[Category, list[ExportFeature]]:
    """Read a GeoPackage written by :func:`export_geopackage` back, layer by layer (in fid order).

    Crossings come back without the repeated closing vertex, counter-clockwise; ``element.score``
    is the ``confidence``. Every category is a key (an empty layer gives an empty list).

    Raises:
        FileNotFoundError: no such file.
        GeoPackageError: not a GeoPackage, a missing layer, or a geometry that is not one
            non-empty 2D POLYGON (without holes) / LINESTRING in the layer's srs_id.
    """
    if not Path(path).is_file():
        raise FileNotFoundError(path)
    uri = f"{Path(path).resolve().as_uri()}?mode=ro"
    with closing(sqlite3.connect(uri, uri=True)) as db:
        (application_id,) = db.execute("PRAGMA application_id").fetchone()
        if application_id != GPKG_APPLICATION_ID:
            raise GeoPackageError(f"{path}: application_id is {application_id:#x}, not 'GPKG'")
        columns = {
            row[0]: (row[1], int(row[2]))
            for row in db.execute("SELECT table_name, column_name, srs_id FROM gpkg_geometry_columns")
        }
        out: dict[Category, list[ExportFeature]] = {}
        for category in CATEGORIES:
            if category.value not in columns:
                raise GeoPackageError(f"{path}: no feature table {category.value!r}")
            geom_column, srs_id = columns[category.value]
            names = {row[1] for row in db.execute(f'PRAGMA table_info("{category.value}")')}
            n_sensed = "n_sensed" if "n_sensed" in names else "0"  # files written before it was counted
            rows = db.execute(
                f'SELECT "{geom_column}", feature_id, "release", n_tours, confidence, {n_sensed} '
                f'FROM "{category.value}" ORDER BY fid'
            ).fetchall()
            out[category] = _features_from_rows(category, rows, srs_id, f"{path}: {category.value}")
    return out


# --- GeoPackage writing --------------------------------------------------------------------------------


def _srs_row(crs: pyproj.CRS) -> tuple[str, int, str, int, str, str]:
    """(srs_name, srs_id, organization, organization_coordsys_id, definition, description) of a CRS.

    ``definition`` is WKT 1 (OGC 01-009, as GeoPackage 1.3 specifies; every GDAL reads it), falling
    back to WKT 2 for a CRS that WKT 1 cannot express.
    """
    authority = crs.to_authority()
    definition = crs.to_wkt(WktVersion.WKT1_GDAL) or crs.to_wkt()
    if authority is not None and authority[1].isdigit() and int(authority[1]) not in (-1, 0, 4326):
        organization, code = authority[0].upper(), int(authority[1])
        srs_id = code
    else:
        organization, code, srs_id = "NONE", CUSTOM_SRS_ID, CUSTOM_SRS_ID
    return crs.name, srs_id, organization, code, definition, crs.to_string()


_SCHEMA = """
CREATE TABLE gpkg_spatial_ref_sys (
  srs_name TEXT NOT NULL,
  srs_id INTEGER PRIMARY KEY,
  organization TEXT NOT NULL,
  organization_coordsys_id INTEGER NOT NULL,
  definition TEXT NOT NULL,
  description TEXT
);
CREATE TABLE gpkg_contents (
  table_name TEXT NOT NULL PRIMARY KEY,
  data_type TEXT NOT NULL,
  identifier TEXT UNIQUE,
  description TEXT DEFAULT '',
  last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
  min_x DOUBLE,
  min_y DOUBLE,
  max_x DOUBLE,
  max_y DOUBLE,
  srs_id INTEGER,
  CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id)
);
CREATE TABLE gpkg_geometry_columns (
  table_name TEXT NOT NULL,
  column_name TEXT NOT NULL,
  geometry_type_name TEXT NOT NULL,
  srs_id INTEGER NOT NULL,
  z TINYINT NOT NULL,
  m TINYINT NOT NULL,
  CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name),
  CONSTRAINT uk_gc_table_name UNIQUE (table_name),
  CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name),
  CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id)
);
CREATE TABLE gpkg_extensions (
  table_name TEXT,
  column_name TEXT,
  extension_name TEXT NOT NULL,
  definition TEXT NOT NULL,
  scope TEXT NOT NULL,
  CONSTRAINT ge_tce UNIQUE (table_name, column_name, extension_name)
);
"""


def _create_schema(db: sqlite3.Connection, srs: tuple[str, int, str, int, str, str], srs_id: int) -> None:
    db.executescript(_SCHEMA)
    wgs84 = pyproj.CRS.from_user_input(WGS84)
    db.executemany(
        "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
        [
            ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
            ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
            (
                "WGS 84 geodetic",
                4326,
                "EPSG",
                4326,
                wgs84.to_wkt(WktVersion.WKT1_GDAL),
                "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid",
            ),
            srs,
        ],
    )
    for category in CATEGORIES:
        table = category.value
        db.execute(
            f'CREATE TABLE "{table}" ('
            '"fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, '
            f'"geom" {GEOMETRY_TYPE[category]}, '
            '"feature_id" TEXT NOT NULL UNIQUE, '
            '"release" INTEGER NOT NULL, '
            '"n_tours" INTEGER NOT NULL, '
            '"confidence" REAL NOT NULL, '
            '"n_sensed" INTEGER NOT NULL DEFAULT 0)'
        )
        _declare_layer(db, table, GEOMETRY_TYPE[category], srs_id, f"GNMap {table} elements")


def _declare_layer(db: sqlite3.Connection, table: str, geometry_type: str, srs_id: int, description: str) -> None:
    """Register a feature table (created by the caller) as a layer: its contents row (bounds set
    later, NULL while empty), geometry column and R-tree index."""
    db.execute(
        "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, srs_id) "
        "VALUES (?, 'features', ?, ?, ?)",
        (table, table, description, srs_id),
    )
    db.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (table, geometry_type, srs_id))
    db.execute(f'CREATE VIRTUAL TABLE "rtree_{table}_geom" USING rtree(id, minx, maxx, miny, maxy)')
    db.execute(
        "INSERT INTO gpkg_extensions VALUES (?, 'geom', 'gpkg_rtree_index', "
        "'http://www.geopackage.org/spec120/#extension_rtree', 'write-only')",
        (table,),
    )


def _geometries(category: Category, features: Sequence[ExportFeature]) -> np.ndarray:
    """Shapely geometries of one category's features (crossings as CCW polygons), vectorised."""
    xy = [np.asarray(f.element.xy_m, dtype=np.float64) for f in features]
    indices = np.repeat(np.arange(len(xy)), [len(v) for v in xy])
    coords = np.concatenate(xy)
    if not category.is_polygon:
        return shapely.linestrings(coords, indices=indices)
    rings = shapely.linearrings(coords, indices=indices)  # closes each ring
    rings = np.where(shapely.is_ccw(rings), rings, shapely.reverse(rings))
    return shapely.polygons(rings)


def _insert_rows(
    db: sqlite3.Connection, category: Category, features: Sequence[ExportFeature], srs_id: int, first_fid: int
) -> FloatArray:
    """Insert one category's rows and their R-tree entries; returns their (xmin, ymin, xmax, ymax)."""
    blobs, box = _geometry_blobs(_geometries(category, features), srs_id)
    fids = range(first_fid, first_fid + len(features))
    table = category.value
    db.executemany(
        f'INSERT INTO "{table}" ("fid", "geom", "feature_id", "release", "n_tours", "confidence", "n_sensed") '
        "VALUES (?, ?, ?, ?, ?, ?, ?)",
        [
            (fid, blob, f.feature_id, f.release_id, f.n_tours, f.confidence, f.n_sensed)
            for fid, blob, f in zip(fids, blobs, features, strict=True)
        ],
    )
    _index_rows(db, table, fids, box)
    return np.r_[box[:, :2].min(axis=0), box[:, 2:].max(axis=0)]


def _geometry_blobs(geoms: np.ndarray, srs_id: int) -> tuple[list[bytes], FloatArray]:
    """GeoPackage binary geometries (little-endian header with the xy envelope, then WKB) and
    their (n, 4) bounds (xmin, ymin, xmax, ymax)."""
    box = shapely.bounds(geoms)
    header = np.zeros(len(geoms), dtype=_GP_HEADER)
    header["magic"] = _GP_MAGIC
    header["flags"] = _GP_FLAG_LITTLE_ENDIAN | _GP_ENVELOPE_XY
    header["srs_id"] = srs_id
    header["envelope"] = box[:, [0, 2, 1, 3]]
    raw, size = header.tobytes(), _GP_HEADER.itemsize
    wkb = shapely.to_wkb(geoms, output_dimension=2, byte_order=1)
    return [raw[i * size : (i + 1) * size] + w for i, w in enumerate(wkb)], box


def _index_rows(db: sqlite3.Connection, table: str, fids: Iterable[int], box: FloatArray) -> None:
    """The rows' entries in the table's R-tree (id, minx, maxx, miny, maxy)."""
    db.executemany(
        f'INSERT INTO "rtree_{table}_geom" VALUES (?, ?, ?, ?, ?)',
        zip(fids, *box[:, [0, 2, 1, 3]].T.tolist(), strict=True),
    )


def _rtree_triggers(table: str, column: str = "geom", fid: str = "fid") -> str:
    """The six triggers of the GeoPackage 1.3 R-tree extension that keep the index in step with edits.

    They call ``ST_IsEmpty``/``ST_MinX``... which GDAL (QGIS) registers; plain ``sqlite3`` does not,
    so they are created after the rows and the index are written.
    """
    t, c, i = table, column, fid
    rtree = f'"rtree_{t}_{c}"'
    extent = f"ST_MinX(NEW.{c}), ST_MaxX(NEW.{c}), ST_MinY(NEW.{c}), ST_MaxY(NEW.{c})"
    insert_new = f"INSERT OR REPLACE INTO {rtree} VALUES (NEW.{i}, {extent});"
    return f"""
CREATE TRIGGER "rtree_{t}_{c}_insert" AFTER INSERT ON "{t}"
  WHEN (NEW.{c} NOT NULL AND NOT ST_IsEmpty(NEW.{c}))
BEGIN {insert_new} END;
CREATE TRIGGER "rtree_{t}_{c}_update1" AFTER UPDATE OF {c} ON "{t}"
  WHEN OLD.{i} = NEW.{i} AND (NEW.{c} NOTNULL AND NOT ST_IsEmpty(NEW.{c}))
BEGIN {insert_new} END;
CREATE TRIGGER "rtree_{t}_{c}_update2" AFTER UPDATE OF {c} ON "{t}"
  WHEN OLD.{i} = NEW.{i} AND (NEW.{c} ISNULL OR ST_IsEmpty(NEW.{c}))
BEGIN DELETE FROM {rtree} WHERE id = OLD.{i}; END;
CREATE TRIGGER "rtree_{t}_{c}_update3" AFTER UPDATE ON "{t}"
  WHEN OLD.{i} != NEW.{i} AND (NEW.{c} NOTNULL AND NOT ST_IsEmpty(NEW.{c}))
BEGIN DELETE FROM {rtree} WHERE id = OLD.{i}; {insert_new} END;
CREATE TRIGGER "rtree_{t}_{c}_update4" AFTER UPDATE ON "{t}"
  WHEN OLD.{i} != NEW.{i} AND (NEW.{c} ISNULL OR ST_IsEmpty(NEW.{c}))
BEGIN DELETE FROM {rtree} WHERE id IN (OLD.{i}, NEW.{i}); END;
CREATE TRIGGER "rtree_{t}_{c}_delete" AFTER DELETE ON "{t}"
  WHEN OLD.{c} NOT NULL
BEGIN DELETE FROM {rtree} WHERE id = OLD.{i}; END;
"""


# --- GeoPackage reading --------------------------------------------------------------------------------


def parse_gpkg_header(blob: bytes) -> tuple[int, int, tuple[float, ...]]:
    """Parse a GeoPackage binary geometry header.

    Returns:
        ``(srs_id, wkb_offset, envelope)``: the envelope as stored ([minx, maxx, miny, maxy, ...],
        empty when absent) and the offset where the standard WKB starts.

    Raises:
        GeoPackageError: bad magic or version, extended or empty geometry, bad envelope indicator.
    """
    if len(blob) < 8 or blob[:2] != _GP_MAGIC:
        raise GeoPackageError("geometry blob does not start with the 'GP' magic")
    version, flags = blob[2], blob[3]
    if version != 0:
        raise GeoPackageError(f"GeoPackage binary version {version} (expected 0)")
    if flags & _GP_FLAG_EXTENDED:
        raise GeoPackageError("extended GeoPackage geometry is not supported")
    if flags & _GP_FLAG_EMPTY:
        raise GeoPackageError("empty geometry")
    indicator = (flags >> 1) & 0x07
    if indicator not in _GP_ENVELOPE_BYTES:
        raise GeoPackageError(f"invalid envelope contents indicator {indicator}")
    order = "<" if flags & _GP_FLAG_LITTLE_ENDIAN else ">"
    n_env = _GP_ENVELOPE_BYTES[indicator] // 8
    if len(blob) < 8 + 8 * n_env:
        raise GeoPackageError("geometry blob is shorter than its header")
    (srs_id,) = struct.unpack_from(f"{order}i", blob, 4)
    envelope = struct.unpack_from(f"{order}{n_env}d", blob, 8)
    return srs_id, 8 + 8 * n_env, envelope


def _features_from_rows(
    category: Category, rows: list[tuple[Any, ...]], srs_id: int, where: str
) -> list[ExportFeature]:
    if not rows:
        return []
    wkb: list[bytes] = []
    for fid_index, row in enumerate(rows):
        blob = row[0]
        if not isinstance(blob, bytes):
            raise GeoPackageError(f"{where}: row {fid_index} has no geometry blob")
        try:
            blob_srs, offset, _ = parse_gpkg_header(blob)
        except GeoPackageError as exc:
            raise GeoPackageError(f"{where}: row {fid_index}: {exc}") from None
        if blob_srs != srs_id:
            raise GeoPackageError(f"{where}: row {fid_index} has srs_id {blob_srs}, the layer {srs_id}")
        wkb.append(blob[offset:])
    try:
        geoms = shapely.from_wkb(wkb)
    except shapely.errors.GEOSException as exc:
        raise GeoPackageError(f"{where}: bad WKB: {exc}") from None
    bad = np.flatnonzero(
        (shapely.get_type_id(geoms) != _TYPE_ID[category]) | shapely.has_z(geoms) | shapely.is_empty(geoms)
    )
    if category.is_polygon:
        bad = np.union1d(bad, np.flatnonzero(shapely.get_num_interior_rings(geoms) > 0))
        geoms = shapely.get_exterior_ring(geoms)
    if len(bad):
        raise GeoPackageError(
            f"{where}: row {int(bad[0])} is not a non-empty 2D {GEOMETRY_TYPE[category]} without holes"
        )
    coords, index = shapely.get_coordinates(geoms, return_index=True)
    parts = np.split(coords, np.flatnonzero(np.diff(index)) + 1)
    return [
        ExportFeature(
            str(feature_id),
            MapElement(category, xy[:-1] if category.is_polygon else xy, float(confidence)),
            int(release_id),
            int(n_tours),
            float(confidence),
            int(n_sensed),
        )
        for xy, (_, feature_id, release_id, n_tours, confidence, n_sensed) in zip(parts, rows, strict=True)
    ]

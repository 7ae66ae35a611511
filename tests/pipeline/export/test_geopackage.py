"""Tests for pipeline.export.geopackage: release exports as GeoPackage 1.3, read back, opened by GDAL.

Tolerance: geometry round trips are exact up to 1e-9 m (float64 WKB).
"""

from __future__ import annotations

import sqlite3
import struct
import warnings
from collections.abc import Iterator
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import pytest
import shapely

import pipeline.export.features as features_module
from pipeline.core.elements import CATEGORIES, Category, MapElement
from pipeline.export.features import ExportFeature
from pipeline.export.geojson import export_geojson
from pipeline.export.geopackage import (
    CUSTOM_SRS_ID,
    GPKG_APPLICATION_ID,
    GPKG_USER_VERSION,
    GeoPackageError,
    export_geopackage,
    parse_gpkg_header,
    read_geopackage,
)
from tests.pipeline.export.conftest import CCW_BOX, CRS, CW_BOX, ORIGIN, PROJECTOR, SRS_ID, X0, Y0, release

GEOM_TOL_M = 1e-9


def _of(features: list[ExportFeature], category: Category) -> list[ExportFeature]:
    return [f for f in features if f.element.category is category]


def _bounds(features: list[ExportFeature]) -> np.ndarray:
    xy = np.concatenate([f.element.xy_m for f in features])
    return np.r_[xy.min(axis=0), xy.max(axis=0)]


def _db(path: Path) -> closing[sqlite3.Connection]:
    return closing(sqlite3.connect(path))


def test_geopackage_round_trip(tmp_path: Path) -> None:
    features = release()
    path = tmp_path / "release.gpkg"
    assert export_geopackage(features, CRS, path) == len(features)
    back = read_geopackage(path)
    assert set(back) == set(CATEGORIES)
    for category in CATEGORIES:
        written, read = _of(features, category), back[category]
        assert [(f.feature_id, f.release_id, f.n_tours, f.confidence) for f in read] == [
            (f.feature_id, f.release_id, f.n_tours, f.confidence) for f in written
        ]
        for w, r in zip(written, read, strict=True):
            assert r.element.category is category and r.element.score == w.confidence
            expected = w.element.xy_m
            if category.is_polygon and not shapely.is_ccw(shapely.linearrings(expected)):
                expected = np.r_[expected[:1], expected[:0:-1]]  # written counter-clockwise
            np.testing.assert_allclose(r.element.xy_m, expected, rtol=0.0, atol=GEOM_TOL_M)
    assert not list(tmp_path.glob(".*.tmp*"))


def test_geopackage_geometry_blob_header(tmp_path: Path) -> None:
    features = release()
    path = tmp_path / "release.gpkg"
    export_geopackage(features, CRS, path)
    with _db(path) as db:
        blob, fid = db.execute("SELECT geom, fid FROM divider WHERE feature_id = 'f-1'").fetchone()
    xy = features[1].element.xy_m
    assert blob[:2] == b"GP" and blob[2] == 0  # magic, version 0
    assert blob[3] == 0b0000_0011  # little endian, envelope [minx, maxx, miny, maxy], not empty, standard
    assert struct.unpack_from("<i", blob, 4)[0] == SRS_ID
    envelope = struct.unpack_from("<4d", blob, 8)
    np.testing.assert_array_equal(envelope, [xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()])
    assert blob[40:] == shapely.to_wkb(shapely.LineString(xy), byte_order=1)
    assert blob[40] == 1 and struct.unpack_from("<I", blob, 41)[0] == 2  # WKB: little endian LineString
    assert parse_gpkg_header(blob) == (SRS_ID, 40, envelope)
    assert fid == 1

    with _db(path) as db:
        (polygon_blob,) = db.execute("SELECT geom FROM ped_crossing WHERE feature_id = 'f-2'").fetchone()
    polygon = shapely.from_wkb(polygon_blob[40:])
    assert polygon.geom_type == "Polygon" and polygon.exterior.is_ccw and polygon.is_valid
    ring = shapely.get_coordinates(polygon.exterior)
    np.testing.assert_array_equal(ring[0], ring[-1])  # closed
    assert len(ring) == len(CW_BOX) + 1
    assert polygon.area == pytest.approx(24.0, abs=1e-6)  # 6 m x 4 m


def test_geopackage_metadata_tables(tmp_path: Path) -> None:
    features = release()
    path = tmp_path / "release.gpkg"
    export_geopackage(features, CRS, path)
    with _db(path) as db:
        assert db.execute("PRAGMA application_id").fetchone()[0] == GPKG_APPLICATION_ID == 0x47504B47
        assert db.execute("PRAGMA user_version").fetchone()[0] == GPKG_USER_VERSION == 10300
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        assert db.execute("PRAGMA foreign_key_check").fetchall() == []
        srs = {
            row[0]: row[1:]
            for row in db.execute(
                "SELECT srs_id, organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys"
            )
        }
        contents = db.execute(
            "SELECT table_name, data_type, identifier, min_x, min_y, max_x, max_y, srs_id, last_change "
            "FROM gpkg_contents ORDER BY rowid"
        ).fetchall()
        columns = db.execute("SELECT * FROM gpkg_geometry_columns ORDER BY rowid").fetchall()
        extensions = db.execute("SELECT table_name, column_name, extension_name, scope FROM gpkg_extensions").fetchall()
        triggers = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'trigger'")}
        table_info = db.execute("PRAGMA table_info(divider)").fetchall()
        rtree = {c.value: db.execute(f"SELECT * FROM rtree_{c.value}_geom ORDER BY id").fetchall() for c in CATEGORIES}

    assert set(srs) == {-1, 0, 4326, SRS_ID}
    assert srs[-1] == ("NONE", -1, "undefined") and srs[0] == ("NONE", 0, "undefined")
    assert srs[4326][:2] == ("EPSG", 4326) and pyproj.CRS.from_wkt(srs[4326][2]).to_epsg() == 4326
    assert srs[SRS_ID][:2] == ("EPSG", SRS_ID)
    assert pyproj.CRS.from_wkt(srs[SRS_ID][2]).equals(pyproj.CRS.from_user_input(CRS))

    assert [row[:3] for row in contents] == [(c.value, "features", c.value) for c in CATEGORIES]
    for row, category in zip(contents, CATEGORIES, strict=True):
        np.testing.assert_allclose(row[3:7], _bounds(_of(features, category)), rtol=0.0, atol=GEOM_TOL_M)
        assert row[7] == SRS_ID and row[8].endswith("Z")
    assert columns == [
        ("ped_crossing", "geom", "POLYGON", SRS_ID, 0, 0),
        ("divider", "geom", "LINESTRING", SRS_ID, 0, 0),
        ("boundary", "geom", "LINESTRING", SRS_ID, 0, 0),
    ]
    assert [(name, kind, bool(pk)) for _, name, kind, _, _, pk in table_info] == [
        ("fid", "INTEGER", True),
        ("geom", "LINESTRING", False),
        ("feature_id", "TEXT", False),
        ("release", "INTEGER", False),
        ("n_tours", "INTEGER", False),
        ("confidence", "REAL", False),
        ("n_sensed", "INTEGER", False),
    ]
    assert sorted(extensions) == sorted((c.value, "geom", "gpkg_rtree_index", "write-only") for c in CATEGORIES)
    for category in CATEGORIES:
        names = {
            f"rtree_{category.value}_geom_{s}" for s in ("insert", "update1", "update2", "update3", "update4", "delete")
        }
        assert names <= triggers
        # The R-tree stores float32 boxes rounded outwards: each must contain its feature's bounds.
        boxes = np.array([row[1:] for row in rtree[category.value]])
        exact = np.array([_bounds([f]) for f in _of(features, category)])[:, [0, 2, 1, 3]]
        assert [row[0] for row in rtree[category.value]] == [1, 2]
        assert (boxes[:, [0, 2]] <= exact[:, [0, 2]]).all() and (boxes[:, [1, 3]] >= exact[:, [1, 3]]).all()
        np.testing.assert_allclose(boxes, exact, rtol=0.0, atol=1.0)  # float32 at 5.4e6 m: < 1 m


def test_geopackage_degenerate_and_invalid_geometry_round_trip(tmp_path: Path) -> None:
    """Validity is not enforced: collinear and self-intersecting outlines, zero-length lines pass through."""
    shapes = {
        "collinear": MapElement(Category.PED_CROSSING, np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]) + ORIGIN),
        "bowtie": MapElement(
            Category.PED_CROSSING, np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]]) + ORIGIN
        ),
        "point-like": MapElement(Category.DIVIDER, np.array([[5.0, 5.0], [5.0, 5.0]]) + ORIGIN),
        "numeric-list": MapElement(Category.BOUNDARY, [[X0, Y0], [X0 + 1, Y0 + 1]]),  # type: ignore[arg-type]
    }
    features = [ExportFeature(name, e, 1, 1, 1.0) for name, e in shapes.items()]
    path = tmp_path / "odd.gpkg"
    export_geopackage(features, CRS, path)
    back = {f.feature_id: f.element.xy_m for c in CATEGORIES for f in read_geopackage(path)[c]}
    for name, element in shapes.items():
        xy = np.asarray(element.xy_m, dtype=np.float64)
        assert back[name].shape == xy.shape
        # the same vertex set (a crossing may be reversed), to 1e-9 m
        np.testing.assert_allclose(np.sort(back[name], axis=0), np.sort(xy, axis=0), rtol=0.0, atol=GEOM_TOL_M)
    with pytest.raises(ValueError, match="not a numeric array"):
        ExportFeature("x", MapElement(Category.DIVIDER, [["a", "b"], ["c", "d"]]), 1, 1, 1.0)  # type: ignore[arg-type]


def test_geopackage_empty_release(tmp_path: Path) -> None:
    path = tmp_path / "empty.gpkg"
    assert export_geopackage([], CRS, path) == 0
    with _db(path) as db:
        for category in CATEGORIES:
            assert db.execute(f"SELECT COUNT(*) FROM {category.value}").fetchone() == (0,)
            assert db.execute(f"SELECT COUNT(*) FROM rtree_{category.value}_geom").fetchone() == (0,)
        bounds = db.execute("SELECT min_x, min_y, max_x, max_y FROM gpkg_contents").fetchall()
    assert bounds == [(None, None, None, None)] * 3
    assert read_geopackage(path) == {c: [] for c in CATEGORIES}


def test_geopackage_streams_in_batches(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(features_module, "BATCH_SIZE", 2)
    features = release()

    def generate() -> Iterator[ExportFeature]:
        yield from features

    path = tmp_path / "batched.gpkg"
    assert export_geopackage(generate(), CRS, path) == len(features)
    back = read_geopackage(path)
    assert [f.feature_id for c in CATEGORIES for f in back[c]] == [
        f.feature_id for c in CATEGORIES for f in _of(features, c)
    ]
    with _db(path) as db:
        rows = db.execute("SELECT table_name, min_x, min_y, max_x, max_y FROM gpkg_contents").fetchall()
    for name, *box in rows:  # bounds merged over batches
        np.testing.assert_allclose(box, _bounds(_of(features, Category(name))), rtol=0.0, atol=GEOM_TOL_M)


def test_geopackage_failure_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "release.gpkg"
    path.write_bytes(b"previous release")
    features = release()
    with pytest.raises(ValueError, match="duplicate feature_id 'f-0'"):
        export_geopackage([*features, features[0]], CRS, path)
    with pytest.raises(ValueError, match="expected ExportFeature"):
        export_geopackage([*features, "oops"], CRS, path)  # type: ignore[list-item]
    assert path.read_bytes() == b"previous release"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["release.gpkg"]


def test_geopackage_refuses_geographic_crs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="geographic"):
        export_geopackage(release(), "EPSG:4326", tmp_path / "x.gpkg")
    assert not (tmp_path / "x.gpkg").exists()


def test_geopackage_custom_crs_without_code(tmp_path: Path) -> None:
    crs = "+proj=tmerc +lat_0=49 +lon_0=8.4 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    features = [ExportFeature("a", MapElement(Category.PED_CROSSING, CCW_BOX + 100.0), 1, 2, 0.9)]
    path = tmp_path / "custom.gpkg"
    export_geopackage(features, crs, path)
    with _db(path) as db:
        org, code, definition = db.execute(
            "SELECT organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys WHERE srs_id = ?",
            (CUSTOM_SRS_ID,),
        ).fetchone()
        assert db.execute("SELECT DISTINCT srs_id FROM gpkg_geometry_columns").fetchall() == [(CUSTOM_SRS_ID,)]
    assert (org, code) == ("NONE", CUSTOM_SRS_ID)
    assert pyproj.CRS.from_wkt(definition).equals(pyproj.CRS.from_user_input(crs))
    back = read_geopackage(path)[Category.PED_CROSSING]
    np.testing.assert_allclose(back[0].element.xy_m, CCW_BOX + 100.0, rtol=0.0, atol=GEOM_TOL_M)


def _corrupt(path: Path, sql: str, params: tuple[Any, ...] = ()) -> None:
    """Run one statement with plain sqlite3; stubs the ST_* functions the R-tree triggers call (GDAL has them)."""
    with _db(path) as db:
        db.create_function("ST_IsEmpty", 1, lambda blob: 0)
        for name in ("ST_MinX", "ST_MaxX", "ST_MinY", "ST_MaxY"):
            db.create_function(name, 1, lambda blob: 0.0)
        db.execute(sql, params)
        db.commit()


def test_read_geopackage_rejects_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_geopackage(tmp_path / "missing.gpkg")
    plain = tmp_path / "plain.sqlite"
    _corrupt(plain, "CREATE TABLE t (x)")
    with pytest.raises(GeoPackageError, match="not 'GPKG'"):
        read_geopackage(plain)

    path = tmp_path / "release.gpkg"
    export_geopackage(release(), CRS, path)
    cases: list[tuple[str, tuple[Any, ...], str]] = [
        ("UPDATE divider SET geom = ? WHERE fid = 1", (b"XX" + bytes(38),), "'GP' magic"),
        ("UPDATE divider SET geom = NULL WHERE fid = 2", (), "no geometry blob"),
        ("UPDATE divider SET geom = ? WHERE fid = 1", (b"GP\x00\x01" + struct.pack("<i", 4326),), "srs_id 4326"),
        ("UPDATE divider SET geom = ? WHERE fid = 1", (b"GP\x00\x11" + struct.pack("<i", SRS_ID),), "empty geometry"),
        ("UPDATE divider SET geom = ? WHERE fid = 1", (b"GP\x00\x0b" + struct.pack("<i", SRS_ID),), "indicator 5"),
        ("UPDATE divider SET geom = ? WHERE fid = 1", (b"GP\x01\x01" + struct.pack("<i", SRS_ID),), "version 1"),
        ("UPDATE divider SET geom = ? WHERE fid = 1", (b"GP\x00\x03" + struct.pack("<i", SRS_ID),), "shorter"),
        ("DELETE FROM gpkg_geometry_columns WHERE table_name = 'boundary'", (), "no feature table 'boundary'"),
    ]
    for sql, params, reason in cases:
        broken = tmp_path / "broken.gpkg"
        broken.write_bytes(path.read_bytes())
        _corrupt(broken, sql, params)
        with pytest.raises(GeoPackageError, match=reason):
            read_geopackage(broken)


def test_read_geopackage_rejects_wrong_geometry_types(tmp_path: Path) -> None:
    path = tmp_path / "release.gpkg"
    export_geopackage(release(), CRS, path)
    header = b"GP\x00\x01" + struct.pack("<i", SRS_ID)  # little endian, no envelope
    holed = shapely.Polygon(CCW_BOX * 10, [CCW_BOX + 1.0])
    for table, geometry in [
        ("divider", shapely.Point(1.0, 2.0)),
        ("ped_crossing", shapely.MultiPolygon([shapely.Polygon(CCW_BOX)])),
        ("ped_crossing", holed),
        ("boundary", shapely.LineString([(0, 0, 1), (1, 1, 1)])),
    ]:
        broken = tmp_path / "broken.gpkg"
        broken.write_bytes(path.read_bytes())
        _corrupt(broken, f"UPDATE {table} SET geom = ? WHERE fid = 1", (header + shapely.to_wkb(geometry),))
        with pytest.raises(GeoPackageError, match=f"{table}: row 0 is not a non-empty 2D"):
            read_geopackage(broken)


def test_parse_gpkg_header_big_endian_and_envelopes() -> None:
    wkb = shapely.to_wkb(shapely.LineString([(1.0, 2.0), (3.0, 4.0)]), byte_order=0)
    blob = b"GP\x00\x02" + struct.pack(">i", SRS_ID) + struct.pack(">4d", 1.0, 3.0, 2.0, 4.0) + wkb
    assert parse_gpkg_header(blob) == (SRS_ID, 40, (1.0, 3.0, 2.0, 4.0))
    xyz = b"GP\x00\x05" + struct.pack("<i", 7) + struct.pack("<6d", *range(6))  # indicator 2: xyz, 48 bytes
    assert parse_gpkg_header(xyz)[:2] == (7, 56)
    with pytest.raises(GeoPackageError, match="extended"):
        parse_gpkg_header(b"GP\x00\x21" + bytes(4))
    with pytest.raises(GeoPackageError, match="magic"):
        parse_gpkg_header(b"GP")


# --- GDAL (what QGIS uses) ------------------------------------------------------------------------------


def test_gdal_opens_the_exports(tmp_path: Path) -> None:
    pyogrio = pytest.importorskip("pyogrio")
    from pyogrio import raw

    features = release()
    gpkg, geojson = tmp_path / "release.gpkg", tmp_path / "release.geojson"
    export_geopackage(features, CRS, gpkg)
    export_geojson(features, PROJECTOR, geojson)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # GDAL reports spec deviations as RuntimeWarnings
        layers = pyogrio.list_layers(gpkg)
        assert [tuple(row) for row in layers] == [
            ("ped_crossing", "Polygon"),
            ("divider", "LineString"),
            ("boundary", "LineString"),
        ]
        for category in CATEGORIES:
            info = pyogrio.read_info(gpkg, layer=category.value)
            assert info["driver"] == "GPKG" and info["crs"] == CRS and info["features"] == 2
            assert list(info["fields"]) == ["feature_id", "release", "n_tours", "confidence", "n_sensed"]
            assert info["fid_column"] == "fid" and info["geometry_name"] == "geom"
            assert info["capabilities"]["fast_spatial_filter"]  # the R-tree is recognised
            np.testing.assert_allclose(info["total_bounds"], _bounds(_of(features, category)), atol=GEOM_TOL_M)
            _, _, wkb, fields = raw.read(gpkg, layer=category.value)
            written = _of(features, category)
            assert list(fields[0]) == [f.feature_id for f in written]
            assert list(fields[3]) == [f.confidence for f in written]
            geoms = shapely.from_wkb(wkb)
            assert shapely.equals(geoms, shapely.from_wkb(shapely.to_wkb(geoms))).all()
        # A spatial filter (served by the R-tree) finds exactly the first divider.
        box = (X0 - 1.0, Y0 - 1.0, X0 + 1.0, Y0 + 1.0)
        _, _, _, fields = raw.read(gpkg, layer="divider", bbox=box)
        assert list(fields[0]) == ["f-1"]
        info = pyogrio.read_info(geojson)
        assert info["driver"] == "GeoJSON" and info["crs"] == "EPSG:4326" and info["features"] == len(features)

        # Editing with GDAL (as QGIS does) keeps the R-tree in step through the triggers.
        line = shapely.LineString([(X0 + 500.0, Y0 + 500.0), (X0 + 510.0, Y0 + 505.0)])
        raw.write(
            gpkg,
            np.array([shapely.to_wkb(line)], dtype=object),
            [np.array(["new"], dtype=object), np.array([8]), np.array([1]), np.array([0.4])],
            fields=["feature_id", "release", "n_tours", "confidence"],
            layer="divider",
            driver="GPKG",
            append=True,
            crs=CRS,
            geometry_type="LineString",
        )
    with _db(gpkg) as db:
        assert db.execute("SELECT id FROM rtree_divider_geom WHERE minx > ?", (X0 + 400.0,)).fetchall() == [(3,)]
    assert [f.feature_id for f in read_geopackage(gpkg)[Category.DIVIDER]] == ["f-1", "f-4", "new"]

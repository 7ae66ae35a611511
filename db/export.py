"""Read-only release access for exports and diffs (no Prefect involved)."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy.engine import Engine

from db import queries as q
from db.session import session_factory
from pipeline.core.projection import Projector
from pipeline.export.features import ExportFeature
from pipeline.export.geojson import export_geojson
from pipeline.export.geopackage import export_geopackage
from pipeline.release.diff import diff_releases, format_diff


def resolve_release(engine: Engine, release_id: int | None) -> int:
    """The given release, or the latest published one; raises ``ValueError`` if there is none."""
    with session_factory(engine)() as session:
        if release_id is not None:
            release = q.get_release(session, release_id)
            if release is None:
                raise ValueError(f"no release {release_id}")
            return release.id
        latest = q.latest_published_release(session)
        if latest is None:
            raise ValueError("no published release yet: run `gnmap rebuild` first")
        return latest.id


def export_release(engine: Engine, release_id: int | None, fmt: str, out: Path) -> tuple[Path, int]:
    """Write a release as GeoJSON (lon/lat) or GeoPackage (region CRS); returns (path, count)."""
    rid = resolve_release(engine, release_id)
    with session_factory(engine)() as session:
        release = q.get_release(session, rid)
        assert release is not None
        features = [
            ExportFeature(row.feature_id, row.element(), rid, row.n_tours, row.confidence)
            for row in q.features_of_release(session, rid)
        ]
        crs = release.crs
    if fmt == "geojson":
        export_geojson(features, Projector(crs), out)
    elif fmt == "gpkg":
        export_geopackage(features, crs, out)
    else:
        raise ValueError(f"unknown format {fmt!r}; expected geojson or gpkg")
    return out, len(features)


def diff_release_ids(engine: Engine, release_a: int, release_b: int) -> str:
    """Human-readable list of features added, removed and moved from release A to release B."""
    with session_factory(engine)() as session:
        for rid in (release_a, release_b):
            if q.get_release(session, rid) is None:
                raise ValueError(f"no release {rid}")
        a = [(row.feature_id, row.element()) for row in q.features_of_release(session, release_a)]
        b = [(row.feature_id, row.element()) for row in q.features_of_release(session, release_b)]
    return format_diff(diff_releases(a, b))


def render_release_preview(engine: Engine, release_id: int, path: Path, max_px: int = 1200) -> Path:
    """A PNG of a release's features (north up) for dashboards."""
    from pipeline.export.preview import render_preview

    with session_factory(engine)() as session:
        elements = [row.element() for row in q.features_of_release(session, release_id)]
    return render_preview(elements, path, max_px=max_px)

"""Read-only release access for exports and diffs (no Prefect involved).

A release belongs to one region (its CRS, its grid). Without a release id, the commands work on
the latest published release of the given region or, by default, of every region that has one.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import shapely
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from db import queries as q
from db.models import ReleaseStatus
from db.session import session_factory
from pipeline.core.projection import Projector
from pipeline.export.changes import change_features, export_changes_geojson
from pipeline.export.features import ExportFeature
from pipeline.export.geojson import export_geojson, feature_collection
from pipeline.export.geopackage import export_geopackage
from pipeline.release.changes import changed_area
from pipeline.release.diff import (
    AttributedDiff,
    ReleaseDiff,
    attribute_diff,
    diff_release_streams,
    format_attributed_diff,
)
from pipeline.release.publish import FeatureRow


def _region_id(session: Session, region: str | None) -> int | None:
    if region is None:
        return None
    row = q.get_region(session, region)
    if row is None:
        names = ", ".join(r.name for r in q.list_regions(session)) or "none yet"
        raise ValueError(f"no region {region!r} (regions: {names})")
    return row.id


def resolve_releases(
    engine: Engine, release_id: int | None, region: str | None = None, *, published_only: bool = False
) -> dict[str, int]:
    """Region name -> release id: the given release (which must be of ``region`` when both are
    given, and published with ``published_only``), else the latest published release of
    ``region``, else that of every region that has one. Raises ``ValueError`` if there is none."""
    with session_factory(engine)() as session:
        region_id = _region_id(session, region)
        if release_id is not None:
            release = q.get_release(session, release_id)
            if release is None:
                raise ValueError(f"no release {release_id}")
            if region_id is not None and release.region_id != region_id:
                raise ValueError(f"release {release_id} is not a release of region {region!r}")
            if published_only and release.status is not ReleaseStatus.PUBLISHED:
                raise ValueError(
                    f"release {release_id} is {release.status.value}, not published: it is not a map to export"
                    " (`gnmap releases` lists the published ones)"
                )
            owner = q.get_region_by_id(session, release.region_id)
            assert owner is not None
            return {owner.name: release.id}
        ids = [region_id] if region_id is not None else q.regions_with_published_releases(session)
        out: dict[str, int] = {}
        for rid in ids:
            latest = q.latest_published_release(session, rid)
            owner = q.get_region_by_id(session, rid)
            if latest is not None and owner is not None:
                out[owner.name] = latest.id
        if not out:
            where = f" of region {region!r}" if region else ""
            raise ValueError(f"no published release{where} yet: run `gnmap rebuild` first")
        return out


def resolve_release(
    engine: Engine, release_id: int | None, region: str | None = None, *, published_only: bool = False
) -> int:
    """One release (see :func:`resolve_releases`); ``ValueError`` if several regions would qualify."""
    found = resolve_releases(engine, release_id, region, published_only=published_only)
    if len(found) > 1:
        raise ValueError(f"several regions have releases ({', '.join(found)}): pass --region or --release")
    return next(iter(found.values()))


@dataclass(frozen=True, slots=True)
class ExportedRelease:
    """What :func:`export_release` wrote: the map (``path``, ``count`` features) and, beside it,
    the features below their publish threshold (``provisional_path``, ``provisional_count``),
    the changes of the world the release detected (``changes_path``, ``changes_count``: for a
    GeoPackage, its ``changes`` layer, so ``changes_path`` is ``path``) and a picture of the map
    (``preview_path``)."""

    path: Path
    count: int
    provisional_path: Path
    provisional_count: int
    changes_path: Path
    changes_count: int
    preview_path: Path


def changes_path(out: Path) -> Path:
    """Where the changes layer of a release exported to ``out`` goes: ``map.geojson`` ->
    ``map.changes.geojson``; a GeoPackage holds it as its ``changes`` layer (``out`` itself), so
    the two formats exported side by side do not overwrite each other's."""
    return out if out.suffix.lower() == ".gpkg" else out.with_name(f"{out.stem}.changes.geojson")


def preview_path(out: Path) -> Path:
    """Where the picture of a release exported to ``out`` goes: ``map.geojson`` -> ``map.png``."""
    return out.with_name(f"{out.stem}.png")


def provisional_path(out: Path) -> Path:
    """Where the provisional layer of a release exported to ``out`` goes: ``map.geojson`` ->
    ``map.provisional.geojson`` (a file of its own, so that a reader of the map never takes it)."""
    return out.with_name(f"{out.stem}.provisional{out.suffix}")


def export_releases(
    engine: Engine, release_id: int | None, fmt: str, out: Path, region: str | None = None
) -> list[tuple[str, ExportedRelease]]:
    """Export the release(s) of :func:`resolve_releases`: (region, what was written) for each. One
    release is written to ``out``; several (every region's latest) to one file per region,
    ``out`` with the region name before the suffix (``map.geojson`` -> ``map.karlsruhe.geojson``).
    A release that is not published (building, failed) is refused, not written as an empty map."""
    found = resolve_releases(engine, release_id, region, published_only=True)
    written = []
    for name, rid in found.items():
        path = out if len(found) == 1 else out.with_name(f"{out.stem}.{name}{out.suffix}")
        written.append((name, export_release(engine, rid, fmt, path)))
    return written


def export_release(engine: Engine, release_id: int | None, fmt: str, out: Path) -> ExportedRelease:
    """Write a release's map as GeoJSON (lon/lat) or GeoPackage (region CRS) to ``out``, and its
    provisional layer, in the same format, to :func:`provisional_path`, and its changes to
    :func:`changes_path` (both always, empty or not, so that a file left by an earlier export
    never passes for this release's)."""
    rid = resolve_release(engine, release_id)
    if fmt not in ("geojson", "gpkg"):
        raise ValueError(f"unknown format {fmt!r}; expected geojson or gpkg")
    out.parent.mkdir(parents=True, exist_ok=True)  # `--out exports/map.gpkg` in a fresh folder
    side = provisional_path(out)
    counts = []
    with session_factory(engine)() as session:
        release = q.get_release(session, rid)
        assert release is not None
        crs = release.crs
        changes = q.changes_of_release(session, rid)
        for layer, path in ((False, out), (True, side)):
            # streamed from the database into the writer: memory holds one batch, not the release
            features = (
                _export_feature(row, rid) for row in q.iter_features_of_release(session, rid, provisional=layer)
            )
            if fmt == "geojson":
                counts.append(export_geojson(features, Projector(crs), path))
            else:
                counts.append(export_geopackage(features, crs, path, None if layer else changes, rid))
        if fmt == "geojson":
            export_changes_geojson(changes, Projector(crs), rid, changes_path(out))
        region = q.get_region_by_id(session, release.region_id)
    title = f"release {rid}" + (f" ({region.name})" if region is not None else "") + f": {counts[0]:,} features"
    picture = render_release_preview(engine, rid, preview_path(out), title=title, provisional=False)
    return ExportedRelease(out, counts[0], side, counts[1], changes_path(out), len(changes), picture)


def release_changes_geojson(engine: Engine, release_id: int) -> dict[str, Any]:
    """A release's changes of the world as one GeoJSON FeatureCollection (lon/lat), as exported."""
    with session_factory(engine)() as session:
        release = q.get_release(session, release_id)
        if release is None:
            raise ValueError(f"no release {release_id}")
        return change_features(q.changes_of_release(session, release_id), Projector(release.crs), release_id)


def diff_release_ids(engine: Engine, release_a: int, release_b: int, region: str | None = None) -> str:
    """Human-readable list of features added, removed and moved from release A to release B, two
    releases of one region (of ``region``, when given): first those that changed with the world
    (inside a change that release B detected), then the re-fusion noise."""
    return format_attributed_diff(attributed_diff(engine, release_a, release_b, region))


def attributed_diff(engine: Engine, release_a: int, release_b: int, region: str | None = None) -> AttributedDiff:
    """:func:`release_diff`, split into changes of the world and re-fusion noise
    (:func:`pipeline.release.diff.attribute_diff`, against release B's changes)."""
    diff = release_diff(engine, release_a, release_b, region)
    with session_factory(engine)() as session:
        rows = q.changes_of_release(session, release_b)
        area = changed_area(rows)
        geometry_of: dict[str, shapely.Geometry] = {}
        if rows:  # the geometries of the changed features only, streamed
            newer = set(diff.added) | {m.feature_id for m in diff.moved}
            for rid, wanted in ((release_b, newer), (release_a, set(diff.removed))):
                for row in q.iter_features_of_release(session, rid):
                    if row.feature_id in wanted:
                        geometry_of[row.feature_id] = shapely.from_wkb(row.geometry_wkb)
    return attribute_diff(diff, geometry_of, area, len(rows))


def release_diff(engine: Engine, release_a: int, release_b: int, region: str | None = None) -> ReleaseDiff:
    """Features added, removed and moved from release A to release B (both layers, map and
    provisional), two releases of one region (of ``region``, when given)."""
    with session_factory(engine)() as session:
        region_id = _region_id(session, region)
        owners = set()
        for rid in (release_a, release_b):
            release = q.get_release(session, rid)
            if release is None:
                raise ValueError(f"no release {rid}")
            if region_id is not None and release.region_id != region_id:
                raise ValueError(f"release {rid} is not a release of region {region!r}")
            owners.add(release.region_id)
        if len(owners) > 1:
            raise ValueError(f"releases {release_a} and {release_b} are of different regions: nothing to compare")
    # two sessions: two cursors streaming at once, merged by feature id
    with session_factory(engine)() as sa, session_factory(engine)() as sb:
        a = ((row.feature_id, row.element()) for row in q.iter_features_of_release(sa, release_a))
        b = ((row.feature_id, row.element()) for row in q.iter_features_of_release(sb, release_b))
        return diff_release_streams(a, b)


def render_release_preview(
    engine: Engine,
    release_id: int,
    path: Path,
    max_px: int = 1200,
    title: str | None = None,
    provisional: bool = True,
) -> Path:
    """A PNG of a release's features (north up) for dashboards and exports; ``provisional=False``:
    the map layer only."""
    from pipeline.export.preview import render_preview

    with session_factory(engine)() as session:
        rows = q.features_of_release(session, release_id)
    elements = [row.element() for row in rows if provisional or not row.provisional]
    return render_preview(elements, path, max_px=max_px, title=title or f"release {release_id}")


def render_change_previews(engine: Engine, release_id: int, path: Path, max_places: int = 6) -> tuple[Path, int]:
    """A PNG of the places where the release first listed a change: the parent release's map there
    (left) and this release's (right). Returns (the path, the places drawn: at most ``max_places``)."""
    from pipeline.export.preview import render_before_after

    with session_factory(engine)() as session:
        release = q.get_release(session, release_id)
        assert release is not None
        new = q.changes_of_release(session, release_id, new=True)
        places = []
        for row in new[:max_places]:
            ring = row.outline_xy_m
            (x0, y0), (x1, y1) = ring.min(axis=0) - 15.0, ring.max(axis=0) + 15.0
            after = [f.element() for f in q.features_near(session, release_id, (x0, y0, x1, y1))]
            parent = release.parent_id
            before = [f.element() for f in q.features_near(session, parent, (x0, y0, x1, y1))] if parent else []
            places.append((before, after, ring))
    return render_before_after(places, path), len(places)


def diff_latest(engine: Engine, region: str | None = None) -> str:
    """Per region (``region``, else every region with a release): its latest published release
    against that release's parent."""
    parts = []
    for name, rid in resolve_releases(engine, None, region).items():
        with session_factory(engine)() as session:
            release = q.get_release(session, rid)
            parent = release.parent_id if release is not None else None
        if parent is None:
            parts.append(f"region {name}: release {rid} has no parent release")
        else:
            parts.append(f"region {name}: release {parent} -> {rid}\n{diff_release_ids(engine, parent, rid)}")
    return "\n\n".join(parts)


def _export_feature(row: FeatureRow, release_id: int) -> ExportFeature:
    return ExportFeature(row.feature_id, row.element(), release_id, row.n_tours, row.confidence, row.n_sensed)


# ------------------------------------------------------------------ the review page (gnmap view)


def release_summary(engine: Engine, release_id: int) -> dict[str, Any]:
    """What the review page says about a release: id, region, kind, status, method, created_at
    (ISO 8601, UTC), parent_id and its features per category of the map and of the provisional
    layer (``counts``: ``{"map": {...}, "provisional": {...}}``). ``ValueError`` if none."""
    with session_factory(engine)() as session:
        release = q.get_release(session, release_id)
        if release is None:
            raise ValueError(f"no release {release_id}")
        region = q.get_region_by_id(session, release.region_id)
        return {
            "id": release.id,
            "region": region.name if region is not None else None,
            "kind": release.kind.value,
            "status": release.status.value,
            "method": release.method,
            "crs": release.crs,
            "created_at": release.created_at.isoformat(),
            "parent_id": release.parent_id,
            "counts": {
                "map": q.feature_counts(session, release.id),
                "provisional": q.feature_counts(session, release.id, provisional=True),
            },
        }


def release_layer_geojson(engine: Engine, release_id: int, *, provisional: bool) -> dict[str, Any]:
    """A release's map (or, with ``provisional``, its provisional layer) as one GeoJSON
    FeatureCollection in lon/lat degrees, properties as ``gnmap export`` writes them."""
    with session_factory(engine)() as session:
        release = q.get_release(session, release_id)
        if release is None:
            raise ValueError(f"no release {release_id}")
        rows = q.iter_features_of_release(session, release_id, provisional=provisional)
        return feature_collection((_export_feature(r, release_id) for r in rows), Projector(release.crs))


def release_diff_geojson(engine: Engine, release_id: int) -> dict[str, Any]:
    """The difference of a release to its parent as one GeoJSON FeatureCollection (lon/lat): the
    added and moved features with their geometry in this release, the removed ones with theirs in
    the parent; each with ``kind`` (added, removed, moved) and ``max_displacement_m`` (moved
    ones). Empty when the release has no parent."""
    with session_factory(engine)() as session:
        release = q.get_release(session, release_id)
        if release is None:
            raise ValueError(f"no release {release_id}")
        parent_id, crs = release.parent_id, release.crs
    if parent_id is None:
        return {"type": "FeatureCollection", "features": []}
    diff = release_diff(engine, parent_id, release_id)
    extra: dict[str, dict[str, Any]] = {fid: {"kind": "added"} for fid in diff.added}
    extra.update({m.feature_id: {"kind": "moved", "max_displacement_m": m.max_displacement_m} for m in diff.moved})
    removed = {fid: {"kind": "removed"} for fid in diff.removed}
    projector = Projector(crs)
    with session_factory(engine)() as session:
        now = (_export_feature(r, release_id) for r in q.iter_features_of_release(session, release_id))
        new = feature_collection((f for f in now if f.feature_id in extra), projector, extra)
        before = (_export_feature(r, parent_id) for r in q.iter_features_of_release(session, parent_id))
        old = feature_collection((f for f in before if f.feature_id in removed), projector, removed)
    return {"type": "FeatureCollection", "features": new["features"] + old["features"]}


@dataclass(frozen=True, slots=True)
class ReleaseListing:
    """One release as ``gnmap releases`` lists it (``model``: its model's sha256 and name)."""

    id: int
    region: str
    kind: str
    status: str
    method: str
    model: tuple[str, str] | None
    parent_id: int | None
    n_features: int
    n_provisional: int
    created_at: datetime


def release_listing(engine: Engine, region: str | None = None) -> list[ReleaseListing]:
    """Every release (of ``region`` only, if given; ``ValueError`` if there is no such region)."""
    with session_factory(engine)() as session:
        names = {r.id: r.name for r in q.list_regions(session)}
        region_id = next((i for i, n in names.items() if n == region), None)
        if region is not None and region_id is None:
            raise ValueError(f"no region {region!r} (regions: {', '.join(names.values()) or 'none yet'})")
        models = {m.id: (m.sha256, m.name) for m in q.list_model_versions(session)}
        return [
            ReleaseListing(
                r.id,
                names.get(r.region_id, ""),
                r.kind.value,
                r.status.value,
                r.method,
                models.get(r.model_version_id) if r.model_version_id is not None else None,
                r.parent_id,
                sum(q.feature_counts(session, r.id).values()),
                sum(q.feature_counts(session, r.id, provisional=True).values()),
                r.created_at,
            )
            for r in q.list_releases(session, region_id)
        ]

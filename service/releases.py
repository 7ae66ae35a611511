"""Releases: start one, publish its features (incremental: in one transaction; full: area by area
through :func:`pipeline.release.publish.area_update`, then finished in one transaction), and the
changes of the world it is the first to list.

Atomicity: a release's features and its ``published`` status become visible together, so readers
see either the previous release or the complete new one.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import shapely
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import MapRelease, ReleaseKind
from pipeline.core.elements import Category
from pipeline.core.projection import Projector
from pipeline.core.tiles import TileKey
from pipeline.core.tours import utc_text
from pipeline.fusion.confidence import MIN_CONFIDENCE
from pipeline.fusion.registry import UntrustedModelError, fusion_key, model_is_trusted
from pipeline.release.builder import AREA_TILES, FusedOutput
from pipeline.release.changes import ChangeRow, change_rows, changed_area
from pipeline.release.liveness import builder_gone, this_process
from pipeline.release.publish import (
    FeatureRow,
    area_update,
    incremental_read_box,
    plan_full_release,
    plan_incremental_release,
)
from pipeline.release.publish import area_waves as plan_area_waves
from pipeline.release.publish import release_areas as plan_release_areas
from pipeline.release.reviews import ReviewIndex, honour_rejections, standing_rejections
from service.fusion import TileJob, tile_fingerprints
from service.regions import freshness_of, grid_of
from service.stats import AreaStats, FusionStats, PublicationStats, ReleaseStats


def start_release(
    sessions: sessionmaker[Session], region_name: str, kind: ReleaseKind, method: str, model: dict[str, Any] | None
) -> int:
    """A new ``building`` release owned by this process (committed, so operators see it); building
    ones whose builder is gone (:func:`pipeline.release.liveness.builder_gone`) are marked failed."""
    with sessions.begin() as session:
        region = q.get_region(session, region_name)
        assert region is not None
        now = datetime.now(UTC)
        for stale in q.building_releases(session, region.id):
            if builder_gone((stale.stats or {}).get("builder", {}), stale.created_at, now):
                q.mark_failed(session, stale.id, "abandoned: the run that built it did not finish")
        model_id = None
        if model is not None:
            # Here, not only in the command: a run started through the Prefect API can name any
            # model file and its sha256 in its method spec; the database says what is approved.
            if not model_is_trusted(model["sha256"], model.get("confidence"), q.approved_models(session)):
                raise UntrustedModelError(
                    f"model {model['name']} (sha256 {model['sha256']}, confidence model"
                    f" {model.get('confidence') or 'none'}) is neither pinned in this package nor approved in this"
                    " database (gnmap models approve PATH): no release is started with it"
                )
            model_id = q.register_model_version(session, model["sha256"], model["name"], model["card"]).id
        parent = q.latest_published_release(session, region.id)  # the same region's
        release = q.create_release(
            session,
            kind,
            method,
            region,
            parent.id if parent else None,
            model_version_id=model_id,
            builder=this_process(),
        )
        return release.id


def fail_release(sessions: sessionmaker[Session], release_id: int, reason: str) -> None:
    """Mark a release that is still building failed (a run that stopped before publishing it);
    a published release stays published."""
    with sessions.begin() as session:
        q.mark_failed(session, release_id, reason)


def publish_features(
    sessions: sessionmaker[Session],
    region_name: str,
    release_id: int,
    jobs: Sequence[TileJob],
    changed: Sequence[TileJob],
    method_key: str,
    fusion: FusionStats | None = None,
    thresholds: Mapping[Category, float] | None = None,
) -> PublicationStats:
    """Write a release's features (:mod:`pipeline.release.publish`) and publish it, in ONE transaction.
    The release's stored stats are ``fusion``'s and the publication's (:meth:`ReleaseStats.record`).

    ``thresholds``: the method's publish threshold per category (its confidence model's); fresh
    features below it go to the provisional layer. None publishes every feature in the map.

    Full release: every tile's cached (halo) fusion output is stitched into one global layer.
    Incremental release: the parent's features outside :func:`pipeline.release.publish.incremental_read_box`
    of the changed tiles are copied inside the database (same ids, same geometry), so the cost does
    not grow with the city; the plan re-stitches or keeps the ones inside. The region's row lock
    serialises concurrent publishers.
    """
    t0 = time.perf_counter()
    with sessions.begin() as session:
        region = q.get_region(session, region_name, lock=True)  # serialises concurrent publishers
        assert region is not None
        grid = grid_of(region)
        release = q.get_release(session, release_id)
        assert release is not None
        if release.region_id != region.id:
            raise ValueError(f"release {release_id} is not a release of region {region_name!r}")
        parent = q.latest_published_release(session, region.id)
        # the parent is the release published just before this one, under the lock: not the one
        # that was latest when this release started (a refuse may have published since)
        release.parent_id = parent.id if parent is not None else None
        fused = _fused_outputs(session, changed, fusion_key(method_key, freshness_of(region)))
        new_tiles = {k: f.elements for k, f in fused.items()}
        copied_in_db = 0
        parent_changes = q.changes_of_release(session, parent.id) if parent is not None else []
        changes = change_rows([c for f in fused.values() for c in f.changes], release.id, parent_changes)
        # the map before the change stays where a mapper rejected it (pipeline.release.reviews)
        rejected = standing_rejections(changes, ReviewIndex(q.reviews_of_region(session, region.id)))
        world_changed = changed_area(c for c in changes if c not in rejected)
        if release.kind is ReleaseKind.INCREMENTAL and parent is not None:
            near_box = incremental_read_box(grid, list(new_tiles))
            near = q.features_near(session, parent.id, near_box)
            copied_in_db = q.copy_features_not_near(session, parent.id, release.id, near_box)
            plan = plan_incremental_release(new_tiles, grid, near, changed=world_changed)
            updated = {(k.ix, k.iy) for k in new_tiles}  # the other tiles' changes stay as they were
            q.add_changes(session, release.id, [r for r in parent_changes if r.tile not in updated])
        else:
            near = q.features_of_release(session, parent.id) if parent is not None else []
            plan = plan_full_release(new_tiles, grid, near, changed=world_changed)
        earlier = [*near, *_before_changes(session, rejected)]
        q.add_features(session, release.id, honour_rejections(plan.rows(thresholds or {}), earlier, rejected))
        q.add_changes(session, release.id, changes)
        q.mark_clean(session, [(j.tile_id, j.input_version) for j in changed])
        published = PublicationStats(
            **_counts(session, release.id),
            features_copied=len(plan.kept) + copied_in_db,
            features_copied_in_db=copied_in_db,
            tiles_changed=len(changed),
            tiles_fused_or_cached=len(jobs),
            seconds_stitch_publish=round(time.perf_counter() - t0, 3),
        )
        q.publish_release(session, release, _record(region_name, release, fusion, published))
    return published


def _before_changes(session: Session, rejected: Sequence[ChangeRow]) -> list[FeatureRow]:
    """For each rejected change: the rows around it of the release before the one that first
    listed it (that one already drew the changed world; :func:`pipeline.release.reviews.honour_rejections`)."""
    out: list[FeatureRow] = []
    for change in rejected:
        first = q.get_release(session, change.first_release_id)
        if first is not None and first.parent_id is not None:
            out += q.features_near(session, first.parent_id, tuple(shapely.bounds(change.outline).tolist()))
    return out


def _counts(session: Session, release_id: int) -> dict[str, dict[str, int]]:
    """A release's features in the map and provisional ones per category, its changes of the
    world per kind and those it is the first to list (:class:`PublicationStats` fields)."""
    return {
        "features": dict(q.feature_counts(session, release_id)),
        "provisional": dict(q.feature_counts(session, release_id, provisional=True)),
        "changes": q.change_counts(session, release_id),
        "new_changes": q.change_counts(session, release_id, True),
    }


def _record(
    region_name: str, release: MapRelease, fusion: FusionStats | None, published: PublicationStats
) -> dict[str, Any]:
    """The flat stats stored with a release (as :meth:`service.stats.ReleaseStats.record`)."""
    stats = ReleaseStats(region_name, release.kind.value, release.method, release.id, fusion, published)
    return stats.record()


def new_changes(sessions: sessionmaker[Session], release_id: int) -> list[dict[str, Any]]:
    """The changes a release is the first to list, as table rows for the run's dashboard (where:
    the outline's centre in lon/lat degrees)."""
    with sessions() as session:
        release = q.get_release(session, release_id)
        assert release is not None
        rows = q.changes_of_release(session, release_id, new=True)
        projector = Projector(release.crs)
    out = []
    for r in rows:
        lon, lat = projector.lonlat_from_xy_m(r.outline_xy_m.mean(axis=0, keepdims=True))[0]
        out.append(
            {
                "category": r.category,
                "kind": r.kind,
                "since": utc_text(r.since_ns),
                "lon_deg": round(float(lon), 6),
                "lat_deg": round(float(lat), 6),
                "tours_before": r.n_before,
                "tours_after": r.n_after,
                "area_m2": round(r.area_m2, 1),
            }
        )
    return out


def release_areas(jobs: Sequence[TileJob], area_tiles: int = AREA_TILES) -> list[list[TileJob]]:
    """A full release's tiles as publication areas, in sweep order (:func:`pipeline.release.publish.release_areas`)."""
    by_key = {j.key: j for j in jobs}
    return [[by_key[k] for k in area] for area in plan_release_areas(list(by_key), area_tiles)]


def release_waves(
    sessions: sessionmaker[Session], jobs: Sequence[TileJob], area_tiles: int = AREA_TILES
) -> list[list[list[TileJob]]]:
    """A full release's tiles as waves of publication areas: the areas of one wave may be
    published concurrently (:func:`pipeline.release.publish.area_waves`).

    On SQLite every wave holds one area (the sweep order): it has one writer at a time, and a
    transaction that read before another one committed cannot write at all, so concurrent
    areas would only retry each other.
    """
    by_key = {j.key: j for j in jobs}
    waves = [[[by_key[k] for k in area] for area in wave] for wave in plan_area_waves(list(by_key), area_tiles)]
    with sessions() as session:
        sqlite = session.get_bind().dialect.name == "sqlite"
    if sqlite:
        return [[area] for wave in waves for area in wave]
    return waves


class AreaConflictError(RuntimeError):
    """A publication area's rows changed under it (a concurrent area rebuilt a feature it read):
    the transaction is rolled back and the area is stitched again."""


def publish_area(
    sessions: sessionmaker[Session],
    region_name: str,
    release_id: int,
    area: Sequence[TileJob],
    method_key: str,
    thresholds: Mapping[Category, float] | None = None,
) -> AreaStats:
    """Stitch one area's cached fusion outputs into a full release being built (one transaction).

    Reads only the area's tiles and the rows of the release and of its parent near the area, so
    memory holds one area, whatever the city (:func:`pipeline.release.publish.plan_release_area`).
    Readers never see the rows: the release stays ``building`` until :func:`finish_full_release`.
    Rerunning an area after a crash re-stitches it against what the release holds: rows of the
    area that were written are found near it and rebuilt, not doubled.

    Areas of one wave (:func:`release_waves`) run concurrently. The rows an area read are all it
    depends on, so it checks at write time that every row it replaces is still there (a
    concurrent delete waits for the other transaction, then deletes nothing) and the unique
    ``(release_id, feature_id)`` index refuses an id given twice; either raises
    :class:`AreaConflictError` after the rollback, and the task retries. ``thresholds`` as in
    :func:`publish_features`.
    """
    try:
        return _publish_area(sessions, region_name, release_id, area, method_key, thresholds or {})
    except IntegrityError as exc:
        raise AreaConflictError(f"release {release_id}: a feature id was written concurrently ({exc.orig})") from exc


def _publish_area(
    sessions: sessionmaker[Session],
    region_name: str,
    release_id: int,
    area: Sequence[TileJob],
    method_key: str,
    thresholds: Mapping[Category, float],
) -> AreaStats:
    with sessions.begin() as session:
        region = q.get_region(session, region_name)
        assert region is not None
        grid = grid_of(region)
        release = q.get_release(session, release_id)
        if release is None or release.region_id != region.id or release.kind is not ReleaseKind.FULL:
            raise ValueError(f"release {release_id} is not a full release of region {region_name!r}")
        fused = _fused_outputs(session, area, fusion_key(method_key, freshness_of(region)))
        box = incremental_read_box(grid, list(fused))
        parent_near = q.features_near(session, release.parent_id, box) if release.parent_id is not None else []
        tiles = [(k.ix, k.iy) for k in fused]
        reviews = ReviewIndex(q.reviews_of_region(session, region.id))
        parent_changes = q.changes_of_release(session, release.parent_id, tiles) if release.parent_id else []
        update = area_update(
            fused,
            grid,
            release.id,
            building_near=q.features_near(session, release.id, box),
            parent_near=parent_near,
            taken_ids=q.feature_ids_in_release(session, release.id, [r.feature_id for r in parent_near]),
            parent_changes=parent_changes,
            thresholds=thresholds,
            reviews=reviews,
            before_changes=_before_changes(session, standing_rejections(parent_changes, reviews)),
        )
        fresh_ids = [r.feature_id for r in update.rows]
        elsewhere = q.feature_ids_in_release(session, release.id, fresh_ids) - set(update.replaced)
        if elsewhere:
            raise AreaConflictError(f"feature id {sorted(elsewhere)[0]} is already used in release {release_id}")
        if q.delete_features(session, release.id, update.replaced) != len(set(update.replaced)):
            raise AreaConflictError(f"release {release_id}: rows near the area were rebuilt by a concurrent area")
        q.add_features(session, release.id, update.rows)
        q.delete_changes(session, release.id, tiles)  # an area run again lists its changes once
        q.add_changes(session, release.id, update.changes)
        return AreaStats(len(area), len(update.replaced), update.n_fresh)


def finish_full_release(
    sessions: sessionmaker[Session],
    region_name: str,
    release_id: int,
    jobs: Sequence[TileJob],
    fusion: FusionStats | None,
    seconds_areas: float,
    areas: int = 0,
    waves: int = 0,
    thresholds: Mapping[Category, float] | None = None,
) -> PublicationStats:
    """Publish a full release whose ``areas`` (in ``waves``) are all written (:func:`publish_area`):
    the features below the confidence floor of ``thresholds``' publish rule go
    (:func:`pipeline.fusion.confidence.is_kept`: only now, since each area stitched against its
    neighbours' rows), its tiles are marked clean and its status flips to ``published``, in one
    transaction under the region's lock; its parent becomes the latest published release then (ids
    were matched to the one at start)."""
    t0 = time.perf_counter()
    with sessions.begin() as session:
        region = q.get_region(session, region_name, lock=True)  # serialises concurrent publishers
        assert region is not None
        release = q.get_release(session, release_id)
        assert release is not None and release.region_id == region.id
        parent = q.latest_published_release(session, region.id)
        release.parent_id = parent.id if parent is not None else None
        if thresholds:
            q.delete_features_below(session, release.id, MIN_CONFIDENCE)
        q.mark_clean(session, [(j.tile_id, j.input_version) for j in jobs])
        published = PublicationStats(
            **_counts(session, release.id),
            features_copied=0,
            features_copied_in_db=0,
            tiles_changed=len(jobs),
            tiles_fused_or_cached=len(jobs),
            seconds_stitch_publish=round(seconds_areas + time.perf_counter() - t0, 3),
            publication_areas=areas,
            publication_waves=waves,
            seconds_publish_finish=round(time.perf_counter() - t0, 3),
        )
        q.publish_release(session, release, _record(region_name, release, fusion, published))
    return published


def _fused_outputs(session: Session, jobs: Sequence[TileJob], method_key: str) -> dict[TileKey, FusedOutput]:
    """The cached fusion output of each tile: for its current inputs, or, where a tour changed
    them after the fusion task ran, the fusion of the inputs that task fused (its fingerprint is
    the tile's ``input_fingerprint``; the newest fusion of the tile if a concurrent run has
    overwritten that): the release publishes what was fused, and the tile stays dirty for the
    next one. Every tile must have one."""
    fps = tile_fingerprints(session, [j.tile_id for j in jobs])
    cached = q.cached_fusions(session, list(fps.items()), method_key)
    behind = [j.tile_id for j in jobs if j.tile_id not in cached]
    if behind:  # first the inputs the last fusion task fused (tiles.input_fingerprint), then the newest
        fused = [(t.id, t.input_fingerprint) for t in q.tiles_by_ids(session, behind) if t.input_fingerprint]
        cached |= q.cached_fusions(session, fused, method_key)
        cached |= q.newest_fusions(session, [t for t in behind if t not in cached], method_key)
    missing = [j.key for j in jobs if j.tile_id not in cached]
    if missing:
        raise RuntimeError(f"{len(missing)} tiles were not fused for their current inputs, e.g. {missing[0]}")
    return {j.key: FusedOutput.from_payload(cached[j.tile_id], j.key.crs) for j in jobs}

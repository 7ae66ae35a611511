"""Queries as functions that take a session. No business logic beyond what a query means.

One module of about 850 lines on purpose: every query of every table, in sections by table, each
function a few lines; callers import one name (``q``) and a schema change is looked up in one place."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import fields
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import ColumnElement, and_, bindparam, delete, func, insert, literal, not_, or_, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from db.models import (
    AlignmentBlockSums,
    AlignmentChunk,
    AlignmentRun,
    AlignmentTour,
    ChangeReview,
    MapChange,
    MapFeature,
    MapRelease,
    ModelVersion,
    Region,
    RejectedInput,
    ReleaseKind,
    ReleaseStatus,
    Setting,
    Tile,
    TileFusion,
    TileState,
    Tour,
    TourObservation,
)
from pipeline.release.changes import ChangeRow
from pipeline.release.publish import FeatureRow
from pipeline.release.reviews import ChangeIdentity, Decision, Review

#: Ids per ``IN (...)`` list: below SQLite's bound on bound parameters, any version.
_IN_BATCH = 900


def _in_batches(ids: Sequence[Any]) -> Iterator[list[Any]]:
    for start in range(0, len(ids), _IN_BATCH):
        yield list(ids[start : start + _IN_BATCH])


# ------------------------------------------------------------------------------ regions


def get_region(session: Session, name: str, *, lock: bool = False) -> Region | None:
    """The region by name; ``lock`` serialises release writers until the transaction ends: a row
    lock on PostgreSQL, the database's write lock on SQLite. Call it first in the transaction.

    SQLite has no ``FOR UPDATE``, and pysqlite begins a transaction only at the first write, so
    the reads of a publisher (the parent release above all) ran outside any lock and two
    publishers could both take the same parent. A no-op write of the row takes the write lock
    before anything is read: the second publisher waits (``busy_timeout``) and then reads what
    the first one committed.
    """
    if lock and session.get_bind().dialect.name == "sqlite":
        session.execute(
            update(Region)
            .where(Region.name == name)
            .values(name=Region.name)
            .execution_options(synchronize_session=False)
        )
    stmt = select(Region).where(Region.name == name)
    if lock:
        stmt = stmt.with_for_update()
    return session.scalars(stmt).one_or_none()


def get_region_by_id(session: Session, region_id: int) -> Region | None:
    return session.get(Region, region_id)


def delete_region_if_empty(session: Session, name: str) -> bool:
    """Delete the region if no tour, tile or release refers to it (one statement, so a
    concurrent writer that has just used it keeps it). Returns whether it was deleted."""
    used = [
        select(Tour.id).where(Tour.region_id == Region.id),
        select(Tile.id).where(Tile.region_id == Region.id),
        select(MapRelease.id).where(MapRelease.region_id == Region.id),
    ]
    stmt = delete(Region).where(Region.name == name, *[~stmt.exists() for stmt in used])
    return bool(session.execute(stmt.execution_options(synchronize_session=False)).rowcount)


def list_regions(session: Session) -> list[Region]:
    """Every region, in creation order (the order the ingest's assignment rule breaks ties by)."""
    return list(session.scalars(select(Region).order_by(Region.id)))


def create_region(
    session: Session,
    name: str,
    crs: str,
    lonlat_bounds_deg: tuple[float, float, float, float],
    tile_size_m: float,
    resolution_m: float,
    halo_px: int,
    *,
    auto_created: bool = False,
) -> Region:
    lo_lon, lo_lat, hi_lon, hi_lat = lonlat_bounds_deg
    region = Region(
        name=name,
        crs=crs,
        lon_min_deg=lo_lon,
        lat_min_deg=lo_lat,
        lon_max_deg=hi_lon,
        lat_max_deg=hi_lat,
        tile_size_m=tile_size_m,
        resolution_m=resolution_m,
        halo_px=halo_px,
        auto_created=auto_created,
    )
    session.add(region)
    session.flush()
    return region


# ----------------------------------------------------------------------------- settings


def get_setting(session: Session, key: str, default: Any = None) -> Any:
    row = session.get(Setting, key)
    return default if row is None else row.value


def set_setting(session: Session, key: str, value: Any) -> None:
    row = session.get(Setting, key)
    if row is None:
        session.add(Setting(key=key, value=value))
    else:
        row.value = value
    session.flush()


# -------------------------------------------------------------------------------- tours


def find_tour(session: Session, tour_id: str) -> Tour | None:
    return session.scalars(select(Tour).where(Tour.tour_id == tour_id)).one_or_none()


def find_tour_by_observation(session: Session, observation_sha256: str) -> Tour | None:
    """A stored tour with this content under any id (the first, if several)."""
    stmt = select(Tour).where(Tour.observation_sha256 == observation_sha256).order_by(Tour.id).limit(1)
    return session.scalars(stmt).one_or_none()


def delete_tour(session: Session, tour: Tour) -> list[int]:
    """Delete a tour and its observations; returns the tile ids it had observed."""
    tiles = list(session.scalars(select(TourObservation.tile_pk).where(TourObservation.tour_pk == tour.id)))
    session.execute(delete(TourObservation).where(TourObservation.tour_pk == tour.id))
    session.delete(tour)
    session.flush()
    return tiles


def add_tour(session: Session, **fields: Any) -> Tour:
    tour = Tour(**fields)
    session.add(tour)
    session.flush()
    return tour


def count_tours(session: Session, region_id: int | None = None) -> int:
    stmt = select(func.count()).select_from(Tour)
    if region_id is not None:
        stmt = stmt.where(Tour.region_id == region_id)
    return int(session.scalar(stmt) or 0)


def record_rejection(
    session: Session,
    source_file: str,
    reason: str,
    tour_id: str | None = None,
    frame_index: int | None = None,
    element_index: int | None = None,
) -> RejectedInput:
    row = RejectedInput(
        source_file=source_file, reason=reason, tour_id=tour_id, frame_index=frame_index, element_index=element_index
    )
    session.add(row)
    session.flush()
    return row


def rejections(session: Session, last: int | None = None) -> list[RejectedInput]:
    """Rejected inputs in the order they were recorded; with ``last``, only the newest ``last``."""
    stmt = select(RejectedInput).order_by(RejectedInput.id.desc() if last is not None else RejectedInput.id)
    if last is not None:
        return list(reversed(session.scalars(stmt.limit(last)).all()))
    return list(session.scalars(stmt))


# -------------------------------------------------------------------------------- tiles


def upsert_tiles(session: Session, region: Region, keys: Iterable[tuple[int, int]]) -> dict[tuple[int, int], Tile]:
    """The region's tiles for the (ix, iy) keys, created when missing."""
    wanted = set(keys)
    if not wanted:
        return {}
    existing = {
        (t.ix, t.iy): t
        for t in session.scalars(select(Tile).where(Tile.region_id == region.id, Tile.ix.in_({k[0] for k in wanted})))
        if (t.ix, t.iy) in wanted
    }
    for key in sorted(wanted - set(existing)):
        tile = Tile(
            region_id=region.id, crs=region.crs, ix=key[0], iy=key[1], state=TileState.DIRTY, input_fingerprint=""
        )
        session.add(tile)
        existing[key] = tile
    session.flush()
    return existing


def add_observation(session: Session, tour: Tour, tile: Tile, n_elements: int, payload: dict[str, Any]) -> None:
    session.add(TourObservation(tour_pk=tour.id, tile_pk=tile.id, n_elements=n_elements, payload=payload))


def mark_dirty(session: Session, tile_ids: Iterable[int]) -> None:
    """The tiles' inputs changed: dirty, and their input version goes up by one."""
    ids = sorted(set(tile_ids))
    if ids:
        session.execute(
            update(Tile)
            .where(Tile.id.in_(ids))
            .values(state=TileState.DIRTY, input_version=Tile.input_version + 1)
            .execution_options(synchronize_session=False)
        )


def mark_clean(session: Session, versions: Iterable[tuple[int, int]]) -> None:
    """Mark clean each (tile id, input version) whose tile is still at that version; a tile whose
    inputs changed since (a tour ingested while the release was built) stays dirty for the next
    one."""
    rows = [{"tile": tile_id, "version": version} for tile_id, version in sorted(set(versions))]
    if not rows:
        return
    stmt = (
        update(Tile.__table__)
        .where(Tile.__table__.c.id == bindparam("tile"), Tile.__table__.c.input_version == bindparam("version"))
        .values(state=TileState.CLEAN)
    )
    session.execute(stmt, rows)


def tiles_with_observations(session: Session, region_id: int) -> list[Tile]:
    stmt = (
        select(Tile)
        .where(Tile.region_id == region_id, Tile.id.in_(select(TourObservation.tile_pk)))
        .order_by(Tile.ix, Tile.iy)
    )
    return list(session.scalars(stmt))


def dirty_tiles(session: Session, region_id: int) -> list[Tile]:
    stmt = select(Tile).where(Tile.region_id == region_id, Tile.state == TileState.DIRTY).order_by(Tile.ix, Tile.iy)
    return list(session.scalars(stmt))


def tiles_by_keys(session: Session, region_id: int, keys: Iterable[tuple[int, int]]) -> list[Tile]:
    wanted = set(keys)
    if not wanted:
        return []
    rows = session.scalars(select(Tile).where(Tile.region_id == region_id, Tile.ix.in_({k[0] for k in wanted})))
    return sorted((t for t in rows if (t.ix, t.iy) in wanted), key=lambda t: (t.ix, t.iy))


def tiles_by_ids(session: Session, tile_ids: Iterable[int]) -> list[Tile]:
    ids = sorted(set(tile_ids))
    return list(session.scalars(select(Tile).where(Tile.id.in_(ids)))) if ids else []


def observations_of_tiles(
    session: Session, tile_ids: Sequence[int]
) -> dict[int, list[tuple[str, str, dict[str, Any], dict[str, Any] | None, str]]]:
    """Per tile id: (tour_id, tour content sha256, payload, tour pose correction, tour started_at)
    of every observation."""
    out: dict[int, list[tuple[str, str, dict[str, Any], dict[str, Any] | None, str]]] = {i: [] for i in tile_ids}
    if not tile_ids:
        return out
    stmt = (
        select(
            TourObservation.tile_pk,
            Tour.tour_id,
            Tour.content_sha256,
            TourObservation.payload,
            Tour.pose_correction,
            Tour.started_at,
        )
        .join(Tour, Tour.id == TourObservation.tour_pk)
        .where(TourObservation.tile_pk.in_(list(tile_ids)))
        .order_by(TourObservation.tile_pk, Tour.tour_id)
    )
    for tile_pk, tour_id, sha, payload, correction, started_at in session.execute(stmt):
        out[tile_pk].append((tour_id, sha, payload, correction, started_at))
    return out


def observation_keys_of_tiles(
    session: Session, tile_ids: Sequence[int]
) -> dict[int, list[tuple[str, str, dict[str, Any] | None]]]:
    """Per tile id: (tour_id, tour content sha256, tour pose correction), without the payloads."""
    out: dict[int, list[tuple[str, str, dict[str, Any] | None]]] = {i: [] for i in tile_ids}
    if not tile_ids:
        return out
    stmt = (
        select(TourObservation.tile_pk, Tour.tour_id, Tour.content_sha256, Tour.pose_correction)
        .join(Tour, Tour.id == TourObservation.tour_pk)
        .where(TourObservation.tile_pk.in_(list(tile_ids)))
        .order_by(TourObservation.tile_pk, Tour.tour_id)
    )
    for tile_pk, tour_id, sha, correction in session.execute(stmt):
        out[tile_pk].append((tour_id, sha, correction))
    return out


def all_tours(session: Session, region_id: int) -> list[Tour]:
    return list(session.scalars(select(Tour).where(Tour.region_id == region_id).order_by(Tour.tour_id)))


def set_pose_correction(session: Session, tour_id: str, correction: dict[str, Any] | None) -> None:
    """One tour's correction by id (see :func:`set_pose_corrections`)."""
    pk = session.scalar(select(Tour.id).where(Tour.tour_id == tour_id))
    if pk is not None:
        set_pose_corrections(session, {pk: correction})


def set_fingerprint(session: Session, tile_id: int, fingerprint: str) -> None:
    session.execute(update(Tile).where(Tile.id == tile_id).values(input_fingerprint=fingerprint))


# --------------------------------------------------------------------------- fusion cache


def cached_fusions(session: Session, wanted: Sequence[tuple[int, str]], key: str) -> dict[int, dict[str, Any]]:
    """Cached fusion payloads for (tile id, fingerprint) pairs under one method key."""
    if not wanted:
        return {}
    fps = dict(wanted)
    stmt = select(TileFusion.tile_pk, TileFusion.input_fingerprint, TileFusion.payload).where(
        TileFusion.method_key == key,
        TileFusion.tile_pk.in_(list(fps)),
        TileFusion.input_fingerprint.in_(set(fps.values())),
    )
    return {t: payload for t, fp, payload in session.execute(stmt) if fps.get(t) == fp}


def newest_fusions(session: Session, tile_ids: Sequence[int], key: str) -> dict[int, dict[str, Any]]:
    """Per tile, the payload of its most recently stored fusion under one method key, whatever its
    inputs were (a tile whose inputs changed after it was fused)."""
    if not tile_ids:
        return {}
    newest = (
        select(TileFusion.tile_pk, func.max(TileFusion.id).label("id"))
        .where(TileFusion.method_key == key, TileFusion.tile_pk.in_(list(tile_ids)))
        .group_by(TileFusion.tile_pk)
        .subquery()
    )
    stmt = select(TileFusion.tile_pk, TileFusion.payload).join(newest, TileFusion.id == newest.c.id)
    return {tile: payload for tile, payload in session.execute(stmt)}


def cached_fusion_tiles(session: Session, wanted: Sequence[tuple[int, str]], key: str) -> set[int]:
    """The tile ids among (tile id, fingerprint) pairs that have a cached fusion (payloads not read)."""
    if not wanted:
        return set()
    fps = dict(wanted)
    stmt = select(TileFusion.tile_pk, TileFusion.input_fingerprint).where(
        TileFusion.method_key == key,
        TileFusion.tile_pk.in_(list(fps)),
        TileFusion.input_fingerprint.in_(set(fps.values())),
    )
    return {t for t, fp in session.execute(stmt) if fps.get(t) == fp}


def store_fusion(session: Session, tile_id: int, fingerprint: str, key: str, payload: dict[str, Any]) -> None:
    """Cache a tile's fusion; a concurrent run that stored the same (tile, inputs, method) wins
    the race harmlessly (``ON CONFLICT DO NOTHING``: fusion is deterministic)."""
    dialect = session.get_bind().dialect.name
    insert_fn = {"postgresql": pg_insert, "sqlite": sqlite_insert}.get(dialect)
    values = {"tile_pk": tile_id, "input_fingerprint": fingerprint, "method_key": key, "payload": payload}
    if insert_fn is None:  # pragma: no cover - other backends: check, then insert
        exists = session.scalars(
            select(TileFusion.id).where(
                TileFusion.tile_pk == tile_id, TileFusion.input_fingerprint == fingerprint, TileFusion.method_key == key
            )
        ).first()
        if exists is None:
            session.add(TileFusion(**values))
        return
    values["created_at"] = datetime.now(UTC)
    session.execute(insert_fn(TileFusion).values(**values).on_conflict_do_nothing())


# ------------------------------------------------------------------------------ models


def register_model_version(session: Session, sha256: str, name: str, card: dict[str, Any]) -> ModelVersion:
    row = session.scalars(select(ModelVersion).where(ModelVersion.sha256 == sha256)).one_or_none()
    if row is None:
        row = ModelVersion(sha256=sha256, name=name, card=card)
        session.add(row)
        session.flush()
    return row


def approve_model_version(
    session: Session, sha256: str, name: str, card: dict[str, Any], confidence_digest: str | None
) -> ModelVersion:
    """Record that an operator trusts the model with this sha256 together with the confidence
    model of this digest (None: without one); approving again with another one replaces it."""
    row = register_model_version(session, sha256, name, card)
    if row.approved_at is None or row.confidence_digest != confidence_digest:
        row.approved_at = datetime.now(UTC)
        row.confidence_digest = confidence_digest
        session.flush()
    return row


def approved_models(session: Session) -> dict[str, str | None]:
    """sha256 -> confidence digest of every approved model."""
    rows = session.execute(
        select(ModelVersion.sha256, ModelVersion.confidence_digest).where(ModelVersion.approved_at.is_not(None))
    )
    return {sha: digest for sha, digest in rows}


def list_model_versions(session: Session) -> list[ModelVersion]:
    return list(session.scalars(select(ModelVersion).order_by(ModelVersion.id)))


# ---------------------------------------------------------------------------- releases


def create_release(
    session: Session,
    kind: ReleaseKind,
    method: str,
    region: Region,
    parent_id: int | None = None,
    model_version_id: int | None = None,
    *,
    builder: dict[str, Any],
) -> MapRelease:
    """A new ``building`` release of the region (in its CRS); ``builder`` (host and pid,
    :func:`pipeline.release.liveness.this_process`) is stored in its stats as its owner."""
    release = MapRelease(
        kind=kind,
        method=method,
        region_id=region.id,
        crs=region.crs,
        parent_id=parent_id,
        model_version_id=model_version_id,
        status=ReleaseStatus.BUILDING,
        stats={"builder": builder},
    )
    session.add(release)
    session.flush()
    return release


def publish_release(session: Session, release: MapRelease, stats: dict[str, Any]) -> None:
    if release.status is not ReleaseStatus.BUILDING:
        raise RuntimeError(f"release {release.id} is {release.status.value}, not building: not published")
    release.stats = {**(release.stats or {}), **stats}
    release.status = ReleaseStatus.PUBLISHED
    release.published_at = datetime.now(UTC)
    session.flush()


def mark_failed(session: Session, release_id: int, reason: str) -> None:
    session.execute(
        update(MapRelease)
        .where(MapRelease.id == release_id, MapRelease.status == ReleaseStatus.BUILDING)
        .values(status=ReleaseStatus.FAILED, stats={"error": reason[:2000]})
    )


def building_releases(session: Session, region_id: int) -> list[MapRelease]:
    """The region's releases still ``building`` (their owner is ``stats["builder"]``)."""
    stmt = select(MapRelease).where(MapRelease.region_id == region_id, MapRelease.status == ReleaseStatus.BUILDING)
    return list(session.scalars(stmt))


def latest_published_release(session: Session, region_id: int | None = None) -> MapRelease | None:
    """The region's (or any region's) release published last (by publication time: concurrent
    builders may finish out of order)."""
    stmt = select(MapRelease).where(MapRelease.status == ReleaseStatus.PUBLISHED)
    if region_id is not None:
        stmt = stmt.where(MapRelease.region_id == region_id)
    order = (MapRelease.published_at.desc(), MapRelease.id.desc())
    return session.scalars(stmt.order_by(*order).limit(1)).one_or_none()


def get_release(session: Session, release_id: int) -> MapRelease | None:
    return session.get(MapRelease, release_id)


def list_releases(session: Session, region_id: int | None = None) -> list[MapRelease]:
    stmt = select(MapRelease).order_by(MapRelease.id)
    if region_id is not None:
        stmt = stmt.where(MapRelease.region_id == region_id)
    return list(session.scalars(stmt))


def regions_with_published_releases(session: Session) -> list[int]:
    """Ids of the regions that have a published release, in creation order."""
    stmt = select(MapRelease.region_id).where(MapRelease.status == ReleaseStatus.PUBLISHED).distinct()
    return sorted(int(r) for r in session.scalars(stmt))


#: The ``map_features`` columns a :class:`FeatureRow` holds (all but ``id`` and ``release_id``).
_FEATURE_COLUMNS = tuple(f.name for f in fields(FeatureRow))


def add_features(session: Session, release_id: int, rows: Iterable[FeatureRow]) -> int:
    """Insert a release's features; returns the count."""
    objs = [MapFeature(release_id=release_id, **{c: getattr(r, c) for c in _FEATURE_COLUMNS}) for r in rows]
    session.add_all(objs)
    session.flush()
    return len(objs)


def _feature_rows(session: Session, *where: ColumnElement[bool]) -> list[FeatureRow]:
    """The features matching ``where``, as plain rows, by feature id."""
    stmt = select(*(getattr(MapFeature, c) for c in _FEATURE_COLUMNS)).where(*where).order_by(MapFeature.feature_id)
    return [FeatureRow(*row) for row in session.execute(stmt)]


def _near_box(bounds_m: tuple[float, float, float, float]) -> ColumnElement[bool]:
    """Features whose bounding box meets ``bounds_m`` (x0, y0, x1, y1), or that have none stored.
    Plain floats: callers derive the box from numpy arrays, and a numpy scalar must not reach the
    driver (psycopg2 writes ``np.float64(...)`` into the SQL)."""
    x0, y0, x1, y1 = (float(v) for v in bounds_m)
    return or_(
        MapFeature.min_x_m.is_(None),
        and_(MapFeature.min_x_m <= x1, MapFeature.max_x_m >= x0, MapFeature.min_y_m <= y1, MapFeature.max_y_m >= y0),
    )


def features_near(session: Session, release_id: int, bounds_m: tuple[float, float, float, float]) -> list[FeatureRow]:
    """The release's features whose bounding box meets ``bounds_m`` (release CRS metres)."""
    return _feature_rows(session, MapFeature.release_id == release_id, _near_box(bounds_m))


def copy_features_not_near(
    session: Session, from_release_id: int, to_release_id: int, bounds_m: tuple[float, float, float, float]
) -> int:
    """Copy, inside the database, every feature of one release that :func:`features_near` would
    not return into another release (same ids, same geometry). Returns the number copied."""
    cols = [getattr(MapFeature, c) for c in _FEATURE_COLUMNS]
    src = select(literal(to_release_id), *cols).where(
        MapFeature.release_id == from_release_id, not_(_near_box(bounds_m))
    )
    result = session.execute(insert(MapFeature).from_select(["release_id", *_FEATURE_COLUMNS], src))
    return int(result.rowcount or 0)


def feature_ids_in_release(session: Session, release_id: int, ids: Iterable[str]) -> set[str]:
    """Which of ``ids`` the release's rows hold."""
    out: set[str] = set()
    for batch in _in_batches(sorted(set(ids))):
        where = (MapFeature.release_id == release_id, MapFeature.feature_id.in_(batch))
        out.update(session.scalars(select(MapFeature.feature_id).where(*where)))
    return out


def delete_features(session: Session, release_id: int, ids: Iterable[str]) -> int:
    """Delete a release's features by id; returns how many rows went (fewer than asked when some
    were not there, e.g. deleted by a concurrent writer)."""
    deleted = 0
    for batch in _in_batches(sorted(set(ids))):
        stmt = delete(MapFeature).where(MapFeature.release_id == release_id, MapFeature.feature_id.in_(batch))
        deleted += int(session.execute(stmt).rowcount or 0)
    return deleted


def delete_features_below(session: Session, release_id: int, confidence: float) -> int:
    """Delete a release's features whose confidence is below ``confidence``; returns how many."""
    stmt = delete(MapFeature).where(MapFeature.release_id == release_id, MapFeature.confidence < confidence)
    return int(session.execute(stmt).rowcount or 0)


def features_of_release(session: Session, release_id: int) -> list[FeatureRow]:
    """Every feature of a release, by feature id (:meth:`FeatureRow.element` gives its geometry)."""
    return _feature_rows(session, MapFeature.release_id == release_id)


def iter_features_of_release(
    session: Session, release_id: int, batch: int = 1000, provisional: bool | None = None
) -> Iterator[FeatureRow]:
    """Every feature of a release (``provisional``: only those of the provisional layer, or only
    the map's), streamed in ``batch`` rows (a server-side cursor on PostgreSQL), by feature id in
    code-point order (``COLLATE "C"`` there, SQLite's default binary order), the order a merge of
    two releases by id needs."""
    layer = () if provisional is None else (MapFeature.provisional.is_(provisional),)
    by_id = (
        MapFeature.feature_id.collate("C") if session.get_bind().dialect.name == "postgresql" else MapFeature.feature_id
    )
    stmt = (
        select(*(getattr(MapFeature, c) for c in _FEATURE_COLUMNS))
        .where(MapFeature.release_id == release_id, *layer)
        .order_by(by_id)
        .execution_options(yield_per=batch)
    )
    for row in session.execute(stmt):
        yield FeatureRow(*row)


_CHANGE_COLUMNS = tuple(f.name for f in fields(ChangeRow))


def add_changes(session: Session, release_id: int, rows: Iterable[ChangeRow]) -> int:
    """Insert a release's changes; returns the count."""
    objs = [MapChange(release_id=release_id, **{c: getattr(r, c) for c in _CHANGE_COLUMNS}) for r in rows]
    session.add_all(objs)
    session.flush()
    return len(objs)


def changes_of_release(
    session: Session, release_id: int, tiles: Iterable[tuple[int, int]] | None = None, *, new: bool = False
) -> list[ChangeRow]:
    """A release's changes (only those reported by ``tiles``, if given; ``new``: only those it is
    the first to list), by tile and time."""
    stmt = select(*(getattr(MapChange, c) for c in _CHANGE_COLUMNS)).where(MapChange.release_id == release_id)
    if new:
        stmt = stmt.where(MapChange.first_release_id == release_id)
    stmt = stmt.order_by(MapChange.tile_ix, MapChange.tile_iy, MapChange.since_ns, MapChange.id)
    rows = [ChangeRow(*row) for row in session.execute(stmt)]
    if tiles is None:
        return rows
    wanted = set(tiles)
    return [r for r in rows if (r.tile_ix, r.tile_iy) in wanted]


def delete_changes(session: Session, release_id: int, tiles: Iterable[tuple[int, int]]) -> int:
    """Delete a release's changes reported by ``tiles``; returns how many rows went."""
    deleted = 0
    for ix, iy in sorted(set(tiles)):
        stmt = delete(MapChange).where(MapChange.release_id == release_id, MapChange.tile_ix == ix)
        deleted += int(session.execute(stmt.where(MapChange.tile_iy == iy)).rowcount or 0)
    return deleted


def change_counts(session: Session, release_id: int, new: bool = False) -> dict[str, int]:
    """Per kind: a release's changes (``new``: only those it is the first to list)."""
    where = [MapChange.release_id == release_id]
    if new:
        where.append(MapChange.first_release_id == release_id)
    stmt = select(MapChange.kind, func.count()).where(*where).group_by(MapChange.kind)
    return {kind: int(n) for kind, n in session.execute(stmt)}


def changes_with_ids(session: Session, release_id: int) -> list[tuple[int, ChangeRow]]:
    """A release's changes with their row ids (``map_changes.id``), by tile and time."""
    cols = (MapChange.id, *(getattr(MapChange, c) for c in _CHANGE_COLUMNS))
    stmt = select(*cols).where(MapChange.release_id == release_id)
    stmt = stmt.order_by(MapChange.tile_ix, MapChange.tile_iy, MapChange.since_ns, MapChange.id)
    return [(int(row[0]), ChangeRow(*row[1:])) for row in session.execute(stmt)]


def get_change(session: Session, change_id: int) -> MapChange | None:
    return session.get(MapChange, change_id)


def add_review(session: Session, region_id: int, review: Review) -> ChangeReview:
    """Store one decision on a change."""
    i = review.identity
    row = ChangeReview(
        region_id=region_id,
        release_id=review.release_id,
        first_release_id=i.first_release_id,
        tile_ix=i.tile_ix,
        tile_iy=i.tile_iy,
        category=i.category,
        kind=i.kind,
        outline_wkb=review.outline_wkb,
        decision=review.decision.value,
        reviewer=review.reviewer,
        comment=review.comment,
        n_after=review.n_after,
        decided_at=review.decided_at,
    )
    session.add(row)
    session.flush()
    return row


def reviews_of_region(session: Session, region_id: int) -> list[Review]:
    """Every decision on a change of the region, oldest first."""
    stmt = select(ChangeReview).where(ChangeReview.region_id == region_id).order_by(ChangeReview.id)
    return [
        Review(
            ChangeIdentity(r.first_release_id, r.tile_ix, r.tile_iy, r.category, r.kind),
            Decision(r.decision),
            r.reviewer,
            r.comment,
            r.release_id,
            r.n_after,
            r.decided_at,
            r.outline_wkb,
        )
        for r in session.scalars(stmt)
    ]


def set_region_freshness(session: Session, region: Region, settings: dict[str, Any] | None) -> None:
    """Store a region's age rule (the settings that differ from the defaults; None: the defaults)."""
    region.freshness = settings or None
    session.flush()


def feature_counts(session: Session, release_id: int, provisional: bool = False) -> dict[str, int]:
    """Features per category of the release's map (``provisional``: of its provisional layer)."""
    stmt = (
        select(MapFeature.category, func.count())
        .where(MapFeature.release_id == release_id, MapFeature.provisional.is_(provisional))
        .group_by(MapFeature.category)
    )
    return {cat: int(n) for cat, n in session.execute(stmt)}


# ------------------------------------------------------------------- distributed alignment


def tour_keys(session: Session, region_id: int) -> list[tuple[int, str]]:
    """(pk, tour_id) of the region's tours, by tour_id (the parameter order of a run)."""
    stmt = select(Tour.id, Tour.tour_id).where(Tour.region_id == region_id).order_by(Tour.tour_id)
    return [(int(pk), str(tid)) for pk, tid in session.execute(stmt)]


def tours_with_alignment(session: Session, region_id: int, config_key: str) -> set[int]:
    """Pks of the region's tours whose alignment model for ``config_key`` is stored."""
    stmt = (
        select(AlignmentTour.tour_pk)
        .join(Tour, Tour.id == AlignmentTour.tour_pk)
        .where(Tour.region_id == region_id, AlignmentTour.config_key == config_key)
    )
    return set(session.scalars(stmt))


def tour_keys_by_pk(session: Session, tour_pks: Sequence[int]) -> dict[int, str]:
    """tour_id of each given tour pk."""
    out: dict[int, str] = {}
    for batch in _in_batches(tour_pks):
        out.update(
            (int(pk), str(tid)) for pk, tid in session.execute(select(Tour.id, Tour.tour_id).where(Tour.id.in_(batch)))
        )
    return out


def tour_records(session: Session, tour_pks: Sequence[int]) -> list[tuple[int, str]]:
    """(pk, raw record) of the given tours."""
    out: list[tuple[int, str]] = []
    for batch in _in_batches(tour_pks):
        out += [
            (int(pk), raw) for pk, raw in session.execute(select(Tour.id, Tour.raw_record).where(Tour.id.in_(batch)))
        ]
    return out


def replace_alignment_tour(
    session: Session,
    tour_pk: int,
    config_key: str,
    n_samples: int,
    payload: bytes,
    chunks: Iterable[tuple[int, int, int, int, bytes]],
) -> None:
    """Store a tour's alignment model and its chunks ``(cell_ix, cell_iy, n_samples, n_query,
    payload)``, replacing what a previous (e.g. interrupted) attempt stored."""
    for model in (AlignmentTour, AlignmentChunk):
        session.execute(delete(model).where(model.tour_pk == tour_pk, model.config_key == config_key))
    session.add(AlignmentTour(tour_pk=tour_pk, config_key=config_key, n_samples=n_samples, payload=payload))
    session.add_all(
        AlignmentChunk(
            tour_pk=tour_pk, config_key=config_key, cell_ix=ix, cell_iy=iy, n_samples=n, n_query=nq, payload=blob
        )
        for ix, iy, n, nq, blob in chunks
    )
    session.flush()


def alignment_tour_payloads(session: Session, config_key: str, tour_pks: Sequence[int]) -> dict[int, bytes]:
    out: dict[int, bytes] = {}
    for batch in _in_batches(tour_pks):
        stmt = select(AlignmentTour.tour_pk, AlignmentTour.payload).where(
            AlignmentTour.config_key == config_key, AlignmentTour.tour_pk.in_(batch)
        )
        out.update((int(pk), blob) for pk, blob in session.execute(stmt))
    return out


def query_cells_of_tours(session: Session, config_key: str, tour_pks: Sequence[int]) -> set[tuple[int, int]]:
    """Chunk cells holding query samples of the given tours."""
    out: set[tuple[int, int]] = set()
    for batch in _in_batches(tour_pks):
        stmt = (
            select(AlignmentChunk.cell_ix, AlignmentChunk.cell_iy)
            .where(
                AlignmentChunk.config_key == config_key, AlignmentChunk.n_query > 0, AlignmentChunk.tour_pk.in_(batch)
            )
            .distinct()
        )
        out.update((int(ix), int(iy)) for ix, iy in session.execute(stmt))
    return out


def chunks_in_area(
    session: Session, config_key: str, ix_range: tuple[int, int], iy_range: tuple[int, int]
) -> list[tuple[int, tuple[int, int], bytes]]:
    """(tour_pk, cell, payload) of every chunk whose cell lies in the inclusive index ranges."""
    stmt = select(AlignmentChunk.tour_pk, AlignmentChunk.cell_ix, AlignmentChunk.cell_iy, AlignmentChunk.payload).where(
        AlignmentChunk.config_key == config_key,
        AlignmentChunk.cell_ix.between(*ix_range),
        AlignmentChunk.cell_iy.between(*iy_range),
    )
    return [(int(pk), (int(ix), int(iy)), blob) for pk, ix, iy, blob in session.execute(stmt)]


def create_alignment_run(
    session: Session, region_id: int, config_key: str, config: dict[str, Any], tour_pks: Sequence[int]
) -> AlignmentRun:
    run = AlignmentRun(
        region_id=region_id,
        config_key=config_key,
        config=config,
        status="preparing",
        tours={"tour_pks": list(tour_pks)},
        blocks={"block_keys": []},
        stats={},
    )
    session.add(run)
    session.flush()
    return run


def latest_done_alignment_run(session: Session, region_id: int, before_id: int) -> AlignmentRun | None:
    stmt = (
        select(AlignmentRun)
        .where(AlignmentRun.region_id == region_id, AlignmentRun.status == "done", AlignmentRun.id < before_id)
        .order_by(AlignmentRun.id.desc())
        .limit(1)
    )
    return session.scalars(stmt).first()


def get_alignment_run(session: Session, run_id: int) -> AlignmentRun | None:
    return session.get(AlignmentRun, run_id)


def store_block_sums(session: Session, run_id: int, reduction: int, key: tuple[int, int], payload: bytes) -> None:
    """One block's sums of one pass; a retried task replaces its earlier row."""
    session.execute(
        delete(AlignmentBlockSums).where(
            AlignmentBlockSums.run_id == run_id,
            AlignmentBlockSums.reduction == reduction,
            AlignmentBlockSums.block_ix == key[0],
            AlignmentBlockSums.block_iy == key[1],
        )
    )
    session.add(
        AlignmentBlockSums(run_id=run_id, reduction=reduction, block_ix=key[0], block_iy=key[1], payload=payload)
    )
    session.flush()


def count_block_sums(session: Session, run_id: int, reduction: int) -> int:
    stmt = select(func.count()).where(AlignmentBlockSums.run_id == run_id, AlignmentBlockSums.reduction == reduction)
    return int(session.scalar(stmt) or 0)


def iter_block_sums(session: Session, run_id: int, reduction: int) -> Iterator[bytes]:
    """The pass's block sums, streamed (a server-side cursor where the driver has one)."""
    stmt = (
        select(AlignmentBlockSums.payload)
        .where(AlignmentBlockSums.run_id == run_id, AlignmentBlockSums.reduction == reduction)
        .order_by(AlignmentBlockSums.block_ix, AlignmentBlockSums.block_iy)
        .execution_options(yield_per=64)
    )
    yield from session.scalars(stmt)


def delete_block_sums(session: Session, run_id: int) -> None:
    session.execute(delete(AlignmentBlockSums).where(AlignmentBlockSums.run_id == run_id))


def pose_corrections_of(session: Session, tour_pks: Sequence[int]) -> dict[int, dict[str, Any] | None]:
    out: dict[int, dict[str, Any] | None] = {}
    for batch in _in_batches(tour_pks):
        rows = session.execute(select(Tour.id, Tour.pose_correction).where(Tour.id.in_(batch)))
        out.update((int(pk), c) for pk, c in rows)
    return out


def set_pose_corrections(session: Session, corrections: dict[int, dict[str, Any] | None]) -> None:
    """Store many tours' corrections by pk (``None``: no correction). A correction changes the
    inputs of the tiles the tour observes, so those are marked dirty (:func:`mark_dirty`)."""
    for pk, correction in corrections.items():
        session.execute(update(Tour).where(Tour.id == pk).values(pose_correction=correction))
    for batch in _in_batches(sorted(corrections)):
        observed = select(TourObservation.tile_pk).where(TourObservation.tour_pk.in_(batch))
        session.execute(
            update(Tile)
            .where(Tile.id.in_(observed))
            .values(state=TileState.DIRTY, input_version=Tile.input_version + 1)
            .execution_options(synchronize_session=False)
        )

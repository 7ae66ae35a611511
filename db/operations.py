"""Units of work of the service: each function is one or a few transactions combining the
plain pipeline functions with the queries. The Prefect flows call these, one per task.

Atomicity: a tour is ingested in one transaction (whole or not at all); a release's features
and its ``published`` status are written in one transaction, so readers see either the previous
release or the complete new one.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import Region, ReleaseKind
from pipeline.align.correction import PoseCorrection
from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import Category
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.timing import timed
from pipeline.core.tours import WorldTour, utc_ns, utc_text
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.registry import UntrustedModelError, model_is_trusted
from pipeline.ingest.element_checks import MAX_ID_LENGTH
from pipeline.ingest.errors import MAX_REASON_LENGTH, MAX_SOURCE_LENGTH, TourFormatError, escaped_text
from pipeline.ingest.limits import DEFAULT_LIMITS, InputLimits
from pipeline.ingest.reader import iter_tour_file
from pipeline.ingest.records import tour_content_sha256, tour_record
from pipeline.ingest.regions import (
    RegionSpec,
    assign_region,
    auto_region,
    check_crs,
    configured_region,
    no_region_reason,
    region_for_first_tour,
    tour_positions_deg,
)
from pipeline.raster.observations import tiles_of_tour
from pipeline.raster.payloads import (
    canonical_json,
    input_fingerprint,
    tile_payloads,
    world_tour_from_payload,
)
from pipeline.release.builder import AREA_TILES, FusedOutput, fuse_payloads
from pipeline.release.changes import change_rows
from pipeline.release.liveness import builder_gone, this_process
from pipeline.release.publish import (
    PublishPlan,
    area_update,
    incremental_read_box,
    plan_full_release,
    plan_incremental_release,
    release_stats,
)
from pipeline.release.publish import area_waves as plan_area_waves
from pipeline.release.publish import release_areas as plan_release_areas

T = TypeVar("T")

#: The name of a database's first region when ingest creates it (as every database before
#: migration 0004 named its only region); later auto-created regions are named after their UTM
#: zone (:func:`pipeline.ingest.regions.utm_zone_name`).
DEFAULT_REGION = "default"
#: The settings key of :func:`auto_create_regions` (default: on, today's behaviour).
AUTO_CREATE_REGIONS = "auto_create_regions"


def grid_of(region: Region) -> TileGrid:
    return TileGrid(region.crs, region.tile_size_m, region.resolution_m, region.halo_px)


def region_spec(region: Region) -> RegionSpec:
    return RegionSpec(
        region.name,
        region.crs,
        (region.lon_min_deg, region.lat_min_deg, region.lon_max_deg, region.lat_max_deg),
        region.auto_created,
    )


# ------------------------------------------------------------------------------ regions


def add_region(
    sessions: sessionmaker[Session],
    name: str,
    lonlat_bounds_deg: tuple[float, float, float, float],
    crs: str | None = None,
    grid: TileGrid | None = None,
) -> Region:
    """Configure a city: a region with an explicit lon/lat box (CRS default: its UTM zone).
    Raises ``ValueError`` for a bad box or CRS, or a name already taken."""
    spec = configured_region(name, lonlat_bounds_deg, crs)
    g = grid or TileGrid(spec.crs)
    with sessions.begin() as session:
        if q.get_region(session, name) is not None:
            raise ValueError(f"region {name!r} already exists")
        return q.create_region(
            session, spec.name, spec.crs, spec.lonlat_bounds_deg, g.tile_size_m, g.resolution_m, g.halo_px
        )


def list_regions(sessions: sessionmaker[Session]) -> list[Region]:
    with sessions() as session:
        return q.list_regions(session)


def region_names(sessions: sessionmaker[Session], only: str | None = None) -> list[str]:
    """The regions a release command works on: ``only`` (``ValueError`` if unknown), else all,
    in creation order."""
    names = [r.name for r in list_regions(sessions)]
    if only is None:
        return names
    if only not in names:
        raise ValueError(f"no region {only!r} (regions: {', '.join(names) or 'none yet'})")
    return [only]


def auto_create_regions(sessions: sessionmaker[Session]) -> bool:
    """Whether ingest creates a region for a tour that lies in none (else rejects the tour)."""
    with sessions() as session:
        return bool(q.get_setting(session, AUTO_CREATE_REGIONS, True))


def set_auto_create_regions(sessions: sessionmaker[Session], enabled: bool) -> None:
    with sessions.begin() as session:
        q.set_setting(session, AUTO_CREATE_REGIONS, enabled)


def set_region_freshness(
    sessions: sessionmaker[Session], name: str, overrides: Sequence[str], reset: bool = False
) -> FreshnessConfig:
    """Change a region's age rule by ``NAME=VALUE`` overrides (none: only show it; ``reset``: back
    to the defaults first). Stores the fields that differ from the defaults; returns the rule."""
    with sessions.begin() as session:
        region = q.get_region(session, name, lock=True)
        if region is None:
            raise ValueError(f"no region {name!r}")
        config = FreshnessConfig() if reset else freshness_of(region)
        config = config.with_overrides(list(overrides))
        if overrides or reset:
            defaults = FreshnessConfig().to_json()
            q.set_region_freshness(session, region, {k: v for k, v in config.to_json().items() if defaults[k] != v})
        return config


# ------------------------------------------------------------------------------- ingest


@dataclass(slots=True)
class IngestReport:
    """What one ingest did. ``dirty_tiles``: per region name, the (ix, iy) keys of its tiles whose
    inputs changed; ``regions_created``: the regions ingest created for tours that lay in none."""

    ingested: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    replaced: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    dirty_tiles: dict[str, set[tuple[int, int]]] = field(default_factory=dict)
    #: per region name: how many tours were added or replaced there
    changed_tours: dict[str, int] = field(default_factory=dict)
    regions_created: list[str] = field(default_factory=list)

    def merge(self, other: IngestReport) -> None:
        self.ingested += other.ingested
        self.unchanged += other.unchanged
        self.replaced += other.replaced
        self.rejected += other.rejected
        for name, keys in other.dirty_tiles.items():
            self.dirty_tiles.setdefault(name, set()).update(keys)
        for name, n in other.changed_tours.items():
            self.changed_tours[name] = self.changed_tours.get(name, 0) + n
        self.regions_created += other.regions_created


def _create_auto_region(
    sessions: sessionmaker[Session], lon_deg: float, lat_deg: float, crs: str | None
) -> tuple[Region, bool]:
    """The region for a tour that lay in none: (region, created). Re-read first, in the same
    transaction, so a region another ingest has just created is used instead of a second one."""
    with sessions.begin() as session:
        regions = q.list_regions(session)
        found = assign_region([[lon_deg, lat_deg]], [region_spec(r) for r in regions])
        if found is not None:
            return next(r for r in regions if r.name == found.name), False
        if not regions:  # the database's first region keeps the name it had before 0004
            spec = region_for_first_tour(DEFAULT_REGION, lon_deg, lat_deg, crs)
        else:
            spec = auto_region(lon_deg, lat_deg, [r.name for r in regions], crs)
        g = TileGrid(spec.crs)
        region = q.create_region(
            session,
            spec.name,
            spec.crs,
            spec.lonlat_bounds_deg,
            g.tile_size_m,
            g.resolution_m,
            g.halo_px,
            auto_created=True,
        )
        return region, True


def ingest_file(
    sessions: sessionmaker[Session],
    path: Path,
    *,
    replace: bool = False,
    crs: str | None = None,
    limits: InputLimits = DEFAULT_LIMITS,
) -> IngestReport:
    """Validate and store every tour of a file, one transaction per tour, each in its region
    (:func:`pipeline.ingest.regions.assign_region`). ``crs``: the CRS of a region this ingest
    creates (default: the tour's UTM zone); ``limits``: the plausibility limits
    (:mod:`pipeline.ingest.limits`).

    Every bad tour becomes one recorded rejection and the rest of the file still goes in: a
    format error, a tour that no region can take (no UTM zone beyond 84 deg N, say), a value the
    database refuses, the same tour committed by a concurrent ingest. Only a database that
    cannot be reached (or written) stops the file.
    """
    if crs is not None:
        check_crs(crs)  # a bad --crs is the caller's error, before any tour
    report = IngestReport()
    source = escaped_text(str(path), MAX_SOURCE_LENGTH)
    state = _IngestState(list_regions(sessions), auto_create_regions(sessions), limits)
    try:
        for item in iter_tour_file(path, limits):
            if isinstance(item, TourFormatError):
                _reject(sessions, source, str(item), item.tour_id, item.frame_index, item.element_index, report)
                continue
            regions_before = len(report.regions_created)
            try:
                region = _region_for(sessions, item, state, source, crs, report)
                if region is None:
                    continue
                report.merge(_ingest_tour_once_more_on_conflict(sessions, item, region, state, source, replace))
                continue
            except _TourRefusedError as exc:
                _reject(sessions, source, str(exc), item.tour_id, None, None, report)
            except (OperationalError, InterfaceError):
                raise  # the database is unreachable: no tour can go in; the task retries the file
            except Exception as exc:  # a value the database refuses, a CRS that cannot project it, ...
                reason = f"not accepted: {type(exc).__name__}: {str(getattr(exc, 'orig', None) or exc).strip()}"
                _reject(sessions, source, reason, item.tour_id, None, None, report)
            _drop_regions_left_empty(sessions, report, regions_before, state)
    except OSError as exc:
        _reject(sessions, source, f"cannot read file: {exc}", None, None, None, report)
    return report


def _drop_regions_left_empty(
    sessions: sessionmaker[Session], report: IngestReport, regions_before: int, state: _IngestState
) -> None:
    """A region created for a tour that was then refused holds nothing: drop it again (unless a
    concurrent ingest has put something in it meanwhile)."""
    created = report.regions_created[regions_before:]
    if not created:
        return
    for name in created:
        with sessions.begin() as session:
            dropped = q.delete_region_if_empty(session, name)
        if dropped:
            report.regions_created.remove(name)
    state.regions = list_regions(sessions)


@dataclass(slots=True)
class _IngestState:
    """What one file's ingest keeps between tours: the regions (re-read when one is created),
    whether ingest may create regions, and a projector per region."""

    regions: list[Region]
    auto: bool
    limits: InputLimits
    projectors: dict[str, Projector] = field(default_factory=dict)

    def projector(self, region: Region) -> Projector:
        return self.projectors.setdefault(region.name, Projector(region.crs))


def _region_for(
    sessions: sessionmaker[Session],
    tour: Any,
    state: _IngestState,
    source: str,
    crs: str | None,
    report: IngestReport,
) -> Region | None:
    """The tour's region, created if allowed; ``None`` (and a recorded rejection) if none takes it."""
    positions = tour_positions_deg(tour)
    try:
        state.limits.check_tour_extent(positions)
    except ValueError as exc:
        raise _TourRefusedError(str(exc)) from None
    specs = [region_spec(r) for r in state.regions]
    found = assign_region(positions, specs)
    if found is not None:
        return next(r for r in state.regions if r.name == found.name)
    if not (state.auto and len(positions)):
        _reject(sessions, source, no_region_reason(positions, specs), tour.tour_id, None, None, report)
        return None
    try:
        region, created = _create_auto_region(sessions, positions[0, 0], positions[0, 1], crs)
    except IntegrityError:  # another ingest created the same name meanwhile: use theirs
        region, created = _create_auto_region(sessions, positions[0, 0], positions[0, 1], crs)
    if created:
        report.regions_created.append(region.name)
    state.regions = list_regions(sessions)
    return region


def _ingest_tour_once_more_on_conflict(
    sessions: sessionmaker[Session], tour: Any, region: Region, state: _IngestState, source: str, replace: bool
) -> IngestReport:
    """:func:`_ingest_tour`, and once more if a concurrent ingest committed the same ``tour_id``
    between our read and our insert: the second try sees their row (unchanged, or a conflict)."""
    try:
        return _ingest_tour(sessions, tour, region, state.projector(region), source, replace, state.limits)
    except IntegrityError:
        return _ingest_tour(sessions, tour, region, state.projector(region), source, replace, state.limits)


class _TourRefusedError(ValueError):
    """A valid tour that ingest refuses after projecting it; raised inside the tour's
    transaction, so that nothing of it (a replaced tour's deletion included) is committed."""


def _reject(
    sessions: sessionmaker[Session],
    source: str,
    reason: str,
    tour_id: str | None,
    frame_index: int | None,
    element_index: int | None,
    report: IngestReport,
) -> None:
    """Record one rejection; its texts are cut and escaped (the input they quote may be huge or
    hold characters no database stores)."""
    with sessions.begin() as session:
        q.record_rejection(
            session,
            escaped_text(source, MAX_SOURCE_LENGTH),
            escaped_text(reason, MAX_REASON_LENGTH),
            None if tour_id is None else escaped_text(tour_id, MAX_ID_LENGTH),
            frame_index,
            element_index,
        )
    report.rejected.append(tour_id or source)


def _ingest_tour(
    sessions: sessionmaker[Session],
    tour: Any,
    region: Region,
    projector: Projector,
    source: str,
    replace: bool,
    limits: InputLimits,
) -> IngestReport:
    report = IngestReport()
    record = tour_record(tour)
    sha = tour_content_sha256(record)
    grid = grid_of(region)
    with sessions.begin() as session:
        existing = q.find_tour(session, tour.tour_id)
        stale_tiles: list[int] = []
        if existing is not None:
            if existing.content_sha256 == sha:
                report.unchanged.append(tour.tour_id)
                return report
            if not replace:
                q.record_rejection(
                    session,
                    source,
                    f"tour {tour.tour_id!r} already ingested with different content (sha256 "
                    f"{existing.content_sha256[:12]}..., new {sha[:12]}...); use --replace to supersede it",
                    tour.tour_id,
                )
                report.rejected.append(tour.tour_id)
                return report
            stale_tiles = q.delete_tour(session, existing)
            if existing.region_id != region.id:  # the old tour's tiles are another region's
                old = q.get_region_by_id(session, existing.region_id)
                q.mark_dirty(session, stale_tiles)
                stale_keys = {(t.ix, t.iy) for t in q.tiles_by_ids(session, stale_tiles)}
                if old is not None and stale_keys:
                    report.dirty_tiles.setdefault(old.name, set()).update(stale_keys)
                stale_tiles = []
            report.replaced.append(tour.tour_id)
        with timed("projection"):
            wt = project_to_world(tour, projector)
        with timed("tiling"):
            keys = tiles_of_tour(wt, grid)
            try:
                limits.check_tiles(len(keys))
            except ValueError as exc:
                raise _TourRefusedError(str(exc)) from None
            payloads = tile_payloads(wt, grid, keys)
        if not payloads:
            raise _TourRefusedError("the tour falls in no tile of the region")
        row = q.add_tour(
            session,
            tour_id=tour.tour_id,
            vehicle_id=tour.vehicle_id,
            started_at=tour.started_at,
            content_sha256=sha,
            raw_record=json.dumps(record, separators=(",", ":")),
            region_id=region.id,
            crs=region.crs,
            n_frames=len(getattr(tour, "frames", ())),
            n_elements=len(wt.elements),
            source_file=source,
        )
        tiles = q.upsert_tiles(session, region, [(k.ix, k.iy) for k in payloads])
        for key, payload in payloads.items():
            q.add_observation(session, row, tiles[(key.ix, key.iy)], len(payload["elements"]), payload)
        q.mark_dirty(session, [t.id for t in tiles.values()] + stale_tiles)
        report.dirty_tiles.setdefault(region.name, set()).update(tiles)
        report.changed_tours[region.name] = report.changed_tours.get(region.name, 0) + 1
        if existing is None:
            report.ingested.append(tour.tour_id)
    return report


# ------------------------------------------------------------------------------- fusion


@dataclass(frozen=True, slots=True)
class TileJob:
    """A tile a release fuses; ``input_version``: its inputs' version when the release was planned
    (:func:`db.queries.mark_clean` keeps a tile dirty whose inputs changed since)."""

    tile_id: int
    key: TileKey
    input_version: int


def freshness_of(region: Region) -> FreshnessConfig:
    """The region's age rule (its stored settings over the defaults)."""
    return FreshnessConfig.from_json(region.freshness)


def fusion_key(method_key: str, freshness: FreshnessConfig) -> str:
    """A tile fusion's cache key in a region: the method's, and the region's age rule."""
    return f"{method_key}|age:{freshness.digest()}"


def plan_tiles(
    sessions: sessionmaker[Session], region_name: str, incremental: bool
) -> tuple[list[TileJob], list[TileJob]]:
    """(tiles to fuse, tiles whose features change). Full: every observed tile, twice.
    Incremental: the dirty tiles, plus their 8 neighbours among observed tiles for stitching."""
    with sessions() as session:
        region = q.get_region(session, region_name)
        if region is None:
            return [], []
        if not incremental:
            tiles = q.tiles_with_observations(session, region.id)
            jobs = [TileJob(t.id, TileKey(t.crs, t.ix, t.iy), t.input_version) for t in tiles]
            return jobs, jobs
        dirty = q.dirty_tiles(session, region.id)
        dirty_keys = {(t.ix, t.iy) for t in dirty}
        around = {(ix + dx, iy + dy) for ix, iy in dirty_keys for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
        tiles = q.tiles_by_keys(session, region.id, around)
        jobs = [TileJob(t.id, TileKey(t.crs, t.ix, t.iy), t.input_version) for t in tiles]
        changed = [j for j in jobs if (j.key.ix, j.key.iy) in dirty_keys]
        return jobs, changed


def fuse_tile_batch(
    sessions: sessionmaker[Session],
    region_name: str,
    jobs: Sequence[TileJob],
    method: FusionMethod,
    method_key: str,
) -> dict[str, int]:
    """Fuse the tiles not yet fused for their current inputs and this method; cache the results."""
    with timed("database"), sessions() as session:
        region = q.get_region(session, region_name)
        assert region is not None
        grid = grid_of(region)
        freshness = freshness_of(region)
        key = fusion_key(method_key, freshness)
        fingerprints = tile_fingerprints(session, [j.tile_id for j in jobs])
        cached = q.cached_fusion_tiles(session, list(fingerprints.items()), key)
        todo = [j for j in jobs if j.tile_id not in cached]
        obs = tile_inputs(session, [j.tile_id for j in todo], grid.crs)  # payloads of those only
    tiles = [(j.key, [wt for _, _, wt in obs[j.tile_id]]) for j in todo]
    payloads = fuse_payloads(tiles, grid, method, freshness) if tiles else []
    with timed("database"), sessions.begin() as session:
        for job, payload in zip(todo, payloads, strict=True):
            q.store_fusion(session, job.tile_id, fingerprints[job.tile_id], key, payload)
        for job in jobs:
            q.set_fingerprint(session, job.tile_id, fingerprints[job.tile_id])
    return {"fused": len(todo), "cached": len(jobs) - len(todo)}


# ------------------------------------------------------------------------------ releases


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
            if not model_is_trusted(model["sha256"], q.approved_model_hashes(session)):
                raise UntrustedModelError(
                    f"model {model['name']} (sha256 {model['sha256']}) is neither pinned in this package nor"
                    " approved in this database (gnmap models approve PATH): no release is started with it"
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


def publish_features(
    sessions: sessionmaker[Session],
    region_name: str,
    release_id: int,
    jobs: Sequence[TileJob],
    changed: Sequence[TileJob],
    method_key: str,
    stats: dict[str, Any],
    thresholds: Mapping[Category, float] | None = None,
) -> dict[str, Any]:
    """Write a release's features (:mod:`pipeline.release.publish`) and publish it, in ONE transaction.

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
        if release.kind is ReleaseKind.INCREMENTAL and parent is not None:
            near_box = incremental_read_box(grid, list(new_tiles))
            near = q.features_near(session, parent.id, near_box)
            copied_in_db = q.copy_features_not_near(session, parent.id, release.id, near_box)
            plan = plan_incremental_release(new_tiles, grid, near)
            refused = {(k.ix, k.iy) for k in new_tiles}  # the other tiles' changes stay as they were
            q.add_changes(session, release.id, [r for r in parent_changes if r.tile not in refused])
        else:
            previous = q.features_of_release(session, parent.id) if parent is not None else []
            plan = plan_full_release(new_tiles, grid, previous)
        q.add_features(session, release.id, plan.rows(thresholds or {}))
        tile_changes = [c for f in fused.values() for c in f.changes]
        q.add_changes(session, release.id, change_rows(tile_changes, release.id, parent_changes))
        counts = q.feature_counts(session, release.id)
        q.mark_clean(session, [(j.tile_id, j.input_version) for j in changed])
        full_stats = release_stats(
            stats,
            plan,
            counts,
            provisional=q.feature_counts(session, release.id, provisional=True),
            copied_in_db=copied_in_db,
            tiles_changed=len(changed),
            tiles_fused_or_cached=len(jobs),
            seconds=time.perf_counter() - t0,
        )
        full_stats |= _change_stats(session, release.id)
        q.publish_release(session, release, full_stats)
    return full_stats


def _change_stats(session: Session, release_id: int) -> dict[str, Any]:
    """A release's changes per kind, and those it is the first to list."""
    return {"changes": q.change_counts(session, release_id), "new_changes": q.change_counts(session, release_id, True)}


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
) -> dict[str, int]:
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
) -> dict[str, int]:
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
        update = area_update(
            fused,
            grid,
            release.id,
            building_near=q.features_near(session, release.id, box),
            parent_near=parent_near,
            taken_ids=q.feature_ids_in_release(session, release.id, [r.feature_id for r in parent_near]),
            parent_changes=q.changes_of_release(session, release.parent_id, tiles) if release.parent_id else [],
            thresholds=thresholds,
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
        return {"tiles": len(area), "replaced": len(update.replaced), "fresh": update.n_fresh}


def finish_full_release(
    sessions: sessionmaker[Session],
    region_name: str,
    release_id: int,
    jobs: Sequence[TileJob],
    stats: dict[str, Any],
    seconds_areas: float,
) -> dict[str, Any]:
    """Publish a full release whose areas are all written (:func:`publish_area`): its tiles are
    marked clean and its status flips to ``published`` in one transaction, under the region's lock;
    its parent becomes the latest published release then (ids were matched to the one at start)."""
    t0 = time.perf_counter()
    with sessions.begin() as session:
        region = q.get_region(session, region_name, lock=True)  # serialises concurrent publishers
        assert region is not None
        release = q.get_release(session, release_id)
        assert release is not None and release.region_id == region.id
        parent = q.latest_published_release(session, region.id)
        release.parent_id = parent.id if parent is not None else None
        counts = q.feature_counts(session, release.id)
        q.mark_clean(session, [(j.tile_id, j.input_version) for j in jobs])
        full_stats = release_stats(
            stats,
            PublishPlan((), ()),
            counts,
            provisional=q.feature_counts(session, release.id, provisional=True),
            copied_in_db=0,
            tiles_changed=len(jobs),
            tiles_fused_or_cached=len(jobs),
            seconds=seconds_areas + time.perf_counter() - t0,
        )
        full_stats["seconds_publish_finish"] = round(time.perf_counter() - t0, 3)
        full_stats |= _change_stats(session, release.id)
        q.publish_release(session, release, full_stats)
    return full_stats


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


def _effective_sha(sha: str, correction: dict[str, Any] | None) -> str:
    """A tour's input hash: its content sha256, combined with its pose correction when it has one."""
    if correction is None:
        return sha
    return hashlib.sha256(f"{sha}|{canonical_json(correction)}".encode()).hexdigest()


def tile_fingerprints(session: Session, tile_ids: Sequence[int]) -> dict[int, str]:
    """Per tile: the input fingerprint of its current observations (no payload is read)."""
    memo: dict[str, str] = {}
    out: dict[int, str] = {}
    for tile_id, rows in q.observation_keys_of_tiles(session, tile_ids).items():
        pairs = []
        for tour_id, sha, correction in rows:
            if tour_id not in memo:
                memo[tour_id] = _effective_sha(sha, correction)
            pairs.append((tour_id, memo[tour_id]))
        out[tile_id] = input_fingerprint(pairs)
    return out


def tile_inputs(session: Session, tile_ids: Sequence[int], crs: str) -> dict[int, list[tuple[str, str, WorldTour]]]:
    """Per tile: (tour_id, effective input hash, the tour's observation there, pose-corrected).

    The effective hash is the tour's content sha256, combined with its pose correction when it
    has one, so a new correction changes the tile's input fingerprint and forces a re-fusion.
    """
    corrections: dict[str, tuple[str, PoseCorrection | None]] = {}
    out: dict[int, list[tuple[str, str, WorldTour]]] = {}
    for tile_id, rows in q.observations_of_tiles(session, tile_ids).items():
        items = []
        for tour_id, sha, payload, correction, started_at in rows:
            if tour_id not in corrections:  # once per tour, not per tile
                pose = PoseCorrection.from_dict(correction) if correction is not None else None
                corrections[tour_id] = (_effective_sha(sha, correction), pose)
            effective, pose = corrections[tour_id]
            wt = world_tour_from_payload(tour_id, crs, payload, utc_ns(started_at))
            if pose is not None:
                wt = pose.apply_to_tour(wt)
            items.append((tour_id, effective, wt))
        out[tile_id] = items
    return out


def batched(items: Sequence[T], size: int) -> Iterable[list[T]]:
    """Consecutive slices of ``items`` of at most ``size``."""
    for start in range(0, len(items), size):
        yield list(items[start : start + size])

"""Ingest of tour files: every tour validated, projected, split into its tiles' payloads and stored
in its region, one transaction per tour (whole or not at all); every bad tour is one recorded
rejection and the rest of the file still goes in.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import Region, RejectedInput
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid
from pipeline.core.timing import timed
from pipeline.ingest.element_checks import MAX_ID_LENGTH
from pipeline.ingest.errors import MAX_REASON_LENGTH, MAX_SOURCE_LENGTH, TourFormatError, escaped_text
from pipeline.ingest.limits import DEFAULT_LIMITS, InputLimits
from pipeline.ingest.reader import iter_tour_file
from pipeline.ingest.records import observation_sha256, tour_content_sha256, tour_record
from pipeline.ingest.regions import (
    assign_region,
    auto_region,
    check_crs,
    no_region_reason,
    region_for_first_tour,
    tour_positions_deg,
)
from pipeline.raster.observations import tiles_of_tour
from pipeline.raster.payloads import tile_payloads
from service.regions import DEFAULT_REGION, auto_create_regions, grid_of, list_regions, region_spec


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
            except _TourDeclinedError as exc:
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
    sessions: sessionmaker[Session], tour: Any, state: _IngestState, source: str, crs: str | None, report: IngestReport
) -> Region | None:
    """The tour's region, created if allowed; ``None`` (and a recorded rejection) if none takes it."""
    positions = tour_positions_deg(tour)
    try:
        state.limits.check_tour_extent(positions)
    except ValueError as exc:
        raise _TourDeclinedError(str(exc)) from None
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


class _TourDeclinedError(ValueError):
    """A valid tour that ingest refuses after projecting it; raised inside the tour's
    transaction, so that nothing of it (a replaced tour's deletion included) is committed."""


def reject_file(sessions: sessionmaker[Session], source: str, reason: str) -> None:
    """Record a whole input refused before it was read (e.g. a file name that is not UTF-8,
    which no flow run can carry as a parameter)."""
    _reject(sessions, source, reason, None, None, None, IngestReport())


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
    observed = observation_sha256(record)
    grid = grid_of(region)
    with sessions.begin() as session:
        existing = q.find_tour(session, tour.tour_id)
        stale_tiles: list[int] = []
        twin = q.find_tour_by_observation(session, observed)
        if twin is not None and twin.tour_id != tour.tour_id:
            q.record_rejection(
                session,
                source,
                f"tour {tour.tour_id!r} is a duplicate of tour {twin.tour_id!r} (the same vehicle, start time and"
                " content under another id): counted once",
                tour.tour_id,
            )
            report.rejected.append(tour.tour_id)
            return report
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
                raise _TourDeclinedError(str(exc)) from None
            payloads = tile_payloads(wt, grid, keys)
        if not payloads:
            raise _TourDeclinedError("the tour falls in no tile of the region")
        row = q.add_tour(
            session,
            tour_id=tour.tour_id,
            vehicle_id=tour.vehicle_id,
            started_at=tour.started_at,
            content_sha256=sha,
            observation_sha256=observed,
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


def recent_rejections(sessions: sessionmaker[Session], last: int) -> list[RejectedInput]:
    """The newest ``last`` rejected inputs, newest last."""
    with sessions() as session:
        return q.rejections(session, last=last)


def stored_tours(sessions: sessionmaker[Session]) -> int:
    """How many tours the database holds (every region)."""
    with sessions() as session:
        return q.count_tours(session)

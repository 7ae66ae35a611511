"""What a new map release contains: the fused tiles' outputs and the parent release -> the rows to
write (region CRS metres). Plain code; :func:`service.releases.publish_features` reads the inputs and
writes the rows and the stats in one transaction.

* Full release (:func:`plan_full_release`): every tile's fused (halo) output is stitched into one
  layer (:func:`pipeline.release.stitch.stitch_tiles`).
* Full release by area (:func:`release_areas`, :func:`plan_release_area`): the same, one area of
  tiles at a time, each stitched against the features the release already holds near it (read
  by bounding box), so memory holds one area, not the city. :func:`area_waves` orders the areas
  in four waves of areas far enough apart to be stitched at the same time.
* Incremental release (:func:`plan_incremental_release`): only the parent's features within
  :func:`incremental_read_box` of the re-fused tiles are read; those
  :func:`pipeline.release.stitch.stitch_incremental` keeps are copied as they are (same row), the others are
  re-stitched with the new outputs. The parent's features outside the box cannot change and are
  copied inside the database, so the cost does not grow with the city.

New and re-stitched features keep the id of the parent feature they match
(:func:`pipeline.release.feature_ids.assign_feature_ids`). A plan leaves open which features are
provisional: :meth:`PublishPlan.rows` decides it with the method's publish thresholds
(:mod:`pipeline.fusion.confidence`): a feature whose confidence is below its category's threshold
goes to the release's provisional layer instead of the map.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import shapely

from pipeline.core.elements import Category, MapElement, element_geometry
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.timing import timed
from pipeline.fusion.confidence import is_kept, is_published
from pipeline.release.changes import ChangeRow, change_rows, changed_area
from pipeline.release.feature_ids import IdMatchConfig, identify
from pipeline.release.reviews import ReviewIndex, honour_rejections, standing_rejections
from pipeline.release.stitch import StitchConfig, StitchedFeature, stitch_incremental, stitch_tiles

if TYPE_CHECKING:
    from pipeline.release.builder import FusedOutput


@dataclass(frozen=True, slots=True)
class FeatureRow:
    """One feature of a release as stored (a ``map_features`` row without ``release_id``).

    Attributes:
        feature_id: stable id (:mod:`pipeline.release.feature_ids`).
        category: :class:`pipeline.core.elements.Category` value.
        geometry_wkb: the geometry in the release CRS (metres), WKB.
        tile_ix, tile_iy: the anchor tile (the smallest key among the tiles it spans).
        n_tours: tours that drew it (the most over its per-tile pieces,
            :mod:`pipeline.fusion.evidence`; before migration 0009, the most tours observing one
            of the tiles it spans).
        confidence: the element's score: calibrated where the method has a confidence model.
        min_x_m, min_y_m, max_x_m, max_y_m: bounding box, release CRS metres (``None`` only in rows
            written before migration 0002).
        n_sensed: tours whose footprint covered it, drawn or not (0 in rows before migration 0009).
        provisional: below its category's publish threshold: in the provisional layer, not the map.
    """

    feature_id: str
    category: str
    geometry_wkb: bytes
    tile_ix: int
    tile_iy: int
    n_tours: int
    confidence: float
    min_x_m: float | None
    min_y_m: float | None
    max_x_m: float | None
    max_y_m: float | None
    n_sensed: int = 0
    provisional: bool = False

    def in_release(self, thresholds: Mapping[Category, float]) -> bool:
        """Whether a release with publish rule ``thresholds`` keeps this row in either layer
        (:func:`pipeline.fusion.confidence.is_kept`)."""
        return is_kept(self.confidence, thresholds)

    def element(self) -> MapElement:
        """The feature as a map element in the release CRS (a crossing's outline without its
        repeated closing vertex, as stitching makes it)."""
        geom = shapely.from_wkb(self.geometry_wkb)
        coords = shapely.get_coordinates(geom.exterior if isinstance(geom, shapely.Polygon) else geom)
        if isinstance(geom, shapely.Polygon):
            coords = coords[:-1]
        return MapElement(Category(self.category), coords, self.confidence, self.n_tours, self.n_sensed)


def feature_row(feature_id: str, feature: StitchedFeature, thresholds: Mapping[Category, float]) -> FeatureRow:
    """The row of a stitched feature; provisional when its confidence is below its category's
    entry of ``thresholds`` (a category missing from it publishes everything)."""
    anchor = min(feature.tiles)
    e = feature.element
    geom = element_geometry(feature.element)
    x0, y0, x1, y1 = (float(v) for v in shapely.bounds(geom))
    return FeatureRow(
        feature_id=feature_id,
        category=feature.element.category.value,
        geometry_wkb=shapely.to_wkb(geom),
        tile_ix=anchor.ix,
        tile_iy=anchor.iy,
        n_tours=int(e.n_tours),
        confidence=float(e.score),
        min_x_m=x0,
        min_y_m=y0,
        max_x_m=x1,
        max_y_m=y1,
        n_sensed=int(e.n_sensed),
        provisional=not is_published(e, thresholds),
    )


@dataclass(frozen=True, slots=True)
class PublishPlan:
    """The features of a new release.

    Attributes:
        kept: parent rows that go into the release unchanged (same id, geometry and counts).
        fresh: (feature id, feature) of every stitched or re-stitched feature.
    """

    kept: tuple[FeatureRow, ...]
    fresh: tuple[tuple[str, StitchedFeature], ...]

    def rows(self, thresholds: Mapping[Category, float]) -> list[FeatureRow]:
        """The rows to write: the kept ones (as they were), then the fresh ones (``thresholds``
        as in :func:`feature_row`) but those below the confidence floor
        (:func:`pipeline.fusion.confidence.is_kept`): this is the whole release (an area's rows
        are filtered when the release is finished, since later areas stitch against them)."""
        fresh = (feature_row(fid, f, thresholds) for fid, f in self.fresh)
        return [*self.kept, *(r for r in fresh if r.in_release(thresholds))]


def plan_full_release(
    new_tiles: Mapping[TileKey, Sequence[MapElement]],
    grid: TileGrid,
    parent: Sequence[FeatureRow],
    stitch_config: StitchConfig | None = None,
    id_config: IdMatchConfig | None = None,
    changed: shapely.Geometry | None = None,
) -> PublishPlan:
    """Stitch every tile's fused output (CRS metres) into one layer; features matching one of the
    ``parent`` release's (all its rows; none for a first release) keep its id, and its geometry
    unless they moved or ``changed`` (where the world changed) meets them
    (:func:`pipeline.release.feature_ids.keep_unchanged_geometry`)."""
    previous = [(r.feature_id, r.element()) for r in parent]
    with timed("stitching"):
        named = identify(stitch_tiles(new_tiles, grid, stitch_config), previous, changed, id_config)
    return PublishPlan((), tuple(named))


def plan_incremental_release(
    new_tiles: Mapping[TileKey, Sequence[MapElement]],
    grid: TileGrid,
    parent_near: Sequence[FeatureRow],
    stitch_config: StitchConfig | None = None,
    id_config: IdMatchConfig | None = None,
    changed: shapely.Geometry | None = None,
) -> PublishPlan:
    """Re-stitch around the re-fused tiles ``new_tiles`` (their new outputs, CRS metres); ids and
    geometry are kept as by :func:`plan_full_release`.

    ``parent_near``: the parent's rows within :func:`incremental_read_box` of those tiles (the
    parent's other features are copied as they are, by the caller). Those that
    :func:`pipeline.release.stitch.stitch_incremental` keeps are kept rows; the re-stitched features take
    the ids of the remaining ones they match.
    """
    with timed("stitching"):
        elements = [r.element() for r in parent_near]  # decoded once: stitched, then id candidates
        kept, fresh = _restitch(new_tiles, grid, parent_near, elements, stitch_config)
        used = {r.feature_id for r in kept}
        candidates = [(r.feature_id, e) for r, e in zip(parent_near, elements, strict=True) if r.feature_id not in used]
        named = identify(fresh, candidates, changed, id_config)
    return PublishPlan(kept, tuple(named))


def _restitch(
    new_tiles: Mapping[TileKey, Sequence[MapElement]],
    grid: TileGrid,
    rows: Sequence[FeatureRow],
    elements: Sequence[MapElement],
    stitch_config: StitchConfig | None,
) -> tuple[tuple[FeatureRow, ...], list[StitchedFeature]]:
    """:func:`pipeline.release.stitch.stitch_incremental` of existing rows (``elements``: their
    geometry) with new tile outputs: (the rows it keeps as they are, the features it stitched anew)."""
    previous = [StitchedFeature(e, frozenset(grid.keys_near_elements([e])), 1) for e in elements]
    stitched = stitch_incremental(previous, new_tiles, grid, stitch_config)
    row_of = {id(f): r for f, r in zip(previous, rows, strict=True)}
    kept = tuple(row_of[id(f)] for f in stitched if id(f) in row_of)
    return kept, [f for f in stitched if id(f) not in row_of]


@dataclass(frozen=True, slots=True)
class AreaPlan:
    """What one area changes in a release being built by area.

    Attributes:
        replaced: feature ids of the release's rows near the area that the area's stitching
            rebuilt (to delete; their successors are among ``fresh``).
        fresh: (feature id, feature) of every feature stitched or re-stitched here.
    """

    replaced: tuple[str, ...]
    fresh: tuple[tuple[str, StitchedFeature], ...]

    def rows(self, thresholds: Mapping[Category, float]) -> list[FeatureRow]:
        return [feature_row(fid, f, thresholds) for fid, f in self.fresh]


def release_areas(keys: Collection[TileKey], area_tiles: int) -> list[list[TileKey]]:
    """The tiles grouped into square areas of ``area_tiles`` x ``area_tiles`` tiles, in sweep
    order (row of areas by row), each area's keys sorted."""
    if area_tiles < 1:
        raise ValueError("area_tiles must be >= 1")
    areas: dict[tuple[int, int], list[TileKey]] = {}
    for k in keys:
        areas.setdefault((k.iy // area_tiles, k.ix // area_tiles), []).append(k)
    return [sorted(areas[a], key=lambda k: (k.ix, k.iy)) for a in sorted(areas)]


def area_waves(keys: Collection[TileKey], area_tiles: int) -> list[list[list[TileKey]]]:
    """:func:`release_areas` in four waves by the parity of the area's column and row (a 2 x 2
    checkerboard), each wave's areas in sweep order; empty waves are left out.

    Two areas of one wave are at least one area (``area_tiles`` tiles) apart, while an area reads
    the release's rows only within the stitching snap distance (+1 m) of its tiles
    (:func:`incremental_read_box`), so the areas of a wave can be stitched concurrently. Only a
    feature longer than an area can lie near two of them; a writer then detects that the rows it
    read have changed (:func:`service.releases.publish_area`) and that area is stitched again.
    """
    by_parity: dict[tuple[int, int], list[list[TileKey]]] = {}
    for area in release_areas(keys, area_tiles):
        ax, ay = area[0].ix // area_tiles, area[0].iy // area_tiles
        by_parity.setdefault((ay % 2, ax % 2), []).append(area)
    return [by_parity[p] for p in sorted(by_parity)]


def plan_release_area(
    new_tiles: Mapping[TileKey, Sequence[MapElement]],
    grid: TileGrid,
    building_near: Sequence[FeatureRow],
    parent_near: Sequence[FeatureRow],
    taken_ids: Collection[str],
    stitch_config: StitchConfig | None = None,
    id_config: IdMatchConfig | None = None,
    changed: shapely.Geometry | None = None,
) -> AreaPlan:
    """Stitch one area's fused tiles into a release being built area by area.

    ``building_near``: the release's rows (from earlier areas) within :func:`incremental_read_box`
    of the area; :func:`pipeline.release.stitch.stitch_incremental` keeps those that cannot touch
    it and rebuilds the others together with the area's outputs (so a line crossing the area
    border becomes one feature again). ``parent_near``: the parent release's rows in the same box;
    fresh features take the id of the one they match, among those not held by a row of the release
    that stays (``taken_ids``: ids of the release's rows, at least those among ``parent_near``).
    """
    with timed("stitching"):
        kept_rows, fresh = _restitch(
            new_tiles, grid, building_near, [r.element() for r in building_near], stitch_config
        )
        kept = {r.feature_id for r in kept_rows}
        replaced = tuple(r.feature_id for r in building_near if r.feature_id not in kept)
        held = set(taken_ids) - set(replaced)
        candidates = [(r.feature_id, r.element()) for r in parent_near if r.feature_id not in held]
        named = identify(fresh, candidates, changed, id_config)
    clash = held.intersection(fid for fid, _ in named)
    if clash:
        raise ValueError(f"feature id {sorted(clash)[0]} would be used twice in the release")
    return AreaPlan(replaced, tuple(named))


@dataclass(frozen=True, slots=True)
class AreaUpdate:
    """What publishing one area does to a release being built: rows to delete (``replaced``, by
    feature id), rows to write, and the area's tiles' changes of the world (replacing any the
    release lists for those tiles)."""

    replaced: tuple[str, ...]
    rows: list[FeatureRow]
    changes: list[ChangeRow]
    n_fresh: int


def area_update(
    fused: Mapping[TileKey, FusedOutput],
    grid: TileGrid,
    release_id: int,
    *,
    building_near: Sequence[FeatureRow],
    parent_near: Sequence[FeatureRow],
    taken_ids: Collection[str],
    parent_changes: Sequence[ChangeRow],
    thresholds: Mapping[Category, float],
    stitch_config: StitchConfig | None = None,
    id_config: IdMatchConfig | None = None,
    reviews: ReviewIndex | None = None,
    before_changes: Sequence[FeatureRow] = (),
) -> AreaUpdate:
    """One publication area of a full release: :func:`plan_release_area` of the area's fused
    tiles, its rows with ``thresholds`` (:meth:`AreaPlan.rows`) and its change rows
    (:func:`pipeline.release.changes.change_rows`; ``parent_changes``: the parent's rows of the
    area's tiles). ``building_near``, ``parent_near``: the release's and its parent's rows within
    :func:`incremental_read_box` of the area (:func:`features_near`); ``reviews``: mappers'
    decisions (the map before the change is kept where they rejected it,
    :func:`pipeline.release.reviews.honour_rejections`; ``before_changes``: the rows near the area of
    the releases before the rejected changes were first listed, where the parent no longer has
    them). The service
    (:func:`service.releases.publish_area`) and the in-memory builder
    (:func:`pipeline.release.builder.build_full_release`) both publish through this."""
    new_tiles = {k: f.elements for k, f in fused.items()}
    tile_changes = [c for f in fused.values() for c in f.changes]
    changes = change_rows(tile_changes, release_id, parent_changes)
    rejected = standing_rejections(changes, reviews)
    # a change the test claims moves geometry by more than the keeping tolerance anyway (moves
    # under aside_within_m are not claimed); the area's own changes stop the keeping outright,
    # but for those a mapper rejected
    changed = changed_area(c for c in changes if c not in rejected)
    plan = plan_release_area(new_tiles, grid, building_near, parent_near, taken_ids, stitch_config, id_config, changed)
    held = set(taken_ids) - set(plan.replaced)
    rows = honour_rejections(plan.rows(thresholds), [*parent_near, *before_changes], rejected, held)
    return AreaUpdate(plan.replaced, rows, changes, len(plan.fresh))


def features_near(rows: Iterable[FeatureRow], bounds_m: tuple[float, float, float, float]) -> list[FeatureRow]:
    """The rows whose bounding box meets ``bounds_m`` (x0, y0, x1, y1; CRS metres), or that have
    none, by feature id: what :func:`db.queries.features_near` reads from a release's rows."""
    x0, y0, x1, y1 = bounds_m
    near = [
        r
        for r in rows
        if r.min_x_m is None or (r.min_x_m <= x1 and r.max_x_m >= x0 and r.min_y_m <= y1 and r.max_y_m >= y0)  # type: ignore[operator]
    ]
    return sorted(near, key=lambda r: r.feature_id)


def incremental_read_box(
    grid: TileGrid, updated: Collection[TileKey], stitch_config: StitchConfig | None = None
) -> tuple[float, float, float, float]:
    """Box (x0, y0, x1, y1, CRS metres) around the re-fused tiles, widened by more than the
    stitching snap distance, that contains every parent feature
    :func:`pipeline.release.stitch.stitch_incremental` may touch. ``updated`` (the re-fused tiles) must not be empty."""
    return grid.owned_bounds_of(updated, (stitch_config or StitchConfig()).snap_distance_m + 1.0)

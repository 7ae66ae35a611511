"""What the onboard model perceives: the ground truth in range, tour-level perception (detection,
confusion, smooth displacement), ghosts, and the per-frame output in each frame's ego frame."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.ops import substring

from pipeline.core.elements import Category, FloatArray, MapElement, closed_ring
from pipeline.core.geometry import (
    Affine2D,
    cumulative_length,
    grouped_arc_length,
    grouped_cumulative_length,
    grouped_densify,
    grouped_resample,
    points_at,
)
from pipeline.core.tours import SensorRange
from pipeline.ingest.gnmap_tour import MAX_POINT_RANGE_M
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.error_processes import N_FEATURES
from pipeline.sim.maps.road_map import RoadMap

#: Source index of a ghost (false positive) in :attr:`~pipeline.sim.simulate.SimulatedTour.frame_sources`.
GHOST = -1


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """Ground-truth elements with their shapely geometries and a spatial index (CRS metres)."""

    elements: tuple[MapElement, ...]
    geoms: np.ndarray  # (E,) shapely LineString / Polygon
    tree: shapely.STRtree

    @classmethod
    def from_road_map(cls, road_map: RoadMap) -> GroundTruth:
        elements = tuple(road_map.elements.elements)
        if not elements:
            return cls(elements, np.empty(0, dtype=object), shapely.STRtree([]))
        is_polygon = np.array([e.category.is_polygon for e in elements])
        geoms = _build_geometries(*_flatten([e.xy_m for e in elements]), is_polygon)
        return cls(elements, geoms, shapely.STRtree(geoms))


@dataclass(slots=True)
class PerceivedElement:
    """What a tour believes about one element before per-frame effects.

    Attributes:
        xy_m: (N, 2) vertices in CRS metres (crossings without the repeated first vertex).
        category: the category the tour assigns (may be confused).
        source: index into ``road_map.elements.elements``, or :data:`GHOST`.
    """

    xy_m: FloatArray
    category: Category
    source: int


def perceive_elements(
    truth: list[MapElement], sources: list[int], config: SimulatorConfig, rng: np.random.Generator
) -> tuple[list[PerceivedElement], list[int]]:
    """Tour-level perception of the ground-truth elements in range (CRS metres).

    Per element: detection (``detection_prob``), divider/boundary confusion, and a smooth
    displacement fixed for the tour: an independent :func:`smooth_process` per element and axis
    along its arc length (periodic around crossings), applied to the vertices densified to
    ``densify_step_m``. All elements are processed in one batch. ``config`` must be resolved.
    The random draws do not depend on the magnitudes (sweeps keep the same realisation).

    Returns:
        the detected elements and their ground-truth indices (``sources`` entries).
    """
    n = len(truth)
    u = rng.random((n, 2))
    omega = rng.standard_normal((n, 2, N_FEATURES)) / config.vertex_smooth_corr_length_m
    phase = rng.uniform(0.0, 2.0 * math.pi, (n, 2, N_FEATURES))
    detected = np.flatnonzero(u[:, 0] < config.detection_prob)
    if len(detected) == 0:
        return [], []
    elements = [truth[i] for i in detected]
    is_polygon = np.array([e.category.is_polygon for e in elements])
    # crossings as closed rings so that the displacement runs around the whole outline
    rings = [closed_ring(e.xy_m) if poly else e.xy_m for e, poly in zip(elements, is_polygon, strict=True)]
    flat, group = _flatten(rings)
    sigma = config.vertex_smooth_sigma_m
    if sigma > 0:
        flat, group = grouped_densify(flat, group, config.densify_step_m)
        arc = grouped_arc_length(flat, group)
        length = np.zeros(len(rings))
        np.maximum.at(length, group, arc)
        om = omega[detected]
        base = 2.0 * math.pi / np.where(length > 0, length, 1.0)
        snapped = np.round(om / base[:, None, None]) * base[:, None, None]
        om = np.where(is_polygon[:, None, None], snapped, om)
        waves = np.cos(arc[:, None, None] * om[group] + phase[detected][group])
        flat = flat + sigma * math.sqrt(2.0 / N_FEATURES) * waves.sum(axis=2)
    counts = np.bincount(group, minlength=len(rings))
    chunks = np.split(flat, np.cumsum(counts)[:-1])
    perceived: list[PerceivedElement] = []
    for k, (e, xy) in enumerate(zip(elements, chunks, strict=True)):
        category = e.category
        if u[detected[k], 1] < config.confusion_prob and not category.is_polygon:
            category = Category.BOUNDARY if category is Category.DIVIDER else Category.DIVIDER
        perceived.append(PerceivedElement(xy[:-1] if is_polygon[k] else xy, category, sources[detected[k]]))
    return perceived, [sources[i] for i in detected]


def sample_ghosts(
    route_xy_m: FloatArray, truth: list[MapElement], config: SimulatorConfig, rng: np.random.Generator
) -> list[PerceivedElement]:
    """False positives placed once per tour near the route (CRS metres); ``config`` resolved.

    Poisson(``ghost_rate_per_100m * route_length / 100``) ghosts at uniform route positions,
    offset sideways by up to ``ghost_lateral_range_m``, each of a kind drawn with
    ``ghost_kind_weights``: a short, slightly bent random polyline (divider or boundary, heading
    along the road +- 20 deg), a laterally shifted piece of a true divider/boundary in range
    (falls back to a random polyline when none), or a crossing box across the road.
    """
    cum = cumulative_length(route_xy_m)
    total = float(cum[-1])
    n = int(rng.poisson(config.ghost_rate_per_100m * total / 100.0)) if total > 0 else 0
    if n == 0:
        return []
    weights = np.asarray(config.ghost_kind_weights, dtype=np.float64)
    kind = rng.choice(3, size=n, p=weights / weights.sum())
    s = rng.uniform(0.0, total, n)
    lateral = rng.uniform(-config.ghost_lateral_range_m, config.ghost_lateral_range_m, n)
    length = rng.uniform(*config.ghost_line_length_m, n)
    half_across = rng.uniform(*config.ghost_crossing_length_m, n) / 2.0
    half_along = rng.uniform(*config.ghost_crossing_width_m, n) / 2.0
    turn = rng.normal(0.0, math.radians(20.0), n)
    bend = rng.normal(0.0, 0.05, n) * length
    is_divider = rng.random(n) < 0.5
    shift = rng.uniform(*config.ghost_copy_shift_m, n) * np.where(rng.random(n) < 0.5, 1.0, -1.0)
    lines = [e for e in truth if not e.category.is_polygon]
    pick = rng.integers(0, max(1, len(lines)), n)

    tangent = points_at(route_xy_m, np.minimum(s + 2.0, total), cum)
    tangent -= points_at(route_xy_m, np.maximum(s - 2.0, 0.0), cum)
    norm = np.hypot(tangent[:, 0], tangent[:, 1])
    tangent = np.where(norm[:, None] > 0, tangent / np.where(norm > 0, norm, 1.0)[:, None], [1.0, 0.0])
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    centre = points_at(route_xy_m, s, cum) + normal * lateral[:, None]
    angle = np.arctan2(tangent[:, 1], tangent[:, 0]) + turn
    direction = np.column_stack([np.cos(angle), np.sin(angle)])

    ghosts: list[PerceivedElement] = []
    for i in range(n):
        ghost: PerceivedElement | None = None
        if kind[i] == 1 and lines:
            ghost = _shifted_copy(
                lines[pick[i]], centre[i], float(length[i]), float(shift[i]), config.min_line_length_m
            )
        elif kind[i] == 2:
            corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
            xy = centre[i] + np.outer(corners[:, 0] * half_along[i], tangent[i])
            xy += np.outer(corners[:, 1] * half_across[i], normal[i])
            ghost = PerceivedElement(xy, Category.PED_CROSSING, GHOST)
        if ghost is None:  # kind 0, or a copy without a line in range
            d = direction[i]
            xy = centre[i] + np.outer([-0.5, 0.0, 0.5], d) * length[i] + np.outer([0.0, bend[i], 0.0], [-d[1], d[0]])
            ghost = PerceivedElement(xy, Category.DIVIDER if is_divider[i] else Category.BOUNDARY, GHOST)
        ghosts.append(ghost)
    return ghosts


def render_frames(
    perceived: list[PerceivedElement],
    ego_from_world: Affine2D,
    config: SimulatorConfig,
    rng: np.random.Generator,
) -> tuple[list[list[MapElement]], list[list[int]]]:
    """Per-frame output of an onboard model: perceived elements in each frame's ego frame.

    Each element is mapped with the frame's (true-pose) ``ego_from_world`` (F maps), clipped to
    the sensing box (lines that leave and re-enter split into parts),
    then per part: flicker / range-dependent miss, truncation of polyline ends, resampling to a
    fixed vertex count, white vertex noise, and a score. Parts that end up too short, too small
    or invalid are dropped. All parts are processed in batches. ``config`` must be resolved.

    Returns:
        per frame, the elements (``xy_m`` = ``points_ego_m``) and their sources.
    """
    n_frames = len(ego_from_world)
    out: list[list[MapElement]] = [[] for _ in range(n_frames)]
    out_sources: list[list[int]] = [[] for _ in range(n_frames)]
    if not perceived or n_frames == 0:
        return out, out_sources
    sensor = config.sensor
    box_ego = sensor.box_ego_m()
    is_polygon = np.array([p.category.is_polygon for p in perceived])
    world = _build_geometries(*_flatten([p.xy_m for p in perceived]), is_polygon)
    pair_frame, pair_elem = shapely.STRtree(world).query(
        _boxes_world(ego_from_world.inverse(), sensor), predicate="intersects"
    )
    order = np.lexsort((pair_elem, pair_frame))
    pair_frame, pair_elem = pair_frame[order], pair_elem[order]
    if len(pair_frame) == 0:
        return out, out_sources

    ego = _ego_geometries([p.xy_m for p in perceived], is_polygon, pair_frame, pair_elem, ego_from_world)
    clipped = shapely.clip_by_rect(ego, sensor.x_min_m, sensor.y_min_m, sensor.x_max_m, sensor.y_max_m)
    parts, part_pair = shapely.get_parts(clipped, return_index=True)
    part_poly = is_polygon[pair_elem[part_pair]]
    type_id = shapely.get_type_id(parts)
    keep = np.where(part_poly, type_id == shapely.GeometryType.POLYGON, type_id == shapely.GeometryType.LINESTRING)
    keep &= np.where(part_poly, shapely.area(parts) >= config.min_crossing_area_m2, True)
    keep &= np.where(part_poly, True, shapely.length(parts) >= config.min_line_length_m)
    parts, part_pair, part_poly = parts[keep], part_pair[keep], part_poly[keep]

    # per-part draws, all at once (fixed count per part so the stream is stable)
    n = len(parts)
    max_range_m = float(np.hypot(box_ego[:, 0], box_ego[:, 1]).max())
    distance = shapely.distance(parts, shapely.Point(0.0, 0.0))
    shown = rng.random(n) >= config.flicker_miss_prob + config.range_miss_prob * distance / max_range_m
    cut = (rng.random((n, 2)) < config.truncation_prob) * rng.uniform(0.0, config.truncation_max_fraction, (n, 2))
    if config.resample_points is None:
        n_points = None
    else:
        n_points = rng.integers(config.resample_points[0], config.resample_points[1] + 1, n)
    sources = np.array([p.source for p in perceived])[pair_elem[part_pair]]
    ghost_scores = rng.beta(*config.ghost_score_beta, n)
    scores = np.where(sources == GHOST, ghost_scores, rng.beta(*config.true_score_beta, n))

    xy_out = np.empty(n, dtype=object)
    valid = np.zeros(n, dtype=bool)
    for poly in (False, True):
        sel = np.flatnonzero(shown & (part_poly == poly))
        if len(sel) == 0:
            continue
        geoms = shapely.get_exterior_ring(parts[sel]) if poly else parts[sel]
        coords, group = shapely.get_coordinates(geoms, return_index=True)
        pts, counts = grouped_resample(
            coords, group, len(sel), poly, cut[sel], None if n_points is None else n_points[sel]
        )
        if config.vertex_noise_sigma_m > 0:
            pts = pts + rng.normal(0.0, config.vertex_noise_sigma_m, pts.shape)
        valid[sel] = _valid_parts(pts, counts, poly, config.min_crossing_area_m2)
        for k, chunk in zip(sel, np.split(pts, np.cumsum(counts)[:-1]), strict=True):
            xy_out[k] = chunk
    frames = pair_frame[part_pair]
    for k in np.flatnonzero(valid):
        out[frames[k]].append(MapElement(perceived[pair_elem[part_pair[k]]].category, xy_out[k], float(scores[k])))
        out_sources[frames[k]].append(int(sources[k]))
    return out, out_sources


def observed_ground_truth(truth: GroundTruth, ego_from_world: Affine2D, sensor: SensorRange) -> list[int]:
    """Sorted indices of ground-truth elements that intersect any frame's sensing box."""
    if len(truth.geoms) == 0:
        return []
    _, hits = truth.tree.query(_boxes_world(ego_from_world.inverse(), sensor), predicate="intersects")
    return sorted({int(h) for h in hits})


# ------------------------------------------------------------------------------------------------
# Geometry helpers (all in one metric frame)
# ------------------------------------------------------------------------------------------------


def _build_geometries(xy_m: FloatArray, vertex_group: np.ndarray, is_polygon: np.ndarray) -> np.ndarray:
    """(G,) shapely LineStrings / Polygons from vertices grouped by sorted ids ``vertex_group``
    in ``[0, G)`` (every group non-empty; outlines without the repeated vertex)."""
    geoms = np.empty(len(is_polygon), dtype=object)
    for poly in (False, True):
        sel = is_polygon == poly
        if not sel.any():
            continue
        rank = np.cumsum(sel) - 1
        vsel = sel[vertex_group]
        idx = rank[vertex_group[vsel]]
        if poly:
            geoms[sel] = shapely.polygons(shapely.linearrings(xy_m[vsel], indices=idx))
        else:
            geoms[sel] = shapely.linestrings(xy_m[vsel], indices=idx)
    return geoms


def _flatten(vertices: list[FloatArray]) -> tuple[FloatArray, np.ndarray]:
    """Concatenated vertices and the index of the array each came from."""
    return np.concatenate(vertices, axis=0), np.repeat(np.arange(len(vertices)), [len(v) for v in vertices])


def _ego_geometries(
    vertices: list[FloatArray],
    is_polygon: np.ndarray,
    pair_frame: np.ndarray,
    pair_elem: np.ndarray,
    ego_from_world: Affine2D,
) -> np.ndarray:
    """(K,) shapely geometries: element ``pair_elem[k]`` (CRS metres) in the ego frame of frame
    ``pair_frame[k]`` (``ego_from_world[pair_frame[k]]``), all vertices in one batched affine."""
    counts = np.array([len(v) for v in vertices], dtype=np.int64)
    starts = np.cumsum(counts) - counts
    flat = np.concatenate(vertices, axis=0)
    n_vertices = counts[pair_elem]
    vertex_pair = np.repeat(np.arange(len(pair_elem)), n_vertices)
    within = np.arange(n_vertices.sum()) - np.repeat(np.cumsum(n_vertices) - n_vertices, n_vertices)
    world = flat[starts[pair_elem][vertex_pair] + within]
    # one map per vertex: each maps a (1, 2) point set
    ego = ego_from_world[pair_frame[vertex_pair]].apply(world[:, None, :])[:, 0]
    return _build_geometries(ego, vertex_pair, is_polygon[pair_elem])


def _boxes_world(world_from_ego: Affine2D, sensor: SensorRange) -> np.ndarray:
    """(F,) shapely polygons: the sensing box of each frame in CRS metres."""
    return shapely.polygons(world_from_ego.apply(sensor.box_ego_m()))


def _shifted_copy(
    line: MapElement, centre_xy_m: FloatArray, length_m: float, shift_m: float, min_length_m: float
) -> PerceivedElement | None:
    """A ghost: the ``length_m`` piece of a true polyline nearest ``centre_xy_m``, offset sideways
    by ``shift_m`` (CRS metres); ``None`` when the piece degenerates."""
    geom = shapely.LineString(line.xy_m)
    at = geom.project(shapely.Point(centre_xy_m))
    piece = substring(geom, max(0.0, at - length_m / 2), min(geom.length, at + length_m / 2))
    if piece.geom_type != "LineString" or piece.length < min_length_m:
        return None
    shifted = shapely.offset_curve(piece, shift_m)
    if shifted.geom_type != "LineString" or shifted.is_empty or shifted.length < min_length_m:
        return None
    return PerceivedElement(shapely.get_coordinates(shifted), line.category, GHOST)


def _valid_parts(points: FloatArray, counts: np.ndarray, closed: bool, min_area_m2: float) -> np.ndarray:
    """Per part (grouped by ``counts``): the ``gnmap-tour/1`` rules in the ego frame (finite, within
    :data:`MAX_POINT_RANGE_M`; polylines >= 2 vertices and positive length; crossings >= 3
    vertices, a valid polygon of at least ``min_area_m2``)."""
    n = len(counts)
    group = np.repeat(np.arange(n), counts)
    far = ~np.isfinite(points).all(axis=1) | (np.hypot(points[:, 0], points[:, 1]) >= MAX_POINT_RANGE_M)
    ok = np.bincount(group, weights=far, minlength=n) == 0
    if not closed:
        length = np.bincount(group, weights=np.diff(grouped_cumulative_length(points, group), prepend=0.0), minlength=n)
        return ok & (counts >= 2) & (length > 0)
    ok &= counts >= 3
    if ok.any():
        sel = np.flatnonzero(ok)
        vsel = ok[group]
        rank = np.cumsum(ok) - 1
        polygons = shapely.polygons(shapely.linearrings(points[vsel], indices=rank[group[vsel]]))
        ok[sel] = shapely.is_valid(polygons) & (shapely.area(polygons) >= min_area_m2)
    return ok

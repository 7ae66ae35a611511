"""Tour simulator: what an onboard online-mapping model (MapTR-like) reports from a ground-truth map.

A vehicle drives a random route along the lanes of a :class:`~pipeline.sim.maps.road_map.RoadMap`
(region CRS metres). Every ``frame_spacing_m`` of route it emits a :class:`~pipeline.core.tours.Frame`:

* the *reported* pose in WGS84 (lon/lat degrees, true-north heading), which carries the tour's
  GNSS/INS error (bias + smooth drift + per-frame jitter);
* the elements it perceived, in the ego frame of the *true* pose (``points_ego_m``: x forward,
  y left, metres), clipped to the sensing box, with perception errors (tour-level misses,
  per-frame flicker, divider/boundary confusion, truncation, smooth and white vertex noise,
  fixed-count resampling, ghosts, scores).

Projecting a frame with its reported pose therefore displaces its elements the way a real pose
error does. Everything is seeded: tour ``i`` of ``seed`` draws from ``SeedSequence([seed, i])``,
with independent child streams for the route, the pose error, the tour-level perception, the
per-frame perception and the clock, so sweeping a noise knob keeps the routes and the pose-error
realisation (scaled) fixed.

See ``docs/simulator.md`` for the error model, every knob and what is not modelled.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from pipeline.core.elements import FloatArray, MapElement
from pipeline.core.geometry import wrap_360
from pipeline.core.projection import Projector
from pipeline.core.tours import Frame, Pose, Tour, utc_text
from pipeline.sim.config import SimulatorConfig, parse_utc
from pipeline.sim.error_processes import pose_error_along
from pipeline.sim.maps.road_map import RoadMap
from pipeline.sim.perception import GroundTruth, observed_ground_truth, perceive_elements, render_frames, sample_ghosts
from pipeline.sim.routes import LaneGraph, frame_stations

#: Random streams per tour (children of ``SeedSequence([seed, index])``) and the clock's place among them.
_N_STREAMS = 6
_CLOCK_STREAM = 4


@dataclass(frozen=True, slots=True)
class SimulatedTour:
    """A simulated tour and the truth behind it (for tests and alignment evaluation).

    Attributes:
        tour: the ``gnmap-tour/1`` record as a vehicle would upload it.
        route_xy_m: (M, 2) the driven route polyline, CRS metres.
        arc_m: (F,) route distance of each frame, metres.
        true_xy_m_grid_heading_deg: (F, 3) true pose per frame: x, y in CRS metres, *grid* heading in degrees
            (clockwise from grid north).
        reported_xy_m_grid_heading_deg: (F, 3) the pose the tour reports, same frame and units.
        pose_error: (F, 3) the applied error (dx_m, dy_m, dheading_deg):
            ``reported_xy_m_grid_heading_deg = true_xy_m_grid_heading_deg + pose_error`` (heading wrapped to [0, 360)).
        pose_bias: (3,) the tour's constant part of ``pose_error`` (drift and jitter are the rest).
        observed_gt: indices into ``road_map.elements.elements`` of the ground-truth elements
            that intersect at least one frame's sensing box (true pose).
        detected_gt: the subset the tour detected (tour-level; frames may still drop parts).
        frame_sources: per frame, per emitted element, its ground-truth index or
            :data:`~pipeline.sim.perception.GHOST`.
    """

    tour: Tour
    route_xy_m: FloatArray
    arc_m: FloatArray
    true_xy_m_grid_heading_deg: FloatArray
    reported_xy_m_grid_heading_deg: FloatArray
    pose_error: FloatArray
    pose_bias: FloatArray
    observed_gt: tuple[int, ...]
    detected_gt: tuple[int, ...]
    frame_sources: tuple[tuple[int, ...], ...]


def simulate_tours_with_truth(
    road_map: RoadMap, config: SimulatorConfig, n_tours: int, seed: int, vehicle_prefix: str = "sim"
) -> list[SimulatedTour]:
    """Simulate ``n_tours`` tours on a road map, with the truth behind each.

    Tour ``i`` depends only on ``(seed, i)`` and the config, not on ``n_tours``. Tour ids are
    ``f"{vehicle_prefix}-{seed}-{i:05d}"``; vehicles ``f"{vehicle_prefix}-veh{i % n_vehicles:03d}"``.
    Raises ``ValueError`` for a negative count or seed, or a map without a drivable lane.
    """
    if n_tours < 0:
        raise ValueError("n_tours and seed must be >= 0")
    return simulate_tour_indices(road_map, config, range(n_tours), seed, vehicle_prefix)


def simulate_tour_indices(
    road_map: RoadMap, config: SimulatorConfig, indices: Iterable[int], seed: int, vehicle_prefix: str = "sim"
) -> list[SimulatedTour]:
    """Tours ``indices`` (in the given order) of :func:`simulate_tours_with_truth` on ``road_map``.

    Tour ``i`` is bit-identical to ``simulate_tours_with_truth(road_map, ...)[i]``: it depends only
    on ``(seed, i)``, the config and the map, so a caller may simulate some tours on one world and
    the others on another (:func:`pipeline.sim.changes.simulate_tours_over_time`). Raises
    ``ValueError`` for a negative index or seed, or (when ``indices`` is not empty) a map without a
    drivable lane.
    """
    indices = list(indices)
    if seed < 0 or any(i < 0 for i in indices):
        raise ValueError("tour indices and seed must be >= 0")
    if not indices:
        return []
    graph = LaneGraph.from_road_map(road_map)
    truth = GroundTruth.from_road_map(road_map)
    projector = Projector(road_map.crs)
    resolved = config.resolved()
    return [_simulate_one(graph, truth, projector, resolved, seed, i, vehicle_prefix) for i in indices]


def tour_start_ns(config: SimulatorConfig, seed: int, index: int) -> int:
    """When tour ``index`` of ``seed`` starts, integer UTC ns since the epoch (whole milliseconds).

    ``start_time_utc + (index + u / 2) * tour_interval_s`` with ``u`` uniform in [0, 1) drawn from
    the tour's clock stream (child 4 of ``SeedSequence([seed, index])``): the value the simulated
    tour carries, known before the tour is simulated.
    """
    if seed < 0 or index < 0:
        raise ValueError("seed and index must be >= 0")
    clock_rng = np.random.default_rng(np.random.SeedSequence([seed, index]).spawn(_N_STREAMS)[_CLOCK_STREAM])
    return _start_ns(config, index, clock_rng)


def _start_ns(config: SimulatorConfig, index: int, clock_rng: np.random.Generator) -> int:
    return (
        parse_utc(config.start_time_utc)
        + round((index + 0.5 * float(clock_rng.random())) * config.tour_interval_s * 1000) * 1_000_000
    )


def simulate_tours(
    road_map: RoadMap, config: SimulatorConfig, n_tours: int, seed: int, vehicle_prefix: str = "sim"
) -> list[Tour]:
    """Simulated ``gnmap-tour/1`` records; see :func:`simulate_tours_with_truth`."""
    return [s.tour for s in simulate_tours_with_truth(road_map, config, n_tours, seed, vehicle_prefix)]


def _simulate_one(
    graph: LaneGraph,
    truth: GroundTruth,
    projector: Projector,
    config: SimulatorConfig,
    seed: int,
    index: int,
    vehicle_prefix: str,
) -> SimulatedTour:
    # a sixth stream for the blind stretches and the lateral offset: the first five are those of
    # the five-stream simulator (spawn keys 0-4), so tours without them are unchanged
    route_rng, pose_rng, perception_rng, frame_rng, clock_rng, extra_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([seed, index]).spawn(_N_STREAMS)
    )
    route = graph.sample_route(
        float(route_rng.uniform(*config.route_length_m)), route_rng, config.avoid_u_turns, config.u_turn_angle_deg
    )
    arc, xy_true, heading_true = frame_stations(route, config.frame_spacing_m, config.heading_smoothing_m)
    error, bias = pose_error_along(arc, config, pose_rng)
    true_xy_m_grid_heading_deg = np.column_stack([xy_true, heading_true])
    reported_xy_m_grid_heading_deg = true_xy_m_grid_heading_deg + error
    reported_xy_m_grid_heading_deg[:, 2] = wrap_360(reported_xy_m_grid_heading_deg[:, 2])
    true_poses = _sanitize_heading(projector.pose_from_xy_yaw(xy_true, heading_true))
    reported_poses = _sanitize_heading(
        projector.pose_from_xy_yaw(reported_xy_m_grid_heading_deg[:, :2], reported_xy_m_grid_heading_deg[:, 2])
    )
    ego_from_world = projector.ego_from_world(true_poses)

    observed = observed_ground_truth(truth, ego_from_world, config.sensor)
    in_range = [truth.elements[i] for i in observed]
    perceived, detected = perceive_elements(in_range, observed, config, perception_rng)
    perceived += sample_ghosts(route, in_range, config, perception_rng)
    frame_elements, frame_sources = render_frames(perceived, ego_from_world, config, frame_rng)
    frame_elements, frame_sources = blind_stretches(frame_elements, frame_sources, arc, config, extra_rng)
    frame_elements = offset_laterally(frame_elements, config, extra_rng)

    started_ns = _start_ns(config, index, clock_rng)
    timestamps = started_ns + np.round(arc / config.speed_mps * 1e9).astype(np.int64)
    frames = tuple(
        Frame(int(ts), Pose(float(p[0]), float(p[1]), float(p[2])), tuple(els))
        for ts, p, els in zip(timestamps, reported_poses, frame_elements, strict=True)
    )
    tour = Tour(
        tour_id=f"{vehicle_prefix}-{seed}-{index:05d}",
        vehicle_id=f"{vehicle_prefix}-veh{index % config.n_vehicles:03d}",
        started_at=utc_text(started_ns),
        frames=frames,
    )
    return SimulatedTour(
        tour=tour,
        route_xy_m=route,
        arc_m=arc,
        true_xy_m_grid_heading_deg=true_xy_m_grid_heading_deg,
        reported_xy_m_grid_heading_deg=reported_xy_m_grid_heading_deg,
        pose_error=error,
        pose_bias=bias,
        observed_gt=tuple(observed),
        detected_gt=tuple(detected),
        frame_sources=tuple(tuple(f) for f in frame_sources),
    )


def blind_stretches(
    frame_elements: list[list[MapElement]],
    frame_sources: list[list[int]],
    arc_m: FloatArray,
    config: SimulatorConfig,
    rng: np.random.Generator,
) -> tuple[list[list[MapElement]], list[list[int]]]:
    """Empty the frames whose station (``arc_m``, metres along the route) lies in one of the
    tour's blind stretches: Poisson(``stretch_miss_rate_per_km`` x route km) stretches, uniform
    along the route, of uniform length in ``stretch_miss_length_m``. ``config`` resolved."""
    if config.stretch_miss_rate_per_km <= 0 or len(arc_m) == 0:
        return frame_elements, frame_sources
    length_km = float(arc_m[-1] - arc_m[0]) / 1000.0
    n = int(rng.poisson(config.stretch_miss_rate_per_km * max(length_km, 0.0)))
    starts = rng.uniform(float(arc_m[0]), float(arc_m[-1]), n)
    ends = starts + rng.uniform(*config.stretch_miss_length_m, n)
    blind = ((arc_m[:, None] >= starts[None]) & (arc_m[:, None] <= ends[None])).any(axis=1)
    elements = [[] if b else els for els, b in zip(frame_elements, blind, strict=True)]
    sources = [[] if b else src for src, b in zip(frame_sources, blind, strict=True)]
    return elements, sources


def offset_laterally(
    frame_elements: list[list[MapElement]], config: SimulatorConfig, rng: np.random.Generator
) -> list[list[MapElement]]:
    """Shift every element a tour perceives by one lateral offset (ego y, metres) drawn from
    N(0, ``lateral_offset_sigma_m``): a miscalibrated camera. ``config`` resolved."""
    if config.lateral_offset_sigma_m <= 0:
        return frame_elements
    shift = np.array([0.0, float(rng.normal(0.0, config.lateral_offset_sigma_m))])
    return [[e.transformed(e.xy_m + shift) for e in els] for els in frame_elements]


def _sanitize_heading(poses: FloatArray) -> FloatArray:
    out = poses.copy()
    out[:, 2] = wrap_360(out[:, 2])
    return out

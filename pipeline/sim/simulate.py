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

import math
from dataclasses import dataclass, field, fields, replace
from datetime import UTC, datetime, timedelta

import numpy as np
import shapely
from shapely.ops import substring

from pipeline.core.elements import Category, FloatArray, MapElement, closed_ring
from pipeline.core.geometry import (
    Affine2D,
    angle_between_deg,
    cumulative_length,
    cut_polyline,
    drop_repeated,
    end_direction,
    grouped_arc_length,
    grouped_cumulative_length,
    grouped_densify,
    grouped_resample,
    points_at,
)
from pipeline.core.projection import Projector
from pipeline.core.tours import Frame, Pose, SensorRange, Tour
from pipeline.sim.maps.road_map import RoadMap

#: The ``gnmap-tour/1`` rule: every point within this distance of its frame's pose, metres.
MAX_POINT_RANGE_M = 100.0
#: Number of random Fourier features of the smooth random processes (drift, vertex jitter).
_N_FEATURES = 16
#: Reach of the lane end directions that give the turn angle of a lane transition, metres.
_TURN_REACH_M = 2.0
#: Source index of a ghost (false positive) in :attr:`SimulatedTour.frame_sources`.
GHOST = -1


@dataclass(frozen=True)
class SimulatorConfig:
    """Every knob of the simulator; frozen, seeded use is deterministic.

    Error magnitudes are *nominal*: the effective value is the field times ``noise_scale`` times
    the group scale (``pose_error_scale`` or ``perception_error_scale``), see :meth:`resolved`.
    Probabilities of error (miss = ``1 - detection_prob``, flicker, confusion, ...) scale the
    same way and are clamped to [0, 1]. ``noise_scale = 0`` is a perfect vehicle (vertices are
    still resampled; see :meth:`noiseless` for exact ground-truth vertices).
    """

    # --- sensing -------------------------------------------------------------------------------
    #: Ego-frame box the model perceives (MapTR: x in [-30, 30], y in [-15, 15] metres).
    sensor: SensorRange = field(default_factory=SensorRange)
    #: Route distance between frames, metres. 30 = "merged local map" mode (boxes overlap by
    #: half); 5 = overlapping per-frame output; 60 = non-overlapping tiles.
    frame_spacing_m: float = 30.0
    #: Vehicle speed, m/s; only sets the frame timestamps.
    speed_mps: float = 10.0

    # --- route ---------------------------------------------------------------------------------
    #: (min, max) route length, metres, drawn uniformly per tour (a dead end stops a route early).
    route_length_m: tuple[float, float] = (500.0, 2000.0)
    #: Skip successors that turn back by more than ``u_turn_angle_deg`` when another one exists.
    avoid_u_turns: bool = True
    #: Heading change at a lane transition above which the transition counts as a U-turn, degrees.
    u_turn_angle_deg: float = 150.0
    #: Half-length of the chord that gives the vehicle heading at a station, metres (smooths corners).
    heading_smoothing_m: float = 2.5

    # --- clock and ids -------------------------------------------------------------------------
    #: Start of tour 0 (ISO 8601, UTC); tour ``i`` starts in ``[i, i + 1/2) * tour_interval_s`` after.
    start_time_utc: str = "2024-06-03T07:00:00Z"
    #: Spacing of the tours' start times, seconds.
    tour_interval_s: float = 3600.0
    #: Tours are attributed round-robin to this many vehicles.
    n_vehicles: int = 10

    # --- pose error per tour (CRS metres / degrees of heading) ---------------------------------
    #: GNSS bias, constant over a tour, per axis (x, y), metres (1 sigma).
    pose_bias_xy_sigma_m: float = 0.25
    #: Heading bias, constant over a tour, degrees (1 sigma).
    pose_bias_heading_sigma_deg: float = 0.25
    #: Slow drift: a smooth Gaussian process along the route, per axis, metres (1 sigma).
    pose_drift_xy_sigma_m: float = 0.15
    #: Slow heading drift, degrees (1 sigma).
    pose_drift_heading_sigma_deg: float = 0.1
    #: Correlation length of the drift along the route, metres (squared-exponential kernel).
    pose_drift_corr_length_m: float = 200.0
    #: White per-frame position jitter, per axis, metres (1 sigma).
    pose_jitter_xy_sigma_m: float = 0.03
    #: White per-frame heading jitter, degrees (1 sigma).
    pose_jitter_heading_sigma_deg: float = 0.05

    # --- perception per element ----------------------------------------------------------------
    #: Probability that a tour detects a ground-truth element at all (paper: ~65 % per tour).
    detection_prob: float = 0.65
    #: Extra miss probability per frame and emitted part (flicker).
    flicker_miss_prob: float = 0.02
    #: Extra per-frame miss probability, linear in the part's distance from the ego origin,
    #: reaching this value at the farthest corner of the sensing box.
    range_miss_prob: float = 0.05
    #: Probability that a tour labels a divider as boundary or vice versa (whole element).
    confusion_prob: float = 0.04
    #: Probability that each end of an emitted polyline part is cut back.
    truncation_prob: float = 0.3
    #: A cut end loses a uniform fraction in [0, this] of the part's length.
    truncation_max_fraction: float = 0.2
    #: Smooth vertex displacement, fixed per element and tour, per axis, metres (1 sigma).
    vertex_smooth_sigma_m: float = 0.10
    #: Correlation length of the smooth displacement along the element, metres.
    vertex_smooth_corr_length_m: float = 8.0
    #: White per-vertex noise per frame, per axis, metres (1 sigma).
    vertex_noise_sigma_m: float = 0.05
    #: (min, max) vertices per emitted instance (uniform integer); ``None`` keeps the geometry's
    #: own vertices (densified to ``densify_step_m`` when smooth jitter is on).
    resample_points: tuple[int, int] | None = (20, 20)
    #: Vertex spacing used to apply the smooth displacement, metres.
    densify_step_m: float = 1.0
    #: Clipped polyline parts shorter than this are dropped, metres.
    min_line_length_m: float = 1.0
    #: Clipped crossing parts smaller than this are dropped, square metres.
    min_crossing_area_m2: float = 2.0
    #: Beta(a, b) of the scores of true detections.
    true_score_beta: tuple[float, float] = (8.0, 2.0)

    # --- ghosts (false positives), placed once per tour in the world ---------------------------
    #: Mean number of ghosts per 100 m of route (Poisson).
    ghost_rate_per_100m: float = 1.0
    #: Relative weights of the ghost kinds: short random polyline, shifted copy of a true
    #: divider/boundary, random crossing box.
    ghost_kind_weights: tuple[float, float, float] = (0.45, 0.45, 0.1)
    #: Ghosts are centred within this lateral distance of the route, metres.
    ghost_lateral_range_m: float = 7.0
    #: (min, max) length of short random polylines and of shifted copies, metres.
    ghost_line_length_m: tuple[float, float] = (3.0, 15.0)
    #: (min, max) lateral shift of a shifted copy, metres (either side).
    ghost_copy_shift_m: tuple[float, float] = (0.5, 2.0)
    #: (min, max) size of a ghost crossing across the road, metres.
    ghost_crossing_length_m: tuple[float, float] = (6.0, 12.0)
    #: (min, max) size of a ghost crossing along the road, metres.
    ghost_crossing_width_m: tuple[float, float] = (3.0, 5.0)
    #: Beta(a, b) of the scores of ghosts.
    ghost_score_beta: tuple[float, float] = (3.0, 4.0)

    # --- global multipliers for sweeps ---------------------------------------------------------
    #: Multiplies every error magnitude and error probability (0 = perfect vehicle).
    noise_scale: float = 1.0
    #: Multiplies the pose-error knobs (on top of ``noise_scale``).
    pose_error_scale: float = 1.0
    #: Multiplies the perception-error knobs (on top of ``noise_scale``).
    perception_error_scale: float = 1.0

    def __post_init__(self) -> None:
        box = self.sensor.box_ego_m()
        if not (self.sensor.x_min_m < self.sensor.x_max_m and self.sensor.y_min_m < self.sensor.y_max_m):
            raise ValueError("sensor box must have x_min < x_max and y_min < y_max")
        if np.hypot(box[:, 0], box[:, 1]).max() > MAX_POINT_RANGE_M - 5.0:
            raise ValueError(f"sensor box corners must lie within {MAX_POINT_RANGE_M - 5.0} m of the pose")
        positive = ("frame_spacing_m", "speed_mps", "pose_drift_corr_length_m", "vertex_smooth_corr_length_m")
        positive += ("densify_step_m", "tour_interval_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                continue
            if not math.isfinite(value):
                raise ValueError(f"{f.name} must be finite")
            if value < 0:
                raise ValueError(f"{f.name} must be >= 0")
        for name in ("detection_prob", "flicker_miss_prob", "range_miss_prob", "confusion_prob", "truncation_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        if not 0.0 <= self.truncation_max_fraction < 1.0:
            raise ValueError("truncation_max_fraction must be in [0, 1)")
        for name in ("route_length_m", "ghost_line_length_m", "ghost_copy_shift_m", "ghost_crossing_length_m"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (min, max) with 0 <= min <= max")
        lo, hi = self.ghost_crossing_width_m
        if not 0 < lo <= hi:
            raise ValueError("ghost_crossing_width_m must be (min, max) with 0 < min <= max")
        if self.route_length_m[1] <= 0:
            raise ValueError("route_length_m max must be > 0")
        if self.resample_points is not None and not 3 <= self.resample_points[0] <= self.resample_points[1]:
            raise ValueError("resample_points must be None or (min, max) with 3 <= min <= max")
        if len(self.ghost_kind_weights) != 3 or min(self.ghost_kind_weights) < 0 or sum(self.ghost_kind_weights) <= 0:
            raise ValueError("ghost_kind_weights must be three non-negative weights with a positive sum")
        if min(self.true_score_beta) <= 0 or min(self.ghost_score_beta) <= 0:
            raise ValueError("score Beta parameters must be > 0")
        if self.n_vehicles < 1:
            raise ValueError("n_vehicles must be >= 1")
        _parse_utc(self.start_time_utc)

    @classmethod
    def noiseless(cls, **overrides: object) -> SimulatorConfig:
        """A perfect vehicle: no pose error, every element detected, no ghosts, no truncation,
        no vertex noise and no resampling (emitted vertices are the ground truth's, clipped).

        The error knobs are zeroed explicitly (scales stay 1), so ``overrides`` can switch one
        error back on, e.g. ``noiseless(confusion_prob=1.0)``.
        """
        kwargs: dict[str, object] = {name: 0.0 for name in (*_MAGNITUDE_KNOBS, *_RATE_KNOBS)}
        kwargs.update(detection_prob=1.0, truncation_prob=0.0, resample_points=None)
        kwargs.update(overrides)
        return cls(**kwargs)  # type: ignore[arg-type]

    @classmethod
    def randomized(
        cls, rng: np.random.Generator, base: SimulatorConfig | None = None, spread: float = 2.0
    ) -> SimulatorConfig:
        """Varied noise settings for model training: each error knob of ``base`` (defaults if
        ``None``) times an independent log-uniform factor in ``[1/spread, spread]``.

        Error probabilities are scaled as error rates (``1 - detection_prob`` for detection) and
        clamped; route, sensing, clock and score knobs are kept.
        """
        if spread < 1.0:
            raise ValueError("spread must be >= 1")
        base = base or cls()

        def factor() -> float:
            return float(np.exp(rng.uniform(-math.log(spread), math.log(spread))))

        changes: dict[str, float] = {name: getattr(base, name) * factor() for name in _MAGNITUDE_KNOBS}
        changes["detection_prob"] = 1.0 - min(1.0, (1.0 - base.detection_prob) * factor())
        for name in _RATE_KNOBS:
            changes[name] = min(1.0, getattr(base, name) * factor())
        changes["truncation_max_fraction"] = min(_MAX_TRUNCATION, changes["truncation_max_fraction"])
        return replace(base, **changes)

    def resolved(self) -> SimulatorConfig:
        """The effective config: scales folded into the knobs, all three scales set to 1."""
        pose = self.noise_scale * self.pose_error_scale
        perception = self.noise_scale * self.perception_error_scale
        changes: dict[str, float] = {name: getattr(self, name) * pose for name in _POSE_KNOBS}
        for name in _MAGNITUDE_KNOBS:
            if name not in _POSE_KNOBS:
                changes[name] = getattr(self, name) * perception
        changes["truncation_max_fraction"] = min(_MAX_TRUNCATION, changes["truncation_max_fraction"])
        changes["detection_prob"] = 1.0 - min(1.0, (1.0 - self.detection_prob) * perception)
        for name in _RATE_KNOBS:
            changes[name] = min(1.0, getattr(self, name) * perception)
        return replace(self, noise_scale=1.0, pose_error_scale=1.0, perception_error_scale=1.0, **changes)


_POSE_KNOBS: tuple[str, ...] = (
    "pose_bias_xy_sigma_m",
    "pose_bias_heading_sigma_deg",
    "pose_drift_xy_sigma_m",
    "pose_drift_heading_sigma_deg",
    "pose_jitter_xy_sigma_m",
    "pose_jitter_heading_sigma_deg",
)
#: Knobs that are error magnitudes (scaled, not clamped; truncation capped at _MAX_TRUNCATION).
_MAGNITUDE_KNOBS: tuple[str, ...] = (
    *_POSE_KNOBS,
    "vertex_smooth_sigma_m",
    "vertex_noise_sigma_m",
    "truncation_max_fraction",
    "ghost_rate_per_100m",
)
#: Knobs that are error probabilities (scaled and clamped to [0, 1]).
_RATE_KNOBS: tuple[str, ...] = ("flicker_miss_prob", "range_miss_prob", "confusion_prob")
_MAX_TRUNCATION = 0.45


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
        frame_sources: per frame, per emitted element, its ground-truth index or :data:`GHOST`.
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


# ------------------------------------------------------------------------------------------------
# Lane graph and routes
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LaneGraph:
    """The road map's lanes indexed for random walks (CRS metres).

    Attributes:
        centerlines: per lane (N, 2) centre line in driving direction.
        lengths_m: (L,) lane lengths.
        successors: per lane, indices (not ids) of the lanes it continues into; successor ids
            that name no lane are ignored.
        turn_deg: per lane, per successor, the absolute heading change of the transition.
    """

    centerlines: tuple[FloatArray, ...]
    lengths_m: FloatArray
    successors: tuple[tuple[int, ...], ...]
    turn_deg: tuple[tuple[float, ...], ...]

    @classmethod
    def from_road_map(cls, road_map: RoadMap) -> LaneGraph:
        """Index the lanes of a road map; raises ``ValueError`` when no lane has a length."""
        lines = tuple(np.asarray(lane.centerline_xy_m, dtype=np.float64).reshape(-1, 2) for lane in road_map.lanes)
        # the cumulative length's end value: sample_route's cuts measure along the lane the same way
        lengths = np.array([cumulative_length(v)[-1] if len(v) else 0.0 for v in lines], dtype=np.float64)
        if len(lines) == 0 or not lengths.sum() > 0:
            raise ValueError(f"road map {road_map.name!r} has no drivable lane of positive length")
        index = {lane.lane_id: i for i, lane in enumerate(road_map.lanes)}
        succ = tuple(tuple(index[s] for s in lane.successors if s in index) for lane in road_map.lanes)
        end_dir = [-end_direction(v, _TURN_REACH_M, at_end=True) for v in lines]
        start_dir = [end_direction(v, _TURN_REACH_M) for v in lines]
        turn = tuple(tuple(angle_between_deg(end_dir[i], start_dir[j]) for j in succ[i]) for i in range(len(lines)))
        return cls(lines, lengths, succ, turn)

    @property
    def total_length_m(self) -> float:
        return float(self.lengths_m.sum())

    def sample_route(
        self,
        length_m: float,
        rng: np.random.Generator,
        avoid_u_turns: bool = True,
        u_turn_angle_deg: float = 150.0,
        max_lanes: int = 100_000,
    ) -> FloatArray:
        """A random walk of about ``length_m`` metres: (M, 2) polyline in CRS metres.

        Starts at a uniformly random point of the network (lane chosen with probability
        proportional to its length, offset uniform along it), then picks successors uniformly,
        skipping U-turns when another successor exists. Stops early at a dead end.
        """
        lane = int(rng.choice(len(self.lengths_m), p=self.lengths_m / self.lengths_m.sum()))
        offset = float(rng.uniform(0.0, self.lengths_m[lane]))
        pieces = [cut_polyline(self.centerlines[lane], offset, math.inf)]
        driven = float(self.lengths_m[lane]) - offset
        for _ in range(max_lanes):
            if driven >= length_m:
                break
            options = list(self.successors[lane])
            if not options:
                break
            if avoid_u_turns:
                forward = [j for j, t in zip(options, self.turn_deg[lane], strict=True) if t <= u_turn_angle_deg]
                options = forward or options
            lane = options[int(rng.integers(len(options)))]
            pieces.append(self.centerlines[lane])
            driven += float(self.lengths_m[lane])
        route = drop_repeated(np.concatenate(pieces, axis=0), 1e-9)
        return cut_polyline(route, 0.0, length_m)


def routes_covering(
    road_map: RoadMap, tours_per_tile_target: float, config: SimulatorConfig | None = None, lanes_per_road: float = 2.0
) -> int:
    """Number of tours so that the road network is driven ~``tours_per_tile_target`` times on average.

    Estimate: ``ceil(target * road_length / mean_route_length)`` with ``road_length = total lane
    length / lanes_per_road`` (a tour sees a road's whole cross-section from any of its lanes,
    so one pass along a two-lane road covers its tiles once). Random walks cover central roads
    more than the periphery, and dead ends shorten routes, so this is a mean, not a guarantee.
    """
    if tours_per_tile_target < 0 or lanes_per_road <= 0:
        raise ValueError("tours_per_tile_target must be >= 0 and lanes_per_road > 0")
    config = config or SimulatorConfig()
    if tours_per_tile_target == 0:
        return 0
    road_length_m = LaneGraph.from_road_map(road_map).total_length_m / lanes_per_road
    mean_route_m = 0.5 * (config.route_length_m[0] + config.route_length_m[1])
    return max(1, math.ceil(tours_per_tile_target * road_length_m / mean_route_m))


def frame_stations(
    route_xy_m: FloatArray, spacing_m: float, heading_smoothing_m: float = 2.5
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Frame positions every ``spacing_m`` along a route, starting at its first point.

    Returns:
        ``arc_m`` (F,) route distance, ``xy_m`` (F, 2) CRS metres, ``heading_grid_deg`` (F,)
        grid bearing of the chord from ``arc - h`` to ``arc + h`` (clamped to the route), [0, 360).
    """
    cum = cumulative_length(route_xy_m)
    total = float(cum[-1])
    arc = np.arange(0.0, total + 1e-9, spacing_m) if total > 0 else np.zeros(1)
    xy = points_at(route_xy_m, arc, cum)
    ahead = points_at(route_xy_m, np.minimum(arc + heading_smoothing_m, total), cum)
    behind = points_at(route_xy_m, np.maximum(arc - heading_smoothing_m, 0.0), cum)
    d = ahead - behind
    heading = _wrap_360(np.degrees(np.arctan2(d[:, 0], d[:, 1])))
    return arc, xy, heading


# ------------------------------------------------------------------------------------------------
# Error processes
# ------------------------------------------------------------------------------------------------


def smooth_process(
    s_m: FloatArray,
    sigma: float,
    corr_length_m: float,
    n_dims: int,
    rng: np.random.Generator,
    period_m: float | None = None,
) -> FloatArray:
    """A smooth stationary Gaussian-like process sampled at positions ``s_m`` (metres).

    Random Fourier features of a squared-exponential kernel: ``sigma * sqrt(2/K) * sum_k
    cos(w_k s + phi_k)``, ``w_k ~ N(0, 1/corr_length^2)``, so the marginal std is ``sigma`` and
    the correlation at lag ``d`` is ``exp(-d^2 / (2 corr_length^2))``. With ``period_m`` the
    frequencies snap to multiples of ``2 pi / period_m`` (closed rings stay continuous).
    The random draws do not depend on ``sigma`` (sweeps scale the same realisation).

    Returns:
        (len(s_m), n_dims) values in the unit of ``sigma``.
    """
    omega = rng.standard_normal((n_dims, _N_FEATURES)) / corr_length_m
    phase = rng.uniform(0.0, 2.0 * math.pi, (n_dims, _N_FEATURES))
    if period_m is not None and period_m > 0:
        base = 2.0 * math.pi / period_m
        omega = np.round(omega / base) * base
    s = np.asarray(s_m, dtype=np.float64)
    values = np.cos(s[:, None, None] * omega[None] + phase[None]).sum(axis=2)
    return sigma * math.sqrt(2.0 / _N_FEATURES) * values


def pose_error_along(
    arc_m: FloatArray, config: SimulatorConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Pose error of a tour at route distances ``arc_m``: bias + smooth drift + white jitter.

    ``config`` must be :meth:`SimulatorConfig.resolved`. Returns ``(error, bias)``: (F, 3) and
    (3,) as (dx_m, dy_m, dheading_deg) in CRS metres and degrees of grid heading.
    """
    sig_xy = np.array([config.pose_bias_xy_sigma_m, config.pose_bias_xy_sigma_m, config.pose_bias_heading_sigma_deg])
    bias = rng.standard_normal(3) * sig_xy
    drift_xy = smooth_process(arc_m, config.pose_drift_xy_sigma_m, config.pose_drift_corr_length_m, 2, rng)
    drift_h = smooth_process(arc_m, config.pose_drift_heading_sigma_deg, config.pose_drift_corr_length_m, 1, rng)
    jitter_sig = np.array(
        [config.pose_jitter_xy_sigma_m, config.pose_jitter_xy_sigma_m, config.pose_jitter_heading_sigma_deg]
    )
    jitter = rng.standard_normal((len(arc_m), 3)) * jitter_sig
    return bias + np.column_stack([drift_xy, drift_h]) + jitter, bias


# ------------------------------------------------------------------------------------------------
# Perception
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _GroundTruth:
    """Ground-truth elements with their shapely geometries and a spatial index (CRS metres)."""

    elements: tuple[MapElement, ...]
    geoms: np.ndarray  # (E,) shapely LineString / Polygon
    tree: shapely.STRtree

    @classmethod
    def from_road_map(cls, road_map: RoadMap) -> _GroundTruth:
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
    omega = rng.standard_normal((n, 2, _N_FEATURES)) / config.vertex_smooth_corr_length_m
    phase = rng.uniform(0.0, 2.0 * math.pi, (n, 2, _N_FEATURES))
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
        flat = flat + sigma * math.sqrt(2.0 / _N_FEATURES) * waves.sum(axis=2)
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


# ------------------------------------------------------------------------------------------------
# Tours
# ------------------------------------------------------------------------------------------------


def simulate_tours_with_truth(
    road_map: RoadMap, config: SimulatorConfig, n_tours: int, seed: int, vehicle_prefix: str = "sim"
) -> list[SimulatedTour]:
    """Simulate ``n_tours`` tours on a road map, with the truth behind each.

    Tour ``i`` depends only on ``(seed, i)`` and the config, not on ``n_tours``. Tour ids are
    ``f"{vehicle_prefix}-{seed}-{i:05d}"``; vehicles ``f"{vehicle_prefix}-veh{i % n_vehicles:03d}"``.
    Raises ``ValueError`` for a negative count or seed, or a map without a drivable lane.
    """
    if n_tours < 0 or seed < 0:
        raise ValueError("n_tours and seed must be >= 0")
    if n_tours == 0:
        return []
    graph = LaneGraph.from_road_map(road_map)
    truth = _GroundTruth.from_road_map(road_map)
    projector = Projector(road_map.crs)
    resolved = config.resolved()
    return [_simulate_one(graph, truth, projector, resolved, seed, i, vehicle_prefix) for i in range(n_tours)]


def simulate_tours(
    road_map: RoadMap, config: SimulatorConfig, n_tours: int, seed: int, vehicle_prefix: str = "sim"
) -> list[Tour]:
    """Simulated ``gnmap-tour/1`` records; see :func:`simulate_tours_with_truth`."""
    return [s.tour for s in simulate_tours_with_truth(road_map, config, n_tours, seed, vehicle_prefix)]


def _simulate_one(
    graph: LaneGraph,
    truth: _GroundTruth,
    projector: Projector,
    config: SimulatorConfig,
    seed: int,
    index: int,
    vehicle_prefix: str,
) -> SimulatedTour:
    route_rng, pose_rng, perception_rng, frame_rng, clock_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([seed, index]).spawn(5)
    )
    route = graph.sample_route(
        float(route_rng.uniform(*config.route_length_m)), route_rng, config.avoid_u_turns, config.u_turn_angle_deg
    )
    arc, xy_true, heading_true = frame_stations(route, config.frame_spacing_m, config.heading_smoothing_m)
    error, bias = pose_error_along(arc, config, pose_rng)
    true_xy_m_grid_heading_deg = np.column_stack([xy_true, heading_true])
    reported_xy_m_grid_heading_deg = true_xy_m_grid_heading_deg + error
    reported_xy_m_grid_heading_deg[:, 2] = _wrap_360(reported_xy_m_grid_heading_deg[:, 2])
    true_poses = _sanitize_heading(projector.pose_from_xy_yaw(xy_true, heading_true))
    reported_poses = _sanitize_heading(
        projector.pose_from_xy_yaw(reported_xy_m_grid_heading_deg[:, :2], reported_xy_m_grid_heading_deg[:, 2])
    )
    ego_from_world = projector.ego_from_world(true_poses)

    observed = _observed_ground_truth(truth, ego_from_world, config.sensor)
    in_range = [truth.elements[i] for i in observed]
    perceived, detected = perceive_elements(in_range, observed, config, perception_rng)
    perceived += sample_ghosts(route, in_range, config, perception_rng)
    frame_elements, frame_sources = render_frames(perceived, ego_from_world, config, frame_rng)

    started_ns = (
        _parse_utc(config.start_time_utc)
        + round((index + 0.5 * float(clock_rng.random())) * config.tour_interval_s * 1000) * 1_000_000
    )
    timestamps = started_ns + np.round(arc / config.speed_mps * 1e9).astype(np.int64)
    frames = tuple(
        Frame(int(ts), Pose(float(p[0]), float(p[1]), float(p[2])), tuple(els))
        for ts, p, els in zip(timestamps, reported_poses, frame_elements, strict=True)
    )
    tour = Tour(
        tour_id=f"{vehicle_prefix}-{seed}-{index:05d}",
        vehicle_id=f"{vehicle_prefix}-veh{index % config.n_vehicles:03d}",
        started_at=_format_utc(started_ns),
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


def _observed_ground_truth(truth: _GroundTruth, ego_from_world: Affine2D, sensor: SensorRange) -> list[int]:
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


def _wrap_360(deg: FloatArray) -> FloatArray:
    """Degrees into [0, 360) (``np.mod`` alone can return 360.0 for tiny negatives)."""
    wrapped = np.mod(deg, 360.0)
    return np.where(wrapped >= 360.0, 0.0, wrapped)


def _sanitize_heading(poses: FloatArray) -> FloatArray:
    out = poses.copy()
    out[:, 2] = _wrap_360(out[:, 2])
    return out


def _parse_utc(text: str) -> int:
    """ISO 8601 timestamp (``Z`` or offset; naive means UTC) -> integer ns since the epoch."""
    dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    delta = dt - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def _format_utc(ns: int) -> str:
    """Integer ns since the epoch -> ``YYYY-MM-DDTHH:MM:SS.mmmZ``."""
    dt = datetime(1970, 1, 1, tzinfo=UTC) + timedelta(microseconds=ns // 1000)
    return dt.isoformat(timespec="milliseconds").replace("+00:00", "Z")

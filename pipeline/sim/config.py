"""The simulator's knobs: :class:`SimulatorConfig`, its presets (noiseless, randomized) and how
the noise scales fold into the knobs (:meth:`SimulatorConfig.resolved`).

See ``docs/simulator.md`` for the error model and every knob.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from pipeline.core.tours import SensorRange, utc_ns
from pipeline.ingest.gnmap_tour import MAX_POINT_RANGE_M  # the format's rule: simulated tours must pass ingest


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
    #: Constant lateral offset of everything a tour perceives, in its ego frame (a camera's
    #: extrinsic calibration error, which pose correction cannot see), metres (1 sigma; 0: off).
    lateral_offset_sigma_m: float = 0.0
    #: Stretches of route where the perception outputs nothing (a truck in front, sun glare), per
    #: km of route (Poisson; 0: off). Unlike ``flicker_miss_prob`` the misses are contiguous.
    stretch_miss_rate_per_km: float = 0.0
    #: (min, max) length of a blind stretch, metres.
    stretch_miss_length_m: tuple[float, float] = (20.0, 80.0)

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
        for name in (
            "route_length_m",
            "ghost_line_length_m",
            "ghost_copy_shift_m",
            "ghost_crossing_length_m",
            "stretch_miss_length_m",
        ):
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
        parse_utc(self.start_time_utc)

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
    "lateral_offset_sigma_m",
    "stretch_miss_rate_per_km",
)
#: Knobs that are error probabilities (scaled and clamped to [0, 1]).
_RATE_KNOBS: tuple[str, ...] = ("flicker_miss_prob", "range_miss_prob", "confusion_prob")
_MAX_TRUNCATION = 0.45


def parse_utc(text: str) -> int:
    """ISO 8601 timestamp (``Z`` or offset; naive means UTC) -> integer ns since the epoch."""
    return utc_ns(text)

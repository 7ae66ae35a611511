"""Where a simulated vehicle drives: the lane graph, random routes along it, how many routes cover a
map, and the frame stations along a route (CRS metres, grid headings in degrees)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.core.elements import FloatArray
from pipeline.core.geometry import (
    angle_between_deg,
    cumulative_length,
    cut_polyline,
    drop_repeated,
    end_direction,
    points_at,
    wrap_360,
)
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.road_map import RoadMap

#: Reach of the lane end directions that give the turn angle of a lane transition, metres.
_TURN_REACH_M = 2.0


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
    heading = wrap_360(np.degrees(np.arctan2(d[:, 0], d[:, 1])))
    return arc, xy, heading

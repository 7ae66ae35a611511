"""Tiny hand-built road maps for the simulator tests (no dependency on map generators)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.projection import Projector, utm_crs_for_lonlat
from pipeline.sim.maps.road_map import Lane, RoadMap

ORIGIN_LONLAT = (8.4037, 49.0069)  # Karlsruhe
CRS = utm_crs_for_lonlat(*ORIGIN_LONLAT)


def origin_xy() -> np.ndarray:
    return Projector(CRS).xy_m_from_lonlat(np.array([ORIGIN_LONLAT]))[0]


def straight_road_map(half_length_m: float = 200.0) -> RoadMap:
    """Two opposite straight lanes along +x (U-turn only at the ends), a split divider, two
    boundaries and one crossing, around the origin in UTM 32N."""
    x0, y0 = origin_xy()
    L = half_length_m
    east = np.array([[x0 - L, y0 - 1.75], [x0 + L, y0 - 1.75]])
    west = np.array([[x0 + L, y0 + 1.75], [x0 - L, y0 + 1.75]])
    elements = [
        MapElement(Category.DIVIDER, np.array([[x0 - L, y0], [x0 - 5, y0]])),
        MapElement(Category.DIVIDER, np.array([[x0 + 5, y0], [x0 + 80, y0], [x0 + L, y0]])),
        MapElement(Category.BOUNDARY, np.array([[x0 - L, y0 - 3.5], [x0 + L, y0 - 3.5]])),
        MapElement(Category.BOUNDARY, np.array([[x0 - L, y0 + 3.5], [x0 + L, y0 + 3.5]])),
        MapElement(
            Category.PED_CROSSING,
            np.array([[x0 - 2, y0 - 3.5], [x0 + 2, y0 - 3.5], [x0 + 2, y0 + 3.5], [x0 - 2, y0 + 3.5]]),
        ),
    ]
    lanes = [Lane(0, east, (1,)), Lane(1, west, (0,))]
    return RoadMap("straight", VectorMap(CRS, elements), lanes, ORIGIN_LONLAT)


def grid_road_map(n_blocks: int = 3, block_m: float = 100.0) -> RoadMap:
    """A Manhattan grid of two-lane roads with turns at every node (lanes may U-turn)."""
    x0, y0 = origin_xy()
    nodes = [(i, j) for i in range(n_blocks + 1) for j in range(n_blocks + 1)]
    edges = [((i, j), (i + 1, j)) for i, j in nodes if i < n_blocks]
    edges += [((i, j), (i, j + 1)) for i, j in nodes if j < n_blocks]
    lanes_by_start: dict[tuple[int, int], list[int]] = {}
    lane_defs: list[tuple[np.ndarray, tuple[int, int]]] = []
    elements: list[MapElement] = []
    for a, b in edges:
        pa = np.array([x0 + a[0] * block_m, y0 + a[1] * block_m])
        pb = np.array([x0 + b[0] * block_m, y0 + b[1] * block_m])
        d = (pb - pa) / np.linalg.norm(pb - pa)
        n = np.array([-d[1], d[0]])
        for start, end, sign in ((pa, pb, -1.0), (pb, pa, 1.0)):
            lanes_by_start.setdefault((a if start is pa else b), []).append(len(lane_defs))
            lane_defs.append((np.array([start + sign * 1.75 * n, end + sign * 1.75 * n]), b if start is pa else a))
        s, e = pa + 9 * d, pb - 9 * d
        elements.append(MapElement(Category.DIVIDER, np.array([s, (s + e) / 2, e])))
        for side in (-3.5, 3.5):
            elements.append(MapElement(Category.BOUNDARY, np.array([s + side * n, e + side * n])))
        for c in (pa + 6.5 * d, pb - 6.5 * d):
            corners = [c - 2 * d - 3.5 * n, c + 2 * d - 3.5 * n, c + 2 * d + 3.5 * n, c - 2 * d + 3.5 * n]
            elements.append(MapElement(Category.PED_CROSSING, np.array(corners)))
    lanes = [Lane(i, xy, tuple(lanes_by_start[end])) for i, (xy, end) in enumerate(lane_defs)]
    return RoadMap(f"grid{n_blocks}", VectorMap(CRS, elements), lanes, ORIGIN_LONLAT)


@pytest.fixture(scope="module")
def straight() -> RoadMap:
    return straight_road_map()


@pytest.fixture(scope="module")
def grid() -> RoadMap:
    return grid_road_map()


def loop_road_map(with_reverse: bool) -> RoadMap:
    sq = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]]) + origin_xy()
    lanes = [Lane(i, np.array([sq[i], sq[(i + 1) % 4]]), ((i + 1) % 4,)) for i in range(4)]
    if with_reverse:  # lanes 4..7 run the loop backwards; every lane may also U-turn
        lanes = [Lane(i, lane.centerline_xy_m, ((i + 1) % 4, 4 + i)) for i, lane in enumerate(lanes)]
        lanes += [Lane(4 + i, np.array([sq[(i + 1) % 4], sq[i]]), ((i - 1) % 4 + 4, i)) for i in range(4)]
    return RoadMap("loop", VectorMap(CRS, []), lanes, ORIGIN_LONLAT)

"""Read an Argoverse 2 map archive ("log map archive" JSON) into a ground-truth :class:`RoadMap`.

Frames: the archive's coordinates are metres in the AV2 *city frame* (x east, y north of the
city's origin, in the city's UTM zone), as av2-api's ``geometry/utm.py`` defines them; everything
returned is in that UTM zone's CRS (``EPSG:326NN``), metres: ``xy_utm_m = xy_city_m +
utm(origin)``. The heights (``z``) are dropped.

The class rule (:class:`AV2ClassRule`, documented in ``docs/ground-truth.md``, "Argoverse 2"),
the usual one of the online-mapping literature:

* **divider**: a lane segment's left or right boundary whose mark type is painted (not ``NONE``);
  a boundary shared by two neighbouring segments is taken once, and pieces that meet end to
  end (exactly two ends at a point) are chained (``shapely.line_merge``);
* **boundary**: the outline of the drivable area, after the archive's drivable-area polygons are
  unioned (their shared edges are not road edges), holes included, without the straight cuts
  where the archive crops the areas at the map's extent;
* **ped_crossing**: the quadrilateral of a crossing's two long edges (``edge1``, ``edge2``), the
  second edge reversed when that makes the outline simple.

**Lanes** (for the simulator) are the ``VEHICLE`` and ``BUS`` segments: centre line = the mean of
the two boundaries at equal normalised arc length; successors as the archive gives them.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from pipeline.core.elements import Category, FloatArray, MapElement, VectorMap
from pipeline.core.geometry import ccw_exterior, drop_repeated
from pipeline.core.projection import Projector
from pipeline.sim.maps.lanelet2 import centerline_from_bounds
from pipeline.sim.maps.road_map import Lane, RoadMap

#: Each AV2 city's origin (lat, lon) and UTM zone (north), from av2-api ``src/av2/geometry/utm.py``.
CITY_ORIGINS: dict[str, tuple[float, float, int]] = {
    "ATX": (30.27464237939507, -97.7404457407424, 14),
    "DTW": (42.29993066912924, -83.17555750783717, 17),
    "MIA": (25.77452579915163, -80.19656914449405, 17),
    "PAO": (37.416065, -122.13571963362166, 10),
    "PIT": (40.44177902989321, -80.01294377242584, 17),
    "WDC": (38.889377, -77.0355047439081, 18),
}
#: The city code in an archive's file name: ``log_map_archive_<log>____PIT_city_47896.json``.
_CITY_IN_NAME = re.compile(r"____([A-Z]{3})_city_\d+")


@dataclass(frozen=True, slots=True)
class AV2ClassRule:
    """Which AV2 map primitives become which :class:`Category`.

    Attributes:
        divider_mark_types: lane-boundary mark types that are painted lines (every AV2 type but
            ``NONE``: white and yellow, solid, dashed and double lines; ``SOLID_BLUE`` marks
            parking).
        lane_types: segment types that become simulator lanes.
        min_crossing_area_m2: smaller crossing outlines are dropped as degenerate.
        merge_chains: chain dividers that meet end to end.
        crop_edge_tolerance_m: drivable-area edges within this of the map's bounding box are the
            archive's crop, not road edges, and are dropped.
        min_boundary_length_m: shorter boundary pieces (left between two crop cuts) are dropped.
    """

    divider_mark_types: frozenset[str] = frozenset(
        {
            "DASH_SOLID_WHITE",
            "DASH_SOLID_YELLOW",
            "DASHED_WHITE",
            "DASHED_YELLOW",
            "DOUBLE_DASH_WHITE",
            "DOUBLE_DASH_YELLOW",
            "DOUBLE_SOLID_WHITE",
            "DOUBLE_SOLID_YELLOW",
            "SOLID_DASH_WHITE",
            "SOLID_DASH_YELLOW",
            "SOLID_WHITE",
            "SOLID_YELLOW",
        }
    )
    lane_types: frozenset[str] = frozenset({"VEHICLE", "BUS"})
    min_crossing_area_m2: float = 0.5
    merge_chains: bool = True
    crop_edge_tolerance_m: float = 0.05
    min_boundary_length_m: float = 1.0


DEFAULT_AV2_RULE = AV2ClassRule()


def is_av2_map_archive(obj: object) -> bool:
    """Whether a parsed JSON object is an AV2 map archive (how ``--map FILE`` sniffs it)."""
    return isinstance(obj, dict) and "lane_segments" in obj and "drivable_areas" in obj


def city_of(path: str | os.PathLike[str]) -> str:
    """The AV2 city code in an archive's file name (``ValueError`` if there is none)."""
    found = _CITY_IN_NAME.search(Path(path).name)
    if found is None or found.group(1) not in CITY_ORIGINS:
        raise ValueError(
            f"{path}: no AV2 city code (one of {', '.join(CITY_ORIGINS)}) in the file name"
            " ('..._____PIT_city_47896.json'); name the city: av2:CITY:FILE"
        )
    return found.group(1)


def read_av2_map_archive(
    path: str | os.PathLike[str], city: str | None = None, rule: AV2ClassRule = DEFAULT_AV2_RULE
) -> RoadMap:
    """The ground truth and lanes of an AV2 map archive, in the city's UTM CRS.

    Args:
        path: the archive (``log_map_archive_*.json``).
        city: the AV2 city code (``PIT`` ...); default: from the file name.
        rule: the class rule.

    Raises:
        ValueError: not an AV2 map archive, or no city.
    """
    obj = json.loads(Path(path).read_text(encoding="utf-8"))
    if not is_av2_map_archive(obj):
        raise ValueError(f"{path}: not an Argoverse 2 map archive (no lane_segments / drivable_areas)")
    code = (city or city_of(path)).upper()
    if code not in CITY_ORIGINS:
        raise ValueError(f"unknown AV2 city {code!r}; have {', '.join(CITY_ORIGINS)}")
    lat, lon, zone = CITY_ORIGINS[code]
    projector = Projector(f"EPSG:{32600 + zone}")
    origin_utm_m = projector.xy_m_from_lonlat(np.array([[lon, lat]]))[0]

    def utm(points: list[dict[str, float]]) -> FloatArray:
        city_m = np.array([[p["x"], p["y"]] for p in points], dtype=np.float64).reshape(-1, 2)
        return drop_repeated(city_m + origin_utm_m)

    segments = obj["lane_segments"].values()
    elements = [
        *_dividers(segments, utm, rule),
        *_boundaries(obj["drivable_areas"].values(), utm, rule),
        *_crossings(obj["pedestrian_crossings"].values(), utm, rule),
    ]
    lanes = _lanes(segments, utm, rule)
    name = f"av2-{code.lower()}-{Path(path).stem.rsplit('_', 1)[-1]}"
    return RoadMap(name, VectorMap(projector.crs, elements), lanes, (lon, lat))


def _dividers(segments: Any, utm: Any, rule: AV2ClassRule) -> list[MapElement]:
    seen: set[tuple[tuple[float, float], ...]] = set()
    pieces: list[FloatArray] = []
    for seg in segments:
        for side in ("left", "right"):
            if seg[f"{side}_lane_mark_type"] not in rule.divider_mark_types:
                continue
            xy = utm(seg[f"{side}_lane_boundary"])
            if len(xy) < 2:
                continue
            key = tuple(map(tuple, np.round(xy, 2)))
            key = min(key, key[::-1])  # a boundary shared by neighbours, stored either way
            if key not in seen:
                seen.add(key)
                pieces.append(xy)
    if rule.merge_chains and pieces:
        merged = shapely.line_merge(shapely.MultiLineString(pieces))
        parts = shapely.get_parts(merged)
        pieces = [np.asarray(shapely.get_coordinates(p), dtype=np.float64) for p in parts]
    return [MapElement(Category.DIVIDER, xy) for xy in pieces if len(xy) >= 2]


def _boundaries(areas: Any, utm: Any, rule: AV2ClassRule) -> list[MapElement]:
    polygons = [shapely.Polygon(utm(a["area_boundary"])) for a in areas if len(a["area_boundary"]) >= 3]
    if not polygons:
        return []
    union = shapely.union_all([shapely.make_valid(p) for p in polygons])
    rings = [
        ring
        for poly in shapely.get_parts(union)
        if isinstance(poly, shapely.Polygon)
        for ring in (poly.exterior, *poly.interiors)
    ]
    # The archive's areas are cut at the map's extent: those straight cuts are no road edge.
    cut = shapely.box(*union.bounds).boundary.buffer(rule.crop_edge_tolerance_m)
    edges = shapely.line_merge(shapely.difference(shapely.MultiLineString(rings), cut))
    out = []
    for part in shapely.get_parts(edges):
        xy = np.asarray(shapely.get_coordinates(part), dtype=np.float64)
        if len(xy) >= 2 and part.length >= rule.min_boundary_length_m:
            out.append(MapElement(Category.BOUNDARY, xy))  # a whole ring: its first point repeated last
    return out


def _crossings(crossings: Any, utm: Any, rule: AV2ClassRule) -> list[MapElement]:
    out = []
    for c in crossings:
        e1, e2 = utm(c["edge1"]), utm(c["edge2"])
        if len(e1) < 2 or len(e2) < 2:
            continue
        outline = np.concatenate([e1, e2[::-1]])
        if not shapely.Polygon(outline).is_valid:  # edges stored against each other: a bow tie
            outline = np.concatenate([e1, e2])
        poly = shapely.Polygon(outline)
        if poly.is_valid and poly.area >= rule.min_crossing_area_m2:
            out.append(MapElement(Category.PED_CROSSING, ccw_exterior(poly)))
    return out


def _lanes(segments: Any, utm: Any, rule: AV2ClassRule) -> list[Lane]:
    lanes = []
    for seg in segments:
        if seg["lane_type"] not in rule.lane_types:
            continue
        left, right = utm(seg["left_lane_boundary"]), utm(seg["right_lane_boundary"])
        if len(left) < 2 or len(right) < 2:
            continue
        centre = centerline_from_bounds(left, right)
        lanes.append(Lane(int(seg["id"]), centre, tuple(int(s) for s in seg.get("successors") or ())))
    known = {lane.lane_id for lane in lanes}
    return [Lane(la.lane_id, la.centerline_xy_m, tuple(s for s in la.successors if s in known)) for la in lanes]

"""The Karlsruhe example map (Lanelet2's ``mapping_example.osm``): its four patches and how they split.

The split is disjoint by geography: every quality figure is computed on patch ``A``
(:data:`KARLSRUHE_TEST_PATCHES`); ``B``, ``C``, ``D`` (:data:`KARLSRUHE_TRAIN_PATCHES`) are for
training only. The file itself is found through the registry
(:data:`~pipeline.sim.maps.real_maps.KARLSRUHE`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString

from pipeline.core.elements import VectorMap, element_geometry
from pipeline.core.projection import Projector
from pipeline.sim.maps.lanelet2 import read_lanelet2_osm
from pipeline.sim.maps.real_maps import KARLSRUHE, locate_real_map
from pipeline.sim.maps.road_map import Lane, RoadMap

#: Centres (lon, lat degrees) of the four disconnected patches of the Karlsruhe example map, from
#: the data set's README: A west roundabout + arterial, B north, C one intersection, D straight road.
KARLSRUHE_PATCH_CENTRES_LONLAT: dict[str, tuple[float, float]] = {
    "A": (8.41968, 49.00426),
    "B": (8.42706, 49.00898),
    "C": (8.43748, 49.00517),
    "D": (8.45782, 49.00779),
}

#: Held-out patch for every quality figure (largest; has all three classes).
KARLSRUHE_TEST_PATCHES: tuple[str, ...] = ("A",)
#: Patches for training only.
KARLSRUHE_TRAIN_PATCHES: tuple[str, ...] = ("B", "C", "D")


def split_patches(
    road_map: RoadMap,
    centres_lonlat: Mapping[str, tuple[float, float]] = KARLSRUHE_PATCH_CENTRES_LONLAT,
    link_distance_m: float = 60.0,
    name_prefix: str = "karlsruhe",
) -> dict[str, RoadMap]:
    """Split a map into its geographically disconnected patches, named by the nearest centre.

    Elements and lane centre lines closer than about ``link_distance_m`` (whose buffers of half
    that distance touch) are connected; each connected component is named after the centre
    (lon, lat degrees) nearest to it. Components nearest to the same centre are merged, and a
    centre without a component is absent from the result.

    Returns:
        ``{letter: RoadMap}`` with names ``f"{name_prefix}-{letter}"``, each holding only its own
        elements and lanes (successors pruned to lanes of the patch), ``origin_lonlat_deg`` the
        centre of the patch's bounding box. Empty for an empty map.
    """
    if not centres_lonlat:
        raise ValueError("need at least one patch centre")
    elements = road_map.elements.elements
    geoms = [element_geometry(e) for e in elements] + [LineString(lane.centerline_xy_m) for lane in road_map.lanes]
    if not geoms:
        return {}
    # Connected components of the union of half-distance buffers (a coarse buffer: 8 segments per
    # circle, so the link distance is honoured to within 8 %).
    blobs = shapely.get_parts(shapely.union_all(shapely.buffer(geoms, link_distance_m / 2, quad_segs=2)))
    geom_idx, blob_idx = shapely.STRtree(blobs).query(geoms, predicate="intersects")
    blob_of = np.full(len(geoms), -1, dtype=np.int64)
    blob_of[geom_idx] = blob_idx  # every geometry lies inside exactly one blob
    projector = Projector(road_map.crs)
    letters = list(centres_lonlat)
    centre_pts = shapely.points(projector.xy_m_from_lonlat(np.array([centres_lonlat[k] for k in letters])))
    letter_of_blob = [letters[int(np.argmin(shapely.distance(centre_pts, blob)))] for blob in blobs]
    members_by_letter: dict[str, list[int]] = defaultdict(list)
    for k, blob in enumerate(blob_of):
        members_by_letter[letter_of_blob[int(blob)]].append(k)
    n_el = len(elements)
    out: dict[str, RoadMap] = {}
    for letter in sorted(members_by_letter):
        members = sorted(members_by_letter[letter])
        patch_elements = [elements[k] for k in members if k < n_el]
        patch_lanes = [road_map.lanes[k - n_el] for k in members if k >= n_el]
        lane_ids = {lane.lane_id for lane in patch_lanes}
        patch_lanes = [
            Lane(ln.lane_id, ln.centerline_xy_m, tuple(s for s in ln.successors if s in lane_ids)) for ln in patch_lanes
        ]
        pts = np.concatenate([geoms[k].coords if k >= n_el else elements[k].xy_m for k in members])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre_lonlat = projector.lonlat_from_xy_m(((lo + hi) / 2)[None])[0]
        name = f"{name_prefix}-{letter}"
        out[letter] = RoadMap(
            name=name,
            elements=VectorMap(road_map.crs, patch_elements, name),
            lanes=patch_lanes,
            origin_lonlat_deg=(float(centre_lonlat[0]), float(centre_lonlat[1])),
        )
    return out


@lru_cache(maxsize=4)
def _karlsruhe_patches(path: Path) -> dict[str, RoadMap]:
    road_map = read_lanelet2_osm(path, name="karlsruhe")
    return split_patches(road_map, KARLSRUHE_PATCH_CENTRES_LONLAT, name_prefix="karlsruhe")


def load_karlsruhe_patches(data_dir: Path | None = None) -> dict[str, RoadMap]:
    """All four Karlsruhe patches ``{"A": RoadMap, ...}`` in ``EPSG:32632`` metres.

    Parsed once per process and file (cached): treat the maps as read-only.
    """
    return _karlsruhe_patches(locate_real_map(KARLSRUHE, data_dir))


def load_karlsruhe(split: str, data_dir: Path | None = None) -> list[RoadMap]:
    """The Karlsruhe patches of one split: ``"test"`` (patch A) or ``"train"`` (B, C, D).

    Raises:
        ValueError: unknown split.
        FileNotFoundError: the map file is not available (see :func:`locate_real_map`).
    """
    letters = {"test": KARLSRUHE_TEST_PATCHES, "train": KARLSRUHE_TRAIN_PATCHES}.get(split)
    if letters is None:
        raise ValueError(f"unknown split {split!r}; expected 'train' or 'test'")
    patches = load_karlsruhe_patches(data_dir)
    return [patches[k] for k in letters]

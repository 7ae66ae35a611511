"""Load a ground-truth map from what a user names on the command line.

``procedural`` (the embedded default city), a Lanelet2 ``.osm`` file, an Argoverse 2 map archive
(``av2:FILE``, ``av2:CITY:FILE``, or a ``.json`` file that is one), a GeoJSON map, or a
registered real map (``karlsruhe``, ``karlsruhe-A`` ...). The region's CRS is chosen here, once,
and returned with the map.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.core.elements import VectorMap
from pipeline.core.projection import Projector
from pipeline.ingest.geojson_maps import vector_map_from_geojson
from pipeline.sim.maps.av2 import is_av2_map_archive, read_av2_map_archive
from pipeline.sim.maps.karlsruhe import load_karlsruhe_patches
from pipeline.sim.maps.lanelet2 import read_lanelet2_osm
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.maps.road_map import RoadMap

#: The embedded default: a procedural city no training run has seen (training uses other seeds).
DEFAULT_CITY_SEED = 7


def default_city(size_m: float = 500.0, seed: int = DEFAULT_CITY_SEED) -> RoadMap:
    """The bundled default city (no network, no data files)."""
    return generate_city(CityConfig(seed=seed, size_m=(size_m, size_m)))


def load_road_map(spec: str, *, city_size_m: float = 500.0, city_seed: int = DEFAULT_CITY_SEED) -> RoadMap:
    """A drivable ground-truth map: ``procedural``, ``karlsruhe[-X]``, a Lanelet2 ``.osm`` path or an
    AV2 map archive (``av2:[CITY:]FILE``, or a ``.json`` archive)."""
    if spec.startswith("av2:"):
        rest = spec[len("av2:") :]
        city, sep, file = rest.partition(":")
        if sep and len(city) == 3 and city.isalpha():
            return read_av2_map_archive(Path(file), city)
        return read_av2_map_archive(Path(rest))
    if spec == "procedural":
        return default_city(city_size_m, city_seed)
    if spec.startswith("karlsruhe"):
        patches = load_karlsruhe_patches()
        if spec == "karlsruhe":
            raise ValueError("name a patch: karlsruhe-A, karlsruhe-B, karlsruhe-C or karlsruhe-D")
        letter = spec.split("-", 1)[1].upper()
        if letter not in patches:
            raise ValueError(f"unknown Karlsruhe patch {letter!r}; have {sorted(patches)}")
        return patches[letter]
    path = Path(spec)
    if path.suffix.lower() == ".osm":
        return read_lanelet2_osm(path)
    if path.suffix.lower() == ".json" and path.is_file() and is_av2_map_archive(json.loads(path.read_text())):
        return read_av2_map_archive(path)
    raise ValueError(
        f"cannot drive on {spec!r}: give 'procedural', 'karlsruhe-A'..'-D', a Lanelet2 .osm file or an AV2 map"
        " archive (av2:FILE)"
    )


def load_ground_truth(path: Path) -> tuple[VectorMap, Projector]:
    """Ground truth for evaluation: a Lanelet2 ``.osm`` map, an AV2 map archive (sniffed) or a
    GeoJSON FeatureCollection.

    The CRS is the UTM zone of the map's centre (an AV2 archive's: its city's zone).
    """
    if path.suffix.lower() == ".osm":
        road_map = read_lanelet2_osm(path)
        return road_map.elements, Projector(road_map.crs)
    obj = json.loads(path.read_text())
    if is_av2_map_archive(obj):
        road_map = read_av2_map_archive(path)
        return road_map.elements, Projector(road_map.crs)
    lon, lat = _lonlat_centre(obj)
    projector = Projector.for_lonlat(lon, lat)
    return vector_map_from_geojson(obj, projector), projector


def _lonlat_centre(obj: object) -> tuple[float, float]:
    """Mean of the bounding box of every coordinate pair in a GeoJSON object."""
    coords: list[list[float]] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            if "coordinates" in node:
                flat = np.asarray(node["coordinates"], dtype=object)
                coords.extend(_pairs(flat.tolist()))
            for value in node.values():
                if isinstance(value, dict | list):
                    walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(obj)
    if not coords:
        raise ValueError("the GeoJSON has no coordinates")
    arr = np.asarray(coords, dtype=np.float64)[:, :2]
    lo, hi = arr.min(axis=0), arr.max(axis=0)
    return float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2)


def _pairs(node: object) -> list[list[float]]:
    if isinstance(node, list) and node and all(isinstance(v, int | float) for v in node):
        return [list(node)]
    out: list[list[float]] = []
    if isinstance(node, list):
        for v in node:
            out.extend(_pairs(v))
    return out

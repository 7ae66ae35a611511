"""Plain functions behind the service's flows (no Prefect, no database): what ingest stores per
tile, the input fingerprint of a tile, and the per-tile fusion from stored observations.

Frames: everything here is in the region's metric CRS (``xy_m``), metres.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyproj

from pipeline.elements import Category, MapElement
from pipeline.fusion.base import FusionMethod, has_exclusive_classes
from pipeline.observations import IndexedTour, RasterConfig, observe_tile, tiles_of_tour
from pipeline.projection import utm_crs_for_lonlat
from pipeline.tiles import TileGrid, TileKey
from pipeline.timing import count, timed
from pipeline.tour_format import GeoTour, tour_to_json
from pipeline.tours import Tour, WorldTour
from pipeline.vectorize import VectorizeConfig, vectorize_tile


@dataclass(frozen=True, slots=True)
class RegionSpec:
    """A region: its CRS (chosen once) and the lon/lat box tours must fall in."""

    name: str
    crs: str
    lonlat_bounds_deg: tuple[float, float, float, float]


def region_for_first_tour(name: str, lon_deg: float, lat_deg: float, crs: str | None = None) -> RegionSpec:
    """Choose a region's CRS once, from configuration or the first tour's first position.

    The extent is the CRS's area of use (a UTM zone: 6 deg of longitude) grown by 1 deg, beyond
    which UTM distortion is no longer negligible for map production.
    """
    crs = crs or utm_crs_for_lonlat(lon_deg, lat_deg)
    area = pyproj.CRS.from_user_input(crs).area_of_use
    if area is None:  # a custom CRS: 3 deg around the first tour
        bounds = (lon_deg - 3.0, lat_deg - 3.0, lon_deg + 3.0, lat_deg + 3.0)
    else:
        bounds = (area.west - 1.0, area.south - 1.0, area.east + 1.0, area.north + 1.0)
    return RegionSpec(name, crs, bounds)


def first_position(tour: Tour | GeoTour) -> tuple[float, float] | None:
    """(lon, lat) of a tour's first pose or first vertex, ``None`` if it has none."""
    if isinstance(tour, Tour):
        return (tour.frames[0].pose.lon_deg, tour.frames[0].pose.lat_deg) if tour.frames else None
    return tuple(tour.elements[0].lonlat_deg[0]) if tour.elements else None  # type: ignore[return-value]


def outside_region(tour: Tour | GeoTour, region: RegionSpec) -> str | None:
    """A reason when any position of the tour lies outside the region's lon/lat box."""
    if isinstance(tour, Tour):
        pts = np.array([[f.pose.lon_deg, f.pose.lat_deg] for f in tour.frames]).reshape(-1, 2)
    else:
        pts = np.concatenate([e.lonlat_deg for e in tour.elements]) if tour.elements else np.zeros((0, 2))
    if len(pts) == 0:
        return "the tour has no frames or elements: it falls in no tile of the region"
    lo_lon, lo_lat, hi_lon, hi_lat = region.lonlat_bounds_deg
    out = (pts[:, 0] < lo_lon) | (pts[:, 0] > hi_lon) | (pts[:, 1] < lo_lat) | (pts[:, 1] > hi_lat)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        return (
            f"position ({pts[i, 0]:.5f}, {pts[i, 1]:.5f}) falls in no tile of region {region.name!r} "
            f"({region.crs}, lon {lo_lon:.1f}..{hi_lon:.1f}, lat {lo_lat:.1f}..{hi_lat:.1f})"
        )
    return None


def tour_record(tour: Tour | GeoTour) -> dict[str, Any]:
    """The canonical record stored verbatim (and hashed)."""
    if isinstance(tour, Tour):
        return tour_to_json(tour)
    from pipeline.tour_format import geo_tour_to_geojson

    return geo_tour_to_geojson(tour)


# ------------------------------------------------------------------------- per-tile payloads


def element_to_json(e: MapElement) -> dict[str, Any]:
    return {"category": e.category.value, "xy_m": np.round(e.xy_m, 4).tolist(), "score": round(float(e.score), 4)}


def element_from_json(obj: dict[str, Any]) -> MapElement:
    return MapElement(Category(obj["category"]), np.asarray(obj["xy_m"], dtype=np.float64), float(obj["score"]))


def tile_payloads(tour: WorldTour, grid: TileGrid) -> dict[TileKey, dict[str, Any]]:
    """What a tour contributes to each tile it touches (elements and footprints near the tile)."""
    indexed = IndexedTour.of(tour)
    out: dict[TileKey, dict[str, Any]] = {}
    for key in sorted(tiles_of_tour(tour, grid)):
        box = grid.bounds_xy_m(key, with_halo=True)
        elements = indexed.elements_in(box)
        footprints = indexed.footprints_in(box)
        if not elements and not footprints:
            continue
        out[key] = {
            "elements": [element_to_json(e) for e in elements],
            "footprints_xy_m": [np.round(f, 3).tolist() for f in footprints],
        }
    return out


def world_tour_from_payload(tour_id: str, crs: str, payload: dict[str, Any]) -> WorldTour:
    return WorldTour(
        tour_id,
        crs,
        [element_from_json(e) for e in payload["elements"]],
        [np.asarray(f, dtype=np.float64) for f in payload["footprints_xy_m"]],
    )


def input_fingerprint(observations: Iterable[tuple[str, str]]) -> str:
    """sha256 over the sorted (tour_id, content_sha256) pairs observing a tile."""
    h = hashlib.sha256()
    for tour_id, sha in sorted(observations):
        h.update(f"{tour_id}\0{sha}\n".encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------ fusion


def fuse_tiles_from_payloads(
    tiles: Sequence[tuple[TileKey, Sequence[WorldTour]]],
    grid: TileGrid,
    method: FusionMethod,
    raster_config: RasterConfig | None = None,
    vectorize_config: VectorizeConfig | None = None,
) -> list[list[MapElement]]:
    """Fuse a batch of tiles; per tile its vectorised elements over the halo raster (unclipped:
    :func:`pipeline.stitch.stitch_tiles` cuts them to the tile and joins them across borders)."""
    with timed("rasterization"):
        observations = [observe_tile(list(tours), key, grid, raster_config) for key, tours in tiles]
    fuse_batch = getattr(method, "fuse_batch", None)
    live = [o for o in observations if o.n_tours > 0]
    count("model.tiles", len(live))
    count("model.tour_rasters", sum(o.n_tours for o in live))
    with timed("model"):
        probs = fuse_batch(live) if fuse_batch is not None and live else [method.fuse(o, grid) for o in live]
    by_key = {o.key: p for o, p in zip(live, probs, strict=True)}
    exclusive = has_exclusive_classes(method)
    with timed("vectorization"):
        return [
            vectorize_tile(
                by_key[o.key], grid, o.key, vectorize_config, clip_to_tile=False, exclusive_classes=exclusive
            )
            if o.key in by_key
            else []
            for o in observations
        ]


def payload_json(elements: Sequence[MapElement]) -> dict[str, Any]:
    return {"elements": [element_to_json(e) for e in elements]}


def elements_from_payload(payload: dict[str, Any]) -> list[MapElement]:
    return [element_from_json(e) for e in payload["elements"]]


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))

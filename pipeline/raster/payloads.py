"""What the service stores per tile, as JSON: a tour's contribution to each tile it touches
(elements and footprints near the tile), a tile's fused elements, and the fingerprint of a
tile's inputs that keys the fusion cache.

Frames: everything is in the region's metric CRS (``xy_m``), metres; coordinates are rounded
(elements to 0.1 mm, footprints to 1 mm) so that stored payloads are canonical.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.raster.observations import IndexedTour, tiles_of_tour


def element_to_json(e: MapElement) -> dict[str, Any]:
    out: dict[str, Any] = {
        "category": e.category.value,
        "xy_m": np.round(e.xy_m, 4).tolist(),
        "score": round(float(e.score), 4),
    }
    if e.n_tours or e.n_sensed:  # fused elements only: tour payloads (and their fingerprints) stay as they were
        out["n_tours"] = int(e.n_tours)
        out["n_sensed"] = int(e.n_sensed)
    return out


def element_from_json(obj: dict[str, Any]) -> MapElement:
    return MapElement(
        Category(obj["category"]),
        np.asarray(obj["xy_m"], dtype=np.float64),
        float(obj["score"]),
        int(obj.get("n_tours", 0)),
        int(obj.get("n_sensed", 0)),
    )


def tile_payloads(
    tour: WorldTour, grid: TileGrid, keys: Iterable[TileKey] | None = None
) -> dict[TileKey, dict[str, Any]]:
    """What a tour contributes to each tile it touches (elements and footprints near the tile).
    ``keys``: the tiles it touches, if the caller has them already (:func:`tiles_of_tour`)."""
    indexed = IndexedTour.of(tour)
    out: dict[TileKey, dict[str, Any]] = {}
    for key in sorted(tiles_of_tour(tour, grid) if keys is None else keys):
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


def world_tour_from_payload(tour_id: str, crs: str, payload: dict[str, Any], started_ns: int = 0) -> WorldTour:
    """The part of a tour one tile's payload holds, as a world tour (the fusion driver's input);
    ``started_ns``: the tour's start (the payload does not repeat it per tile)."""
    return WorldTour(
        tour_id,
        crs,
        [element_from_json(e) for e in payload["elements"]],
        [np.asarray(f, dtype=np.float64) for f in payload["footprints_xy_m"]],
        started_ns=started_ns,
    )


def payload_json(elements: Sequence[MapElement], changes: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """A tile's fused elements as stored in the fusion cache, with the changes of the world its
    tours show (as JSON, :meth:`pipeline.change.detect.TileChange.to_json`) when there are any."""
    out: dict[str, Any] = {"elements": [element_to_json(e) for e in elements]}
    if changes:
        out["changes"] = list(changes)
    return out


def elements_from_payload(payload: dict[str, Any]) -> list[MapElement]:
    """Inverse of :func:`payload_json` (up to its rounding)."""
    return [element_from_json(e) for e in payload["elements"]]


def canonical_json(obj: Any) -> str:
    """Key-sorted, compact JSON: equal objects give equal text (and hashes)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def input_fingerprint(observations: Iterable[tuple[str, str]]) -> str:
    """sha256 over the sorted (tour_id, content_sha256) pairs observing a tile."""
    h = hashlib.sha256()
    for tour_id, sha in sorted(observations):
        h.update(f"{tour_id}\0{sha}\n".encode())
    return h.hexdigest()

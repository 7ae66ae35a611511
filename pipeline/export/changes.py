"""A release's changes of the world as an RFC 7946 GeoJSON layer (``map.changes.geojson``).

One polygon feature per change (the ring around the changed place, lon/lat degrees) with its
class, kind, time and evidence; ``docs/exports.md`` documents the properties.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from typing import Any

import numpy as np

from pipeline.core.files import atomic_write
from pipeline.core.projection import Projector
from pipeline.core.tours import utc_text
from pipeline.release.changes import ChangeRow


def change_features(rows: Iterable[ChangeRow], projector: Projector, release_id: int) -> dict[str, Any]:
    """The changes as one FeatureCollection in lon/lat degrees (9 decimals)."""
    features = []
    for r in rows:
        ring = projector.lonlat_from_xy_m(r.outline_xy_m)
        closed = np.round(np.concatenate([ring, ring[:1]]), 9).tolist()
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [closed]},
                "properties": {
                    "category": r.category,
                    "kind": r.kind,
                    "since": utc_text(r.since_ns),
                    "last_before": utc_text(r.before_ns),
                    "n_before": r.n_before,
                    "n_after": r.n_after,
                    "evidence_nats": r.evidence_nats,
                    "area_m2": round(r.area_m2, 2),
                    "release": release_id,
                    "first_release": r.first_release_id,
                    "new": r.first_release_id == release_id,
                    "tile": [r.tile_ix, r.tile_iy],
                },
            }
        )
    return {"type": "FeatureCollection", "features": features}


def export_changes_geojson(
    rows: Iterable[ChangeRow], projector: Projector, release_id: int, path: str | os.PathLike[str]
) -> int:
    """Write :func:`change_features` to ``path`` atomically; returns the number of changes."""
    collection = change_features(rows, projector, release_id)
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(collection, separators=(",", ":")))
    return len(collection["features"])

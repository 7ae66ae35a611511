"""A release's list of changes of the world: the rows :mod:`db` stores, and which of them are new.

A tile's fusion reports the changes its tours show (:mod:`pipeline.change.detect`); the release
lists them per tile. The same change is seen again by every later fusion while its pre-change
tours are still in the tiles' window, so a row carries the release that first listed it: a row
of the parent release of the same tile, class and kind whose outline meets the new one is the
same change.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import shapely

from pipeline.core.elements import FloatArray

if TYPE_CHECKING:  # the change test (scipy.stats) loads only where changes are detected
    from pipeline.change.detect import TileChange


@dataclass(frozen=True, slots=True)
class ChangeRow:
    """One ``map_changes`` row without ``release_id`` (fields as :class:`TileChange`'s; the
    outline as WKB polygon, release CRS metres)."""

    first_release_id: int
    category: str
    kind: str
    tile_ix: int
    tile_iy: int
    outline_wkb: bytes
    since_ns: int
    before_ns: int
    n_before: int
    n_after: int
    evidence_nats: float
    area_m2: float

    @property
    def outline(self) -> shapely.Polygon:
        return shapely.from_wkb(self.outline_wkb)

    @property
    def outline_xy_m(self) -> FloatArray:
        """(N, 2) ring, release CRS metres, not closed."""
        return shapely.get_coordinates(self.outline.exterior)[:-1]

    @property
    def tile(self) -> tuple[int, int]:
        return self.tile_ix, self.tile_iy


def change_rows(changes: Iterable[TileChange], release_id: int, parent: Sequence[ChangeRow]) -> list[ChangeRow]:
    """The rows of a release's changes; ``parent``: the parent release's rows of the same tiles."""
    by_tile: dict[tuple[int, int, str, str], list[ChangeRow]] = {}
    for row in parent:
        by_tile.setdefault((row.tile_ix, row.tile_iy, row.category, row.kind), []).append(row)
    out = []
    for c in changes:
        outline = shapely.Polygon(np.asarray(c.outline_xy_m, dtype=np.float64))
        seen = by_tile.get((c.tile.ix, c.tile.iy, c.category.value, c.kind.value), [])
        first = next((r.first_release_id for r in seen if shapely.intersects(r.outline, outline)), release_id)
        out.append(
            ChangeRow(
                first,
                c.category.value,
                c.kind.value,
                c.tile.ix,
                c.tile.iy,
                shapely.to_wkb(outline),
                c.since_ns,
                c.before_ns,
                c.n_before,
                c.n_after,
                c.evidence_nats,
                c.area_m2,
            )
        )
    return out


def changed_area(rows: Iterable[ChangeRow], margin_m: float = 2.0) -> shapely.Geometry:
    """Where the world changed: the rows' outlines grown by ``margin_m``, as one geometry (empty
    when there is no change). A feature that moved or came or went inside it changed with the world."""
    outlines = [r.outline for r in rows]
    if not outlines:
        return shapely.Polygon()
    return shapely.union_all(shapely.buffer(np.array(outlines, dtype=object), margin_m))

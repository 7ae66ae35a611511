"""The tile grid in a region's metric CRS and the pixel frame of each tile's raster.

A tile ``(ix, iy)`` covers ``x in [ix*S, (ix+1)*S)`` and ``y in [iy*S, (iy+1)*S)`` metres of the
CRS (``S = tile_size_m``). Its raster adds a halo of ``halo_px`` pixels on every side so the model
sees context across tile borders. Pixel frame (``px``): column right (= +x), row down (= -y),
origin at the top-left corner of the *halo* raster; pixel centres at half-integers.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable
from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.core.elements import FloatArray, MapElement, element_polyline
from pipeline.core.geometry import densify


@dataclass(frozen=True, slots=True, order=True)
class TileKey:
    """A tile: the CRS it lives in and its integer indices on the grid."""

    crs: str
    ix: int
    iy: int

    def __str__(self) -> str:
        return f"{self.crs}/{self.ix}/{self.iy}"

    @classmethod
    def parse(cls, text: str) -> TileKey:
        """Inverse of ``str()``: ``"EPSG:32632/12/-4"``."""
        crs, ix, iy = text.rsplit("/", 2)
        return cls(crs, int(ix), int(iy))


@dataclass(frozen=True, slots=True)
class TileGrid:
    """Tile and raster geometry (defaults: 51.2 m tiles at 0.2 m/px = 256 x 256 px, 16 px halo).

    Attributes:
        crs: the region's metric CRS.
        tile_size_m: tile edge length, metres.
        resolution_m: pixel edge length, metres per pixel.
        halo_px: context margin added on each side of a tile raster, pixels.
    """

    crs: str
    tile_size_m: float = 51.2
    resolution_m: float = 0.2
    halo_px: int = 16

    def __post_init__(self) -> None:
        ratio = self.tile_size_m / self.resolution_m
        if abs(ratio - round(ratio)) > 1e-9 or ratio <= 0:
            raise ValueError("tile_size_m must be a positive multiple of resolution_m")
        if self.halo_px < 0:
            raise ValueError("halo_px must be >= 0")

    @property
    def tile_size_px(self) -> int:
        """Tile edge in pixels, without halo."""
        return round(self.tile_size_m / self.resolution_m)

    @property
    def raster_size_px(self) -> int:
        """Raster edge in pixels including the halo on both sides."""
        return self.tile_size_px + 2 * self.halo_px

    @property
    def halo_m(self) -> float:
        return self.halo_px * self.resolution_m

    def key_at(self, x_m: float, y_m: float) -> TileKey:
        """The tile containing a point of the CRS."""
        return TileKey(self.crs, math.floor(x_m / self.tile_size_m), math.floor(y_m / self.tile_size_m))

    def origin_xy_m(self, key: TileKey) -> tuple[float, float]:
        """Lower-left corner (xmin, ymin) of the tile proper, metres."""
        return key.ix * self.tile_size_m, key.iy * self.tile_size_m

    def bounds_xy_m(self, key: TileKey, with_halo: bool = False) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the tile, optionally grown by the halo (the raster's extent)."""
        x0, y0 = self.origin_xy_m(key)
        m = self.halo_m if with_halo else 0.0
        return x0 - m, y0 - m, x0 + self.tile_size_m + m, y0 + self.tile_size_m + m

    def owned_bounds_xy_m(self, key: TileKey) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the tile proper as the half-open box it owns when tiles are
        stitched: each edge is ``index * tile_size_m``, so a tile's max edge is bit-identical to
        its neighbour's min edge (``x0 + tile_size_m`` of :meth:`bounds_xy_m` can differ from the
        neighbour's ``x0`` in the last bit)."""
        s = self.tile_size_m
        return key.ix * s, key.iy * s, (key.ix + 1) * s, (key.iy + 1) * s

    def owned_bounds_of(self, keys: Collection[TileKey], margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the box the tiles own together (:meth:`owned_bounds_xy_m`),
        grown by ``margin_m``; ``keys`` must not be empty."""
        s = self.tile_size_m
        ix = [k.ix for k in keys]
        iy = [k.iy for k in keys]
        return (
            min(ix) * s - margin_m,
            min(iy) * s - margin_m,
            (max(ix) + 1) * s + margin_m,
            (max(iy) + 1) * s + margin_m,
        )

    def px_from_xy_m(self, key: TileKey, xy_m: FloatArray) -> FloatArray:
        """(N, 2) CRS metres -> (N, 2) (col, row) pixel coordinates of the halo raster."""
        x0, _, _, y1 = self.bounds_xy_m(key, with_halo=True)
        col = (xy_m[:, 0] - x0) / self.resolution_m
        row = (y1 - xy_m[:, 1]) / self.resolution_m
        return np.column_stack([col, row])

    def xy_m_from_px(self, key: TileKey, px: FloatArray) -> FloatArray:
        """(N, 2) (col, row) pixel coordinates of the halo raster -> (N, 2) CRS metres."""
        x0, _, _, y1 = self.bounds_xy_m(key, with_halo=True)
        return np.column_stack([x0 + px[:, 0] * self.resolution_m, y1 - px[:, 1] * self.resolution_m])

    def keys_near_elements(self, elements: Iterable[MapElement], margin_m: float = 0.0) -> set[TileKey]:
        """Tiles within ``margin_m`` of an element's drawn vertices, densified to a quarter tile.

        ``margin_m = halo_m``: the tiles whose halo raster the elements may touch; ``tile_size_m / 8``:
        a superset of the tiles the geometry intersects. With a smaller margin a segment that only
        clips a tile's corner can be missed (see :meth:`keys_covering`).
        """
        pts = [densify(element_polyline(e), self.tile_size_m / 4) for e in elements]
        if not pts:
            return set()
        xy = np.concatenate(pts)
        return self._keys_meeting_boxes(xy, xy, margin_m)

    def keys_near_footprints(self, polygons_xy_m: Iterable[FloatArray], margin_m: float = 0.0) -> set[TileKey]:
        """Tiles within ``margin_m`` of any of the convex polygons (a tour's sensed boxes).

        Samples the densified outline and a lattice inside, half a tile apart: a convex polygon
        touches exactly the tiles its outline touches plus those wholly inside it, which the
        interior samples cannot miss.
        """
        dense = [_convex_polygon_samples(p, self.tile_size_m / 2) for p in polygons_xy_m]
        if not dense:
            return set()
        xy = np.concatenate(dense)
        return self._keys_meeting_boxes(xy, xy, margin_m)

    def keys_covering(self, elements: Iterable[MapElement], margin_m: float = 0.0) -> set[TileKey]:
        """Every tile (no halo) that an element's drawn line passes within ``margin_m`` of.

        Each segment, densified to a quarter tile, contributes the tiles its bounding box grown
        by ``margin_m`` meets: a superset (a tile near a segment's bounding-box corner may not be
        touched), but never a miss. Used where a missed tile would bias a score (evaluation).
        """
        lo, hi = [], []
        for e in elements:
            xy = densify(element_polyline(e), self.tile_size_m / 4)
            lo.append(np.minimum(xy[:-1], xy[1:]) if len(xy) > 1 else xy)
            hi.append(np.maximum(xy[:-1], xy[1:]) if len(xy) > 1 else xy)
        if not lo:
            return set()
        return self._keys_meeting_boxes(np.concatenate(lo), np.concatenate(hi), margin_m)

    def _keys_meeting_boxes(self, min_xy_m: FloatArray, max_xy_m: FloatArray, margin_m: float) -> set[TileKey]:
        """Tiles meeting any of the boxes ``[min_xy_m, max_xy_m]`` (n, 2) grown by ``margin_m``."""
        if len(min_xy_m) == 0:
            return set()
        s = self.tile_size_m
        ix0 = np.floor((min_xy_m[:, 0] - margin_m) / s).astype(np.int64)
        ix1 = np.floor((max_xy_m[:, 0] + margin_m) / s).astype(np.int64)
        iy0 = np.floor((min_xy_m[:, 1] - margin_m) / s).astype(np.int64)
        iy1 = np.floor((max_xy_m[:, 1] + margin_m) / s).astype(np.int64)
        keys: set[tuple[int, int]] = set()
        for dx in range(int((ix1 - ix0).max()) + 1):
            for dy in range(int((iy1 - iy0).max()) + 1):
                ok = (ix0 + dx <= ix1) & (iy0 + dy <= iy1)
                keys.update(zip((ix0 + dx)[ok].tolist(), (iy0 + dy)[ok].tolist(), strict=True))
        return {TileKey(self.crs, ix, iy) for ix, iy in keys}


def _convex_polygon_samples(polygon_xy_m: FloatArray, step_m: float) -> FloatArray:
    """Points on a convex polygon's outline and on a lattice inside it, at most ``step_m`` apart."""
    outline = densify(np.concatenate([polygon_xy_m, polygon_xy_m[:1]]), step_m)
    lo, hi = polygon_xy_m.min(axis=0), polygon_xy_m.max(axis=0)
    gx = np.arange(lo[0], hi[0] + step_m, step_m)
    gy = np.arange(lo[1], hi[1] + step_m, step_m)
    lattice = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    inside = shapely.contains_xy(shapely.Polygon(polygon_xy_m), lattice[:, 0], lattice[:, 1])
    return np.concatenate([outline, lattice[inside]])

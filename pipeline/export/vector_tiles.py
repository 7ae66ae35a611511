"""Mapbox Vector Tiles (MVT 2.1) of a release's layers: the review page at city scale.

A page that loads a whole release as GeoJSON holds every feature in the browser at once: fine for a
demo city, not for a city of 150 km^2. Vector tiles hand the browser only what its view shows, cut
to the tile and rounded to the tile's grid (``extent`` units across a tile of the web-mercator
pyramid), so a tile's size follows the screen, not the city.

- :class:`VectorTileSet` holds one release's layers in web-mercator metres (EPSG:3857) with an
  R-tree per layer; :meth:`VectorTileSet.tile` cuts and encodes tile ``z/x/y``.
- The encoding is the MVT 2.1 specification's: one ``Layer`` per layer with its keys and values
  tables, each feature's geometry as zig-zag-encoded command integers
  (https://github.com/mapbox/vector-tile-spec/tree/master/2.1). The protobuf messages come from
  the specification's ``vector_tile.proto``, declared here as a descriptor and encoded by the
  ``protobuf`` runtime that ONNX Runtime already brings. Why not ``mapbox-vector-tile``: it needs
  ``protobuf < 7``, and the locked ``onnx`` has 7; what is left of an encoder here is the
  geometry commands.

Frames: ``xy_merc_m`` web-mercator metres (y north); ``xy_tile`` tile units, origin at the tile's
top-left corner, y down, ``extent`` across (the specification's frame).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import shapely
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from shapely.geometry import shape

from pipeline.core.elements import FloatArray
from pipeline.core.projection import WEB_MERCATOR, Projector

#: Half the web-mercator world's width, metres (EPSG:3857's x of longitude 180).
MERCATOR_HALF_WORLD_M = math.pi * 6378137.0
#: Tile units across a tile (the specification's default; 16 per pixel of a 256 px tile).
EXTENT = 4096
#: Tile units drawn beyond each edge, so that lines and outlines do not end at tile seams.
BUFFER = 64
#: Beyond this zoom a browser scales the tiles of this zoom (MapLibre "overzooms"): a tile unit is
#: then 0.15 m at the equator, finer than the release's 0.2 m raster.
MAX_ZOOM = 16

_MOVE_TO, _LINE_TO, _CLOSE_PATH = 1, 2, 7
_LINESTRING, _POLYGON = 2, 3


def _tile_message_class() -> Any:
    """The ``vector_tile.Tile`` message of the MVT 2.1 specification (proto2), without its
    extension ranges (nothing here extends it)."""
    T = descriptor_pb2.FieldDescriptorProto
    opt, rep, req = T.LABEL_OPTIONAL, T.LABEL_REPEATED, T.LABEL_REQUIRED
    proto = descriptor_pb2.FileDescriptorProto(name="gnmap_vector_tile.proto", package="vector_tile", syntax="proto2")
    tile = proto.message_type.add(name="Tile")
    geom_type = tile.enum_type.add(name="GeomType")
    for number, name in enumerate(("UNKNOWN", "POINT", "LINESTRING", "POLYGON")):
        geom_type.value.add(name=name, number=number)

    def add(msg: Any, name: str, number: int, kind: int, label: int = opt, **kw: Any) -> None:
        f = msg.field.add(name=name, number=number, type=kind, label=label, **kw)
        if label == rep and kind == T.TYPE_UINT32:  # tags and geometry: [packed = true]
            f.options.packed = True

    value = tile.nested_type.add(name="Value")
    for number, (name, kind) in enumerate(
        (
            ("string_value", T.TYPE_STRING),
            ("float_value", T.TYPE_FLOAT),
            ("double_value", T.TYPE_DOUBLE),
            ("int_value", T.TYPE_INT64),
            ("uint_value", T.TYPE_UINT64),
            ("sint_value", T.TYPE_SINT64),
            ("bool_value", T.TYPE_BOOL),
        ),
        start=1,
    ):
        add(value, name, number, kind)
    feature = tile.nested_type.add(name="Feature")
    add(feature, "id", 1, T.TYPE_UINT64, default_value="0")
    add(feature, "tags", 2, T.TYPE_UINT32, rep)
    add(feature, "type", 3, T.TYPE_ENUM, type_name=".vector_tile.Tile.GeomType", default_value="UNKNOWN")
    add(feature, "geometry", 4, T.TYPE_UINT32, rep)
    layer = tile.nested_type.add(name="Layer")
    add(layer, "version", 15, T.TYPE_UINT32, req, default_value="1")
    add(layer, "name", 1, T.TYPE_STRING, req)
    add(layer, "features", 2, T.TYPE_MESSAGE, rep, type_name=".vector_tile.Tile.Feature")
    add(layer, "keys", 3, T.TYPE_STRING, rep)
    add(layer, "values", 4, T.TYPE_MESSAGE, rep, type_name=".vector_tile.Tile.Value")
    add(layer, "extent", 5, T.TYPE_UINT32, default_value="4096")
    add(tile, "layers", 3, T.TYPE_MESSAGE, rep, type_name=".vector_tile.Tile.Layer")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("vector_tile.Tile"))


#: The ``vector_tile.Tile`` message class (``Tile.FromString(data)`` decodes a tile).
Tile = _tile_message_class()


def tile_bounds_merc_m(z: int, x: int, y: int) -> tuple[float, float, float, float]:
    """Tile ``z/x/y`` of the web-mercator pyramid (XYZ scheme: y = 0 at the north edge) as
    (x_min, y_min, x_max, y_max) in web-mercator metres."""
    size = 2 * MERCATOR_HALF_WORLD_M / (1 << z)
    x0 = -MERCATOR_HALF_WORLD_M + x * size
    y1 = MERCATOR_HALF_WORLD_M - y * size
    return x0, y1 - size, x0 + size, y1


def valid_tile(z: int, x: int, y: int) -> bool:
    """``z/x/y`` names a tile of the pyramid up to :data:`MAX_ZOOM`."""
    return 0 <= z <= MAX_ZOOM and 0 <= x < (1 << z) and 0 <= y < (1 << z)


def _zigzag(values: np.ndarray) -> np.ndarray:
    return ((values << 1) ^ (values >> 63)).astype(np.uint32)


def _command(command_id: int, count: np.ndarray | int) -> np.ndarray:
    return (command_id & 0x7) | (np.asarray(count, dtype=np.int64) << 3)


# The geometry of a tile layer is encoded for all its features at once, on flat coordinate arrays:
# per feature, the shapely calls and small numpy arrays cost about 150 us, which made the one
# tile of a 16 km^2 city at zoom 12 (12,000 features) take 2.2 s to cut.


@dataclass(frozen=True, slots=True)
class _Paths:
    """Paths in tile units: ``xy`` (V, 2) int64 vertices, ``path`` (V,) the path of each vertex
    (non-decreasing), ``feature`` (P,) the feature of each path (non-decreasing), ``closed`` (P,)."""

    xy: np.ndarray
    path: np.ndarray
    feature: np.ndarray
    closed: np.ndarray


def _starts(index: np.ndarray, n: int) -> np.ndarray:
    """(n + 1,) offsets of each group of a non-decreasing ``index`` into ``range(n)``."""
    return np.concatenate([[0], np.cumsum(np.bincount(index, minlength=n))])


def _dedupe(xy: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Mask of the vertices to keep: a vertex equal to the one before it on its path is dropped
    (rounding to tile units makes them)."""
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = (path[1:] != path[:-1]) | np.any(xy[1:] != xy[:-1], axis=1)
    return keep


def _line_paths(lines: np.ndarray, feature: np.ndarray, to_tile: Any) -> _Paths:
    """Line parts as paths. A part that rounding collapsed to one vertex (shorter than a tile unit
    at this zoom) is drawn one unit long: a line the release has stays visible, and countable, at
    every zoom (the specification forbids a LineTo by (0, 0))."""
    coords, path = shapely.get_coordinates(lines, return_index=True)
    xy = to_tile(coords)
    keep = _dedupe(xy, path)
    xy, path = xy[keep], path[keep]
    single = np.flatnonzero(np.bincount(path, minlength=len(lines)) == 1)
    if len(single):
        at = _starts(path, len(lines))[single]
        xy = np.insert(xy, at + 1, xy[at] + (1, 0), axis=0)
        path = np.insert(path, at + 1, single)
    return _Paths(xy, path, feature, np.zeros(len(lines), dtype=bool))


def _ring_paths(polygons: np.ndarray, feature: np.ndarray, to_tile: Any) -> _Paths:
    """Each polygon's exterior ring, then its holes, as closed paths (no repeated first vertex).
    In tile units (y down) the specification wants exterior rings of positive area by the
    surveyor's formula and holes of negative. A hole that rounding collapsed (fewer than 3
    vertices or no area) is dropped; an exterior ring that collapsed becomes a one-unit square at
    its first vertex, without its holes (as a collapsed line)."""
    rings, polygon = shapely.get_rings(polygons, return_index=True)
    coords, ring = shapely.get_coordinates(rings, return_index=True)
    starts = _starts(ring, len(rings))
    not_closing = np.ones(len(coords), dtype=bool)
    not_closing[starts[1:] - 1] = False
    xy, ring = to_tile(coords)[not_closing], ring[not_closing]
    keep = _dedupe(xy, ring)
    xy, ring = xy[keep], ring[keep]
    starts = _starts(ring, len(rings))
    # a ring whose last vertex rounds onto its first
    last, first = starts[1:] - 1, starts[:-1]
    wrap = (last > first) & np.all(xy[np.maximum(last, 0)] == xy[np.minimum(first, len(xy) - 1)], axis=1)
    if wrap.any():
        keep = np.ones(len(xy), dtype=bool)
        keep[last[wrap]] = False
        xy, ring = xy[keep], ring[keep]
        starts = _starts(ring, len(rings))
    x, y = xy[:, 0], xy[:, 1]
    nxt = np.arange(len(xy)) + 1
    nxt[starts[1:] - 1] = starts[:-1]  # each ring's last vertex pairs with its first
    cross = x * y[nxt] - x[nxt] * y
    area2 = np.add.reduceat(cross, starts[:-1]) if len(xy) else np.zeros(0, dtype=np.int64)
    area2[starts[1:] == starts[:-1]] = 0
    exterior = np.ones(len(rings), dtype=bool)
    exterior[1:] = polygon[1:] != polygon[:-1]
    pieces: list[np.ndarray] = np.split(xy, starts[1:-1])
    out_xy, out_ring, out_polygon = [], [], []
    dropped_polygon = -1
    for r in range(len(rings)):
        if polygon[r] == dropped_polygon:
            continue
        points = pieces[r]
        if area2[r] == 0:
            if not exterior[r]:
                continue
            points = points[:1] + np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
            dropped_polygon = polygon[r]
        elif (area2[r] > 0) != exterior[r]:
            points = points[::-1]
        out_xy.append(points)
        out_ring.append(np.full(len(points), len(out_polygon)))
        out_polygon.append(polygon[r])
    if not out_xy:
        return _Paths(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, bool))
    return _Paths(
        np.concatenate(out_xy),
        np.concatenate(out_ring),
        feature[np.array(out_polygon)],
        np.ones(len(out_polygon), bool),
    )


def _commands(paths: _Paths, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """The command integers of every feature, flat, and (n_features + 1,) offsets into them.
    Per path: MoveTo(1), its first vertex, LineTo(n - 1), the other vertices, and ClosePath(1) if
    closed; each vertex as the zig-zag delta from the one before it in the feature (the cursor
    carries over from path to path, and starts at (0, 0) in each feature)."""
    xy, path, feature = paths.xy, paths.path, paths.feature
    n_paths = len(feature)
    n = np.bincount(path, minlength=n_paths)
    vstart = _starts(path, n_paths)
    length = 2 * n + 2 + paths.closed
    pstart = np.concatenate([[0], np.cumsum(length)])
    out = np.zeros(int(pstart[-1]), dtype=np.uint32)
    prev = np.zeros_like(xy)
    prev[1:] = xy[:-1]
    feature_of_vertex = feature[path]
    first_of_feature = np.ones(len(xy), dtype=bool)
    first_of_feature[1:] = feature_of_vertex[1:] != feature_of_vertex[:-1]
    prev[first_of_feature] = 0
    zz = _zigzag(xy - prev)
    k = np.arange(len(xy)) - vstart[path]
    at = pstart[path] + 1 + 2 * k + (k >= 1)
    out[at], out[at + 1] = zz[:, 0], zz[:, 1]
    out[pstart[:-1]] = _command(_MOVE_TO, 1)
    out[pstart[:-1] + 3] = _command(_LINE_TO, n - 1)
    out[(pstart[1:] - 1)[paths.closed]] = _command(_CLOSE_PATH, 1)
    fstart = np.concatenate([[0], np.cumsum(np.bincount(feature, weights=length, minlength=n_features))]).astype(
        np.int64
    )
    return out, fstart


def _merge(a: _Paths, b: _Paths) -> _Paths:
    """Two path sets as one, ordered by feature (a feature's paths stay in their order)."""
    order = np.argsort(np.concatenate([a.feature, b.feature]), kind="stable")
    offsets = [len(a.feature)]
    path = np.concatenate([a.path, b.path + offsets[0]])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new_path = rank[path]
    vorder = np.argsort(new_path, kind="stable")
    return _Paths(
        np.concatenate([a.xy, b.xy])[vorder],
        new_path[vorder],
        np.concatenate([a.feature, b.feature])[order],
        np.concatenate([a.closed, b.closed])[order],
    )


def _geometry(
    cut: np.ndarray, bounds: tuple[float, float, float, float], extent: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(MVT geometry type per feature, flat command integers, offsets) of clipped geometries in
    web-mercator metres. Type 0 and no commands: nothing of it is left (empty, or a point). One
    MVT feature has one type: where clipping leaves a feature polygons and lines, the polygons."""
    x0, _, x1, y1 = bounds
    scale = extent / (x1 - x0)

    def to_tile(coords: np.ndarray) -> np.ndarray:
        return np.rint(np.column_stack([(coords[:, 0] - x0) * scale, (y1 - coords[:, 1]) * scale])).astype(np.int64)

    parts, of = shapely.get_parts(cut, return_index=True)
    parts, again = shapely.get_parts(parts, return_index=True)  # a collection out of clipping may hold multis
    of = of[again]
    kind = shapely.get_type_id(parts)
    n = len(cut)
    has_polygon = np.zeros(n, dtype=bool)
    has_polygon[of[kind == 3]] = True
    is_line = np.isin(kind, (1, 2)) & ~has_polygon[of]
    is_polygon = kind == 3
    types = np.zeros(n, dtype=np.int64)
    types[of[is_line]] = _LINESTRING
    types[has_polygon] = _POLYGON
    paths = _merge(
        _line_paths(parts[is_line], of[is_line], to_tile), _ring_paths(parts[is_polygon], of[is_polygon], to_tile)
    )
    out, fstart = _commands(paths, n)
    return types, out, fstart


@dataclass(frozen=True)
class _Layer:
    """One layer in web-mercator metres: geometries, an R-tree over them, and their properties
    as tags: ``keys`` and ``values`` (the layer's tables), ``tags`` (T, 2) (key, value) ids, those
    of feature ``i`` at ``tags[tag_start[i]:tag_start[i + 1]]``."""

    name: str
    geoms_merc_m: np.ndarray
    keys: list[str]
    values: list[tuple[str, Any]]
    tags: np.ndarray
    tag_start: np.ndarray

    @cached_property
    def tree(self) -> shapely.STRtree:
        return shapely.STRtree(self.geoms_merc_m)

    @classmethod
    def of(cls, name: str, geoms_merc_m: np.ndarray, properties: Sequence[Mapping[str, Any]]) -> _Layer:
        keys: dict[str, int] = {}
        values: dict[tuple[str, Any], int] = {}
        tags: list[tuple[int, int]] = []
        start = [0]
        for props in properties:
            for key, raw in props.items():
                if raw is None:
                    continue
                value = _tag_value(raw)
                tags.append((keys.setdefault(key, len(keys)), values.setdefault(value, len(values))))
            start.append(len(tags))
        return cls(
            name,
            geoms_merc_m,
            list(keys),
            list(values),
            np.array(tags, dtype=np.int64).reshape(-1, 2),
            np.array(start, dtype=np.int64),
        )


class VectorTileSet:
    """A release's layers, cut into vector tiles on demand.

    Args:
        layers: layer name -> GeoJSON FeatureCollection in lon/lat degrees (RFC 7946), as
            :func:`pipeline.export.geojson.feature_collection` writes it; each feature's properties
            become its tags (numbers, text and booleans; other values as text; nulls left out).
    """

    def __init__(self, layers: Mapping[str, Mapping[str, Any]]) -> None:
        mercator = Projector(WEB_MERCATOR)
        self.layers: list[_Layer] = []
        for name, collection in layers.items():
            features = list(collection["features"])
            geoms = np.array([shape(f["geometry"]) for f in features], dtype=object)
            if len(geoms):
                geoms = shapely.transform(geoms, mercator.xy_m_from_lonlat)
            self.layers.append(_Layer.of(name, geoms, [f.get("properties") or {} for f in features]))

    def counts(self) -> dict[str, int]:
        """Features per layer."""
        return {layer.name: len(layer.geoms_merc_m) for layer in self.layers}

    def bounds_lonlat_deg(self) -> tuple[float, float, float, float] | None:
        """(lon_min, lat_min, lon_max, lat_max) of every layer's features; None when all are empty."""
        boxes = [shapely.total_bounds(layer.geoms_merc_m) for layer in self.layers if len(layer.geoms_merc_m)]
        if not boxes:
            return None
        b: FloatArray = np.array(boxes)
        corners = np.array([[b[:, 0].min(), b[:, 1].min()], [b[:, 2].max(), b[:, 3].max()]])
        lonlat = Projector(WEB_MERCATOR).lonlat_from_xy_m(corners)
        return float(lonlat[0, 0]), float(lonlat[0, 1]), float(lonlat[1, 0]), float(lonlat[1, 1])

    def tile(self, z: int, x: int, y: int, extent: int = EXTENT, buffer: int = BUFFER) -> bytes:
        """Tile ``z/x/y`` as MVT bytes: each layer's features that meet the tile (with ``buffer``
        units around it), clipped to it, in tile units; a layer without any is left out (an empty
        tile is zero bytes, which is a valid tile). ``ValueError`` outside the pyramid."""
        if not valid_tile(z, x, y):
            raise ValueError(f"no tile {z}/{x}/{y} (zoom 0 to {MAX_ZOOM})")
        x0, y0, x1, y1 = tile_bounds_merc_m(z, x, y)
        pad = (x1 - x0) * buffer / extent
        clip = (x0 - pad, y0 - pad, x1 + pad, y1 + pad)
        message = Tile()
        for layer in self.layers:
            if not len(layer.geoms_merc_m):
                continue
            hits = np.sort(layer.tree.query(shapely.box(*clip)))
            if not len(hits):
                continue
            cut = shapely.clip_by_rect(layer.geoms_merc_m[hits], *clip)
            _add_layer(message, layer, hits, cut, (x0, y0, x1, y1), extent)
        return message.SerializeToString()


def _add_layer(
    message: Any,
    layer: _Layer,
    hits: np.ndarray,
    cut: np.ndarray,
    bounds: tuple[float, float, float, float],
    extent: int,
) -> None:
    types, commands, fstart = _geometry(cut, bounds, extent)
    drawn = np.flatnonzero(fstart[1:] > fstart[:-1])
    if not len(drawn):
        return
    # tags: the layer's global (key, value) ids of the drawn features, renumbered for this tile
    features = hits[drawn]
    tstart, tend = layer.tag_start[features], layer.tag_start[features + 1]
    count = tend - tstart
    flat = np.repeat(tstart - np.concatenate([[0], np.cumsum(count)[:-1]]), count) + np.arange(int(count.sum()))
    pairs = layer.tags[flat]
    keys, key_local = np.unique(pairs[:, 0], return_inverse=True)
    values, value_local = np.unique(pairs[:, 1], return_inverse=True)
    tags = np.column_stack([key_local, value_local]).reshape(-1).tolist()
    out = message.layers.add(version=2, name=layer.name, extent=extent)
    out.keys.extend(layer.keys[i] for i in keys.tolist())
    for i in values.tolist():
        out.values.add(**{layer.values[i][0]: layer.values[i][1]})
    geometry = commands.tolist()
    offsets = np.concatenate([[0], np.cumsum(2 * count)]).tolist()
    for j, (f, t) in enumerate(zip(features.tolist(), types[drawn].tolist(), strict=True)):
        a, b = int(fstart[drawn[j]]), int(fstart[drawn[j] + 1])
        # the feature's position in its layer: unique and the same in every tile that holds it
        out.features.add(id=f + 1, tags=tags[offsets[j] : offsets[j + 1]], type=t, geometry=geometry[a:b])


def _tag_value(raw: Any) -> tuple[str, Any]:
    """The ``Value`` field that holds ``raw``: bool, signed integer, double or text."""
    if isinstance(raw, bool | np.bool_):
        return "bool_value", bool(raw)
    if isinstance(raw, int | np.integer):
        return "sint_value", int(raw)
    if isinstance(raw, float | np.floating):
        return "double_value", float(raw)
    return "string_value", str(raw)

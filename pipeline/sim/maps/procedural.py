"""Procedural city generator: a jittered street grid with curved arterials, as a :class:`RoadMap`.

Needs no network and no data files. The layout is built in a *local* frame (``local_m``: metres,
x along the grid columns' normal, y along them, origin at the layout's lower-left corner), then
rotated by the grid bearing about the layout centre and shifted so that centre lands on the
projected origin. Every output ``xy_m`` is in the UTM CRS of ``CityConfig.origin_lonlat_deg``
(grid metres: the UTM point scale factor, below 4e-4, is not compensated).

Road network: a planar graph. Nodes are the intersections of ``nx + 1`` column lines and
``ny + 1`` row lines; the outermost four lines form a perimeter road (T-junctions at the map
edge, L-bends in the corners). Some interior lines are arterials (more lanes, sometimes a median
island); some arterials are curved: the grid line is displaced by a smooth sinusoid and its
crossings slide along it. A few residential segments are removed (T-junctions, larger blocks).

Per road segment (trimmed back from each intersection centre so that the curbs of adjacent
roads meet with a curb return of ``corner_radius_m``): lanes in both directions (right-hand
traffic), dividers between same-direction lanes and a solid centre line (none on some narrow
residential streets, a median island boundary on some arterials), and zebra crossings on some
approaches. Boundaries are traced per face of the graph, so every block's curb is one closed
polyline (curb returns included) and so is the outer curb of the perimeter road. Lane connectors
through intersections (straight, left and right turns; no U-turns) are quadratic (or cubic)
Bezier curves tangent to the lanes they join.

Cost: O(area) time and memory: ~0.1 s for 1 km^2, ~20 s and ~300 MB for 100 km^2 (one core).

About 750 lines: one generator in stages (grid, arterials, lanes, medians, crossings, curbs) that
share the local frame and the road graph; split by stage, each module would take both apart again.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.core.elements import Category, FloatArray, MapElement, VectorMap
from pipeline.core.geometry import cross_2d, cumulative_length, points_at, unit
from pipeline.core.projection import Projector, utm_crs_for_lonlat
from pipeline.sim.maps.road_map import Lane, RoadMap

#: Vertex spacing of curved polylines (curved roads, connectors, curb returns), metres.
SAMPLE_STEP_M = 1.8
#: Gap between an intersection's trimmed road end and its zebra crossing, metres.
_CROSSING_GAP_M = 0.5
#: Stop-line setback of dividers behind a crossing, metres.
_STOP_SETBACK_M = 1.0
#: Shortest road segment left between two intersections after trimming, metres.
_MIN_SEGMENT_M = 4.0
#: Crossings stop this far short of the curbs, metres.
_CROSSING_CURB_GAP_M = 0.25
#: Two roads closer than this to collinear need no corner trim (their curbs join with an S-curve).
_STRAIGHT_GAP_RAD = math.radians(150.0)
#: Turns sharper than this (either way) are left/right turns, otherwise straight on.
_TURN_RAD = math.radians(40.0)
#: Sideways margin of the outer curb inside ``size_m``, metres.
_EDGE_MARGIN_M = 0.5


@dataclass(frozen=True)
class CityConfig:
    """Parameters of a procedural city (all lengths in metres, probabilities in [0, 1]).

    Ranges are validated here; a combination of very wide roads (3 wide lanes, a wide median,
    wide curbs) with the smallest blocks may still not fit, which ``generate_city`` reports as a
    ``ValueError`` naming the segment. The defaults leave ample room.
    """

    #: RNG seed: the same config, seed included, always yields the identical map.
    seed: int = 0
    #: (width, height) of the layout before rotation, outer curbs included: one block (~100 m) to 10 km.
    size_m: tuple[float, float] = (1000.0, 1000.0)
    #: (min, max) spacing of adjacent grid streets, centre line to centre line.
    block_size_m: tuple[float, float] = (80.0, 160.0)
    #: Max displacement of a grid intersection from its regular position along each axis (<= 0.1 * min block).
    node_jitter_m: float = 5.0
    #: (min, max) number of grid lines from one arterial to the next (min >= 2: arterials never adjoin).
    arterial_spacing_lines: tuple[int, int] = (3, 6)
    #: Fraction of arterials that are curved (their grid line displaced by a smooth sinusoid).
    curved_arterial_fraction: float = 0.5
    #: (min, max) sideways amplitude of a curved arterial (max <= 0.2 * min block).
    curve_amplitude_m: tuple[float, float] = (8.0, 16.0)
    #: (min, max) wavelength of a curved arterial.
    curve_wavelength_m: tuple[float, float] = (400.0, 900.0)
    #: P(1, 2, 3 lanes per direction) of a residential street (the perimeter road included).
    residential_lanes_p: tuple[float, float, float] = (0.8, 0.2, 0.0)
    #: P(1, 2, 3 lanes per direction) of an arterial.
    arterial_lanes_p: tuple[float, float, float] = (0.1, 0.5, 0.4)
    #: (min, max) lane width, drawn per street.
    lane_width_m: tuple[float, float] = (3.2, 3.6)
    #: P(an arterial with >= 2 lanes per direction has a raised median island instead of a centre line).
    median_probability: float = 0.5
    #: (min, max) width of a median island.
    median_width_m: tuple[float, float] = (1.5, 4.0)
    #: P(a residential street with 1 lane per direction has no painted centre line at all).
    unmarked_probability: float = 0.3
    #: P(an approach to an intersection of >= 3 roads has a zebra crossing).
    crossing_probability: float = 0.4
    #: Width of a zebra crossing along the road.
    crossing_width_m: float = 4.0
    #: (min, max) distance from the outer lane edge to the curb (gutter, shoulder, parking), per street.
    curb_offset_m: tuple[float, float] = (0.3, 1.5)
    #: (min, max) curb-return length at intersection corners, drawn per intersection.
    corner_radius_m: tuple[float, float] = (4.0, 8.0)
    #: P(an interior residential segment is removed): T-junctions and larger blocks.
    street_drop_probability: float = 0.08
    #: Grid bearing: counter-clockwise rotation of the layout in degrees; None draws it from the seed in [0, 90).
    rotation_deg: float | None = None
    #: WGS84 (lon, lat) of the layout centre in degrees; it also fixes the UTM CRS.
    origin_lonlat_deg: tuple[float, float] = (8.40, 49.00)

    def __post_init__(self) -> None:
        _validate(self)


def _validate(c: CityConfig) -> None:
    def need(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"CityConfig: {what}")

    def is_range(r: tuple[float, float], lo: float, hi: float) -> bool:
        return len(r) == 2 and all(math.isfinite(v) for v in r) and lo <= r[0] <= r[1] <= hi

    def is_prob(p: float) -> bool:
        return math.isfinite(p) and 0.0 <= p <= 1.0

    need(
        len(c.size_m) == 2 and all(math.isfinite(v) and 60.0 <= v <= 20_000.0 for v in c.size_m),
        f"size_m {c.size_m} must be two lengths in [60, 20000] m",
    )
    need(is_range(c.block_size_m, 60.0, 2_000.0), "block_size_m must be (min, max) with 60 <= min <= max <= 2000")
    bmin = c.block_size_m[0]
    need(
        math.isfinite(c.node_jitter_m) and 0.0 <= c.node_jitter_m <= 0.1 * bmin, "node_jitter_m in [0, 0.1 * min block]"
    )
    lo, hi = c.arterial_spacing_lines
    need(isinstance(lo, int) and isinstance(hi, int) and 2 <= lo <= hi, "arterial_spacing_lines: 2 <= min <= max")
    need(is_range(c.curve_amplitude_m, 0.0, 0.2 * bmin), "curve_amplitude_m: 0 <= min <= max <= 0.2 * min block")
    need(is_range(c.curve_wavelength_m, 1.0, 1e6), "curve_wavelength_m must be (min, max) > 0")
    # Curvature radius of a sinusoid >= lambda^2 / (4 pi^2 A): keep it far above any road's half width.
    min_radius = c.curve_wavelength_m[0] ** 2 / (4 * math.pi**2 * max(c.curve_amplitude_m[1], 1e-9))
    need(min_radius >= 150.0, "curved arterials too tight: need wavelength^2 / (4 pi^2 amplitude) >= 150 m")
    for name in ("residential_lanes_p", "arterial_lanes_p"):
        p = getattr(c, name)
        need(len(p) == 3 and all(is_prob(v) for v in p) and abs(sum(p) - 1.0) < 1e-6, f"{name}: 3 probabilities, sum 1")
    need(is_range(c.lane_width_m, 2.5, 4.5), "lane_width_m: 2.5 <= min <= max <= 4.5")
    need(is_range(c.median_width_m, 0.5, 6.0), "median_width_m: 0.5 <= min <= max <= 6")
    need(is_range(c.curb_offset_m, 0.0, 3.0), "curb_offset_m: 0 <= min <= max <= 3")
    need(is_range(c.corner_radius_m, 1.0, 15.0), "corner_radius_m: 1 <= min <= max <= 15")
    need(math.isfinite(c.crossing_width_m) and 1.0 <= c.crossing_width_m <= 8.0, "crossing_width_m in [1, 8]")
    for name in (
        "curved_arterial_fraction",
        "median_probability",
        "unmarked_probability",
        "crossing_probability",
        "street_drop_probability",
    ):
        need(is_prob(getattr(c, name)), f"{name} must be in [0, 1]")
    need(c.rotation_deg is None or math.isfinite(c.rotation_deg), "rotation_deg must be finite or None")
    lon, lat = c.origin_lonlat_deg
    need(math.isfinite(lon) and math.isfinite(lat) and -80.0 <= lat <= 84.0, "origin latitude must be in [-80, 84]")


# --------------------------------------------------------------------------------------------
# streets (one per grid line) and the graph


@dataclass(frozen=True, slots=True)
class _Street:
    """Cross-section and shape of one grid line; lengths in metres."""

    lanes: int  # lanes per direction
    lane_width_m: float
    median_m: float  # width of the median island, 0 = none
    curb_offset_m: float  # outer lane edge -> curb
    centre_line: bool  # a painted centre divider (never with a median)
    arterial: bool
    amplitude_m: float = 0.0  # sinusoid displacement of a curved arterial, 0 = straight
    wavelength_m: float = 1.0
    phase_rad: float = 0.0

    @property
    def half_width_m(self) -> float:
        """Centre line to curb."""
        return self.median_m / 2 + self.lanes * self.lane_width_m + self.curb_offset_m

    def lane_offset_m(self, k: int) -> float:
        """Centre line to the centre of lane ``k`` of a direction (0 = innermost)."""
        return self.median_m / 2 + (k + 0.5) * self.lane_width_m


def _draw_street(rng: np.random.Generator, cfg: CityConfig, arterial: bool) -> _Street:
    probs = cfg.arterial_lanes_p if arterial else cfg.residential_lanes_p
    lanes = int(rng.choice(3, p=np.asarray(probs, dtype=np.float64))) + 1
    lane_w = float(rng.uniform(*cfg.lane_width_m))
    curb = float(rng.uniform(*cfg.curb_offset_m))
    median = 0.0
    if arterial and lanes >= 2 and rng.random() < cfg.median_probability:
        median = float(rng.uniform(*cfg.median_width_m))
    if median > 0:
        centre = False
    elif arterial or lanes >= 2:
        centre = True
    else:
        centre = bool(rng.random() >= cfg.unmarked_probability)
    amp, lam, phase = 0.0, 1.0, 0.0
    if arterial and rng.random() < cfg.curved_arterial_fraction:
        amp = float(rng.uniform(*cfg.curve_amplitude_m))
        lam = float(rng.uniform(*cfg.curve_wavelength_m))
        phase = float(rng.uniform(0.0, 2 * math.pi))
    return _Street(lanes, lane_w, median, curb, centre, arterial, amp, lam, phase)


def _line_positions(rng: np.random.Generator, start_m: float, span_m: float, cfg: CityConfig) -> FloatArray:
    """Positions (n + 1,) of grid lines from ``start_m`` to ``start_m + span_m``, spacing ~ block size."""
    bmin, bmax = cfg.block_size_m
    n_max = max(1, int(span_m // bmin))
    n = int(min(max(1, round(span_m / (0.5 * (bmin + bmax)))), n_max))
    extra = max(span_m - n * bmin, 0.0)
    weights = rng.random(n) + 1e-3
    spacing = np.full(n, span_m / n) if span_m < n * bmin else bmin + extra * weights / weights.sum()
    return start_m + np.concatenate([[0.0], np.cumsum(spacing)])


def _arterial_flags(rng: np.random.Generator, n_lines: int, cfg: CityConfig) -> list[bool]:
    """Which interior lines (1 .. n_lines - 2) are arterials; the perimeter never is."""
    lo, hi = cfg.arterial_spacing_lines
    flags = [False] * n_lines
    k = int(rng.integers(1, hi + 1))
    while k < n_lines - 1:
        flags[k] = True
        k += int(rng.integers(lo, hi + 1))
    return flags


@dataclass(slots=True)
class _Edge:
    """A road segment between two nodes: centre polyline ``a -> b`` in ``local_m``."""

    a: int
    b: int
    street: _Street
    xy_m: FloatArray  # (N, 2) untrimmed centre line, node a to node b
    droppable: bool


def _sinusoid(street: _Street, s_m: FloatArray) -> FloatArray:
    return street.amplitude_m * np.sin(2 * math.pi * s_m / street.wavelength_m + street.phase_rad)


def _build_graph(rng: np.random.Generator, cfg: CityConfig) -> tuple[FloatArray, list[_Edge]]:
    """Node positions (n_nodes, 2) in ``local_m`` and the edges (before any are dropped)."""
    width_m, height_m = cfg.size_m
    perim = [_draw_street(rng, cfg, arterial=False) for _ in range(4)]  # left, right, bottom, top
    inset = [p.half_width_m + _EDGE_MARGIN_M for p in perim]
    xs = _line_positions(rng, inset[0], width_m - inset[0] - inset[1], cfg)
    ys = _line_positions(rng, inset[2], height_m - inset[2] - inset[3], cfg)
    nx, ny = len(xs) - 1, len(ys) - 1
    col_art, row_art = _arterial_flags(rng, nx + 1, cfg), _arterial_flags(rng, ny + 1, cfg)
    cols = [perim[0]] + [_draw_street(rng, cfg, col_art[i]) for i in range(1, nx)] + [perim[1]]
    rows = [perim[2]] + [_draw_street(rng, cfg, row_art[j]) for j in range(1, ny)] + [perim[3]]

    jit = cfg.node_jitter_m
    jx = rng.uniform(-jit, jit, (nx + 1, ny + 1))
    jy = rng.uniform(-jit, jit, (nx + 1, ny + 1))
    col_curved = np.array([s.amplitude_m > 0 for s in cols])
    row_curved = np.array([s.amplitude_m > 0 for s in rows])
    jx[[0, nx], :] = 0.0
    jx[col_curved, :] = 0.0
    jy[:, [0, ny]] = 0.0
    jy[:, row_curved] = 0.0
    col_amp = np.array([s.amplitude_m for s in cols])[:, None]
    col_k = np.array([2 * math.pi / s.wavelength_m for s in cols])[:, None]
    col_ph = np.array([s.phase_rad for s in cols])[:, None]
    row_amp = np.array([s.amplitude_m for s in rows])[None, :]
    row_k = np.array([2 * math.pi / s.wavelength_m for s in rows])[None, :]
    row_ph = np.array([s.phase_rad for s in rows])[None, :]
    # Each node lies on its column line x = X_i + f_i(y) and its row line y = Y_j + g_j(x): a
    # fixed point, a strong contraction because the sinusoids' slopes are below ~0.3.
    x = xs[:, None] + jx
    y = ys[None, :] + jy
    for _ in range(12):
        x = xs[:, None] + jx + col_amp * np.sin(col_k * y + col_ph)
        y = ys[None, :] + jy + row_amp * np.sin(row_k * x + row_ph)
    nodes = np.stack([x, y], axis=-1).reshape(-1, 2)  # node id = i * (ny + 1) + j

    def nid(i: int, j: int) -> int:
        return i * (ny + 1) + j

    edges: list[_Edge] = []
    for i in range(nx + 1):  # column edges, along +y
        s = cols[i]
        for j in range(ny):
            a, b = nid(i, j), nid(i, j + 1)
            pts = _line_edge(nodes[a], nodes[b], s, along_y=True, base_m=float(xs[i]))
            edges.append(_Edge(a, b, s, pts, droppable=not s.arterial and 0 < i < nx))
    for j in range(ny + 1):  # row edges, along +x
        s = rows[j]
        for i in range(nx):
            a, b = nid(i, j), nid(i + 1, j)
            pts = _line_edge(nodes[a], nodes[b], s, along_y=False, base_m=float(ys[j]))
            edges.append(_Edge(a, b, s, pts, droppable=not s.arterial and 0 < j < ny))
    return nodes, edges


def _line_edge(pa: FloatArray, pb: FloatArray, s: _Street, along_y: bool, base_m: float) -> FloatArray:
    """Centre polyline from node ``pa`` to ``pb`` on a grid line (straight, or the line's sinusoid)."""
    if s.amplitude_m <= 0:
        return np.stack([pa, pb]).astype(np.float64)
    ax = 1 if along_y else 0
    slope = 2 * math.pi * s.amplitude_m / s.wavelength_m
    n = max(2, math.ceil(abs(pb[ax] - pa[ax]) * math.sqrt(1 + slope**2) / SAMPLE_STEP_M) + 1)
    t = np.linspace(pa[ax], pb[ax], n)
    other = base_m + _sinusoid(s, t)
    pts = np.column_stack([other, t]) if along_y else np.column_stack([t, other])
    pts[0], pts[-1] = pa, pb
    return pts


def _drop_streets(rng: np.random.Generator, edges: list[_Edge], n_nodes: int, p: float) -> list[_Edge]:
    """Remove some droppable edges while every node keeps >= 3 roads (T-junctions, merged blocks)."""
    deg = np.zeros(n_nodes, dtype=np.int64)
    for e in edges:
        deg[e.a] += 1
        deg[e.b] += 1
    order = rng.permutation(len(edges))
    draws = rng.random(len(edges))
    keep = np.ones(len(edges), dtype=bool)
    for k in order:
        e = edges[k]
        if e.droppable and draws[k] < p and deg[e.a] > 3 and deg[e.b] > 3:
            keep[k] = False
            deg[e.a] -= 1
            deg[e.b] -= 1
    return [e for e, kept in zip(edges, keep, strict=True) if kept]


# --------------------------------------------------------------------------------------------
# polyline helpers (local_m or any metric frame)


def _substring(xy: FloatArray, s0: float, s1: float, eps_m: float = 0.2) -> FloatArray:
    """The part of a polyline between arc lengths ``s0 < s1`` (vertices within ``eps_m`` of a cut dropped)."""
    if len(xy) == 2:  # straight: interpolate directly
        d = xy[1] - xy[0]
        length = math.hypot(d[0], d[1])
        return xy[0] + np.array([[s0], [s1]]) / length * d
    s = cumulative_length(xy)
    inner = (s > s0 + eps_m) & (s < s1 - eps_m)
    ends = points_at(xy, np.array([s0, s1]), s)
    return np.concatenate([ends[:1], xy[inner], ends[1:]])


def _normals(xy: FloatArray) -> FloatArray:
    """(N, 2) unit left normals at the vertices (central differences; one-sided at the ends)."""
    d = np.empty_like(xy)
    d[1:-1] = xy[2:] - xy[:-2]
    d[0] = xy[1] - xy[0]
    d[-1] = xy[-1] - xy[-2]
    t = unit(d)
    return np.column_stack([-t[:, 1], t[:, 0]])


def _bezier_connect(p: FloatArray, hp: FloatArray, q: FloatArray, hq: FloatArray, step_m: float) -> list[FloatArray]:
    """Smooth curves from ``p`` (M, 2) leaving with unit headings ``hp`` to ``q`` arriving with ``hq``.

    Each is a quadratic Bezier through the intersection of the two tangent lines when that lies
    ahead of ``p`` and behind ``q`` (a corner), else a cubic with tangent handles of a third of
    the chord (near-parallel headings: an S-curve). A straight connection is just its 2 end
    points; otherwise consecutive vertices are at most ``step_m`` apart. Returns M arrays (N_i, 2)
    that start exactly at ``p`` and end exactly at ``q``.
    """
    m = len(p)
    if m == 0:
        return []
    dq = q - p
    chord = np.maximum(np.hypot(dq[:, 0], dq[:, 1]), 1e-12)
    straight = (
        (np.abs(cross_2d(hp, dq)) < 1e-4 * chord)
        & (np.abs(cross_2d(hq, dq)) < 1e-4 * chord)
        & (np.einsum("ij,ij->i", hp, dq) > 0)
        & (np.einsum("ij,ij->i", hq, dq) > 0)
    )
    det = cross_2d(hp, hq)
    safe = np.where(np.abs(det) > 0.17, det, 1.0)  # headings differ by more than ~10 degrees
    t = cross_2d(dq, hq) / safe
    s = cross_2d(hp, dq) / safe
    quad = (np.abs(det) > 0.17) & (t > 0.05 * chord) & (t < 3 * chord) & (s > 0.05 * chord) & (s < 3 * chord)
    # every curve as a cubic; a quadratic with control c is degree-elevated (exactly the same curve)
    corner = p + t[:, None] * hp
    c1 = np.where(quad[:, None], p + 2 / 3 * (corner - p), p + chord[:, None] / 3 * hp)
    c2 = np.where(quad[:, None], q + 2 / 3 * (corner - q), q - chord[:, None] / 3 * hq)
    legs = np.stack([c1 - p, c2 - c1, q - c2], axis=1)
    max_leg = np.max(np.hypot(legs[..., 0], legs[..., 1]), axis=1)
    # |B'(u)| <= 3 * max leg, so this many samples keeps every chord <= step_m
    n = np.where(straight, 2, np.maximum(2, np.ceil(3 * max_leg / step_m).astype(np.int64) + 1))
    idx = np.repeat(np.arange(m), n)
    first = np.repeat(np.cumsum(n) - n, n)
    u = ((np.arange(len(idx)) - first) / np.repeat(n - 1, n))[:, None]
    v = 1 - u
    pts = v**3 * p[idx] + 3 * v**2 * u * c1[idx] + 3 * v * u**2 * c2[idx] + u**3 * q[idx]
    curves = np.split(pts, np.cumsum(n)[:-1])
    for c, a, b in zip(curves, p, q, strict=True):
        c[0], c[-1] = a, b
    return curves


def _crossing_rect(centre: FloatArray, tangent: FloatArray, half_along_m: float, half_across_m: float) -> FloatArray:
    """(4, 2) counter-clockwise rectangle centred on a road point, ``tangent`` a unit road direction."""
    n = np.array([-tangent[1], tangent[0]])
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    return centre + (corners[:, :1] * half_along_m) * tangent + (corners[:, 1:] * half_across_m) * n


def _island(centre_xy: FloatArray, half_m: float) -> FloatArray:
    """Closed outline (N + 1, 2) of a median island around a centre polyline, with round noses."""
    nrm = _normals(centre_xy)
    t_end = unit(centre_xy[-1] - centre_xy[-2])
    t_start = unit(centre_xy[1] - centre_xy[0])
    n_cap = max(3, math.ceil(math.pi * half_m / SAMPLE_STEP_M) + 1)
    phi = np.linspace(math.pi / 2, -math.pi / 2, n_cap)[1:-1, None]
    n_end = np.array([-t_end[1], t_end[0]])
    n_start = np.array([-t_start[1], t_start[0]])
    cap_end = centre_xy[-1] + half_m * (np.cos(phi) * t_end + np.sin(phi) * n_end)
    cap_start = centre_xy[0] + half_m * (-np.cos(phi) * t_start - np.sin(phi) * n_start)
    left = centre_xy + half_m * nrm
    right = (centre_xy - half_m * nrm)[::-1]
    return np.concatenate([left, cap_end, right, cap_start, left[:1]])


# --------------------------------------------------------------------------------------------
# intersections: trim distances


@dataclass(slots=True)
class _End:
    """One road end at a node: edge ``edge``, ``side`` 0 (its node a) or 1 (node b); metres."""

    edge: int
    side: int
    angle_rad: float  # bearing of the outward direction (into the road), local_m
    half_width_m: float
    curbs_meet_m: float = 0.0  # how far along this road its curbs meet the neighbouring roads' curbs


def _node_ends(edges: list[_Edge], n_nodes: int) -> list[list[_End]]:
    """Road ends per node, sorted counter-clockwise by outward bearing."""
    ends: list[list[_End]] = [[] for _ in range(n_nodes)]
    for k, e in enumerate(edges):
        d0 = e.xy_m[1] - e.xy_m[0]
        d1 = e.xy_m[-2] - e.xy_m[-1]
        w = e.street.half_width_m
        ends[e.a].append(_End(k, 0, math.atan2(d0[1], d0[0]), w))
        ends[e.b].append(_End(k, 1, math.atan2(d1[1], d1[0]), w))
    for lst in ends:
        lst.sort(key=lambda end: end.angle_rad)
    return ends


def _assign_trims(ends: list[list[_End]], edges: list[_Edge], corner_m: FloatArray) -> dict[tuple[int, int], float]:
    """Trim distance of every road end ``(edge, side)``: where its curbs meet the neighbours', plus the corner.

    ``corner_m`` (n_nodes,) is the curb-return length drawn per node; it shrinks on a segment
    too short for both of its ends (raises ``ValueError`` when even the bare meeting points do not fit).
    """
    for lst in ends:
        deg = len(lst)
        for g in range(deg if deg > 1 else 0):
            h = (g + 1) % deg
            gap = (lst[h].angle_rad - lst[g].angle_rad) % (2 * math.pi)
            if gap < 1e-6 or gap >= _STRAIGHT_GAP_RAD:
                continue
            wg, wh = lst[g].half_width_m, lst[h].half_width_m
            # distance from the node, along each road, of the intersection of the two curb lines
            lst[g].curbs_meet_m = max(lst[g].curbs_meet_m, (wh + wg * math.cos(gap)) / math.sin(gap))
            lst[h].curbs_meet_m = max(lst[h].curbs_meet_m, (wg + wh * math.cos(gap)) / math.sin(gap))
    by_key = {(end.edge, end.side): end for lst in ends for end in lst}
    trims: dict[tuple[int, int], float] = {}
    for k, e in enumerate(edges):
        length = float(cumulative_length(e.xy_m)[-1])
        ta, tb = by_key[(k, 0)].curbs_meet_m, by_key[(k, 1)].curbs_meet_m
        room = length - _MIN_SEGMENT_M - ta - tb
        if room < 0.2:
            raise ValueError(
                f"CityConfig: a {length:.1f} m road segment cannot hold its intersections "
                f"({ta:.1f} m + {tb:.1f} m); use larger blocks or narrower roads"
            )
        ca, cb = float(corner_m[e.a]), float(corner_m[e.b])
        scale = min(1.0, room / (ca + cb))
        trims[(k, 0)] = ta + ca * scale
        trims[(k, 1)] = tb + cb * scale
    return trims


# --------------------------------------------------------------------------------------------
# the generator


@dataclass(slots=True)
class _Road:
    """An edge after trimming: its geometry in ``local_m`` and its lane ids."""

    centre: FloatArray  # (N, 2) trimmed centre line a -> b
    fwd: list[int]  # lane ids a -> b, innermost first
    bwd: list[int]  # lane ids b -> a, innermost first
    curb_left: FloatArray  # curb on the left of a -> b
    curb_right: FloatArray


def generate_city(config: CityConfig) -> RoadMap:
    """A procedural city as a :class:`RoadMap` in the UTM CRS of ``config.origin_lonlat_deg`` (metres).

    Deterministic for a config (seed included); O(area) time and memory. Elements: one closed
    curb polyline per block (and around the whole city, and around each median island), dividers
    per road segment, zebra crossings as 4-vertex counter-clockwise rectangles. Lanes: both
    directions of every road plus connector lanes through intersections; every lane has at least
    one successor, and each successor starts exactly where its predecessor ends.
    """
    cfg = config
    rng = np.random.default_rng(cfg.seed)
    rotation_deg = float(rng.uniform(0.0, 90.0)) if cfg.rotation_deg is None else float(cfg.rotation_deg)
    nodes, edges = _build_graph(rng, cfg)
    edges = _drop_streets(rng, edges, len(nodes), cfg.street_drop_probability)
    ends = _node_ends(edges, len(nodes))
    trims = _assign_trims(ends, edges, rng.uniform(*cfg.corner_radius_m, len(nodes)))
    degree = np.array([len(lst) for lst in ends])
    crossing_draw = rng.random((len(edges), 2))

    lane_xy: list[FloatArray] = []
    lane_succ: list[list[int]] = []
    elements: list[tuple[Category, FloatArray]] = []
    roads: list[_Road] = []

    def new_lane(xy: FloatArray) -> int:
        lane_xy.append(xy)
        lane_succ.append([])
        return len(lane_xy) - 1

    ext = _CROSSING_GAP_M + cfg.crossing_width_m + _STOP_SETBACK_M
    for k, e in enumerate(edges):
        s = e.street
        length = float(cumulative_length(e.xy_m)[-1])
        centre = _substring(e.xy_m, trims[(k, 0)], length - trims[(k, 1)])
        nrm = _normals(centre)
        fwd = [new_lane(centre - s.lane_offset_m(i) * nrm) for i in range(s.lanes)]
        bwd = [new_lane((centre + s.lane_offset_m(i) * nrm)[::-1]) for i in range(s.lanes)]
        w = s.half_width_m
        roads.append(_Road(centre, fwd, bwd, centre + w * nrm, centre - w * nrm))

        # crossings at the ends that are real intersections, room permitting
        seg_len = float(cumulative_length(centre)[-1])
        cross = [
            degree[e.a] >= 3 and crossing_draw[k, 0] < cfg.crossing_probability,
            degree[e.b] >= 3 and crossing_draw[k, 1] < cfg.crossing_probability,
        ]
        if cross[0] + cross[1] > 0 and seg_len < (cross[0] + cross[1]) * ext + 2.0:
            cross = [cross[0], False] if seg_len >= ext + 2.0 else [False, False]
        s_mid = _CROSSING_GAP_M + cfg.crossing_width_m / 2
        for side, at in ((0, s_mid), (1, seg_len - s_mid)):
            if not cross[side]:
                continue
            c = _substring(centre, max(at - 1.0, 0.0), min(at + 1.0, seg_len), eps_m=0.0)
            mid = np.array([np.interp(at, cumulative_length(centre), centre[:, i]) for i in range(2)])
            rect = _crossing_rect(mid, unit(c[-1] - c[0]), cfg.crossing_width_m / 2, w - _CROSSING_CURB_GAP_M)
            elements.append((Category.PED_CROSSING, rect))

        # dividers (stop before crossings) and the median island
        s0 = ext if cross[0] else 0.0
        s1 = seg_len - (ext if cross[1] else 0.0)
        if s1 - s0 >= 2.0:
            part = _substring(centre, s0, s1)
            pn = _normals(part)
            offsets = [s.median_m / 2 + i * s.lane_width_m for i in range(1, s.lanes)]
            for off in offsets:
                elements.append((Category.DIVIDER, part + off * pn))
                elements.append((Category.DIVIDER, part - off * pn))
            if s.centre_line:
                elements.append((Category.DIVIDER, part))
        if s.median_m > 0:
            nose = _STOP_SETBACK_M + s.median_m / 2
            i0, i1 = s0 + nose, s1 - nose
            if i1 - i0 >= 2.0:
                elements.append((Category.BOUNDARY, _island(_substring(centre, i0, i1), s.median_m / 2)))

    _connect_lanes(ends, roads, lane_xy, lane_succ, new_lane)
    for ring in _trace_curbs(ends, roads):
        elements.append((Category.BOUNDARY, ring))

    # local_m -> CRS metres: rotate about the layout centre, then shift onto the projected origin
    crs = utm_crs_for_lonlat(*cfg.origin_lonlat_deg)
    origin_xy = Projector(crs).xy_m_from_lonlat(np.array([cfg.origin_lonlat_deg], dtype=np.float64))[0]
    centre_local = np.array(cfg.size_m, dtype=np.float64) / 2
    th = math.radians(rotation_deg)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])

    def to_crs(arrays: list[FloatArray]) -> list[FloatArray]:
        if not arrays:
            return []
        flat = (np.concatenate(arrays) - centre_local) @ rot.T + origin_xy
        return np.split(flat, np.cumsum([len(a) for a in arrays])[:-1])

    elem_xy = to_crs([xy for _, xy in elements])
    map_elements = [MapElement(cat, np.ascontiguousarray(xy)) for (cat, _), xy in zip(elements, elem_xy, strict=True)]
    lanes = [
        Lane(i, np.ascontiguousarray(xy), tuple(succ))
        for i, (xy, succ) in enumerate(zip(to_crs(lane_xy), lane_succ, strict=True))
    ]
    return RoadMap(
        name=f"procedural-seed{cfg.seed}",
        elements=VectorMap(crs, map_elements, name=f"procedural-seed{cfg.seed}"),
        lanes=lanes,
        origin_lonlat_deg=(float(cfg.origin_lonlat_deg[0]), float(cfg.origin_lonlat_deg[1])),
    )


def _outward(road: _Road, side: int) -> FloatArray:
    """Unit direction from the node into the road at a trimmed road end (``side`` 0: node a, 1: node b)."""
    c = road.centre
    return unit(c[1] - c[0]) if side == 0 else unit(c[-2] - c[-1])


def _connect_lanes(
    ends: list[list[_End]],
    roads: list[_Road],
    lane_xy: list[FloatArray],
    lane_succ: list[list[int]],
    new_lane: Callable[[FloatArray], int],
) -> None:
    """Connector lanes through every node: straight on, left and right turns (no U-turns)."""
    joins: list[tuple[int, int]] = []  # (incoming lane id, outgoing lane id)
    for lst in ends:
        deg = len(lst)
        if deg < 2:
            continue
        outward = [_outward(roads[end.edge], end.side) for end in lst]
        # incoming lanes end at this node; outgoing lanes start here (innermost first)
        incoming = [roads[end.edge].fwd if end.side == 1 else roads[end.edge].bwd for end in lst]
        outgoing = [roads[end.edge].fwd if end.side == 0 else roads[end.edge].bwd for end in lst]
        # turn angle (radians, > 0 left) from road end k into road end j, for all k != j
        turn = np.full((deg, deg), np.nan)
        for k in range(deg):
            for j in range(deg):
                if j != k:
                    h_in, h_out = -outward[k], outward[j]
                    turn[k, j] = math.atan2(float(cross_2d(h_in, h_out)), float(h_in @ h_out))
        pairs = _lane_pairs(turn, [len(x) for x in incoming], [len(x) for x in outgoing])
        for k, i, j, o in sorted(pairs):
            joins.append((incoming[k][i], outgoing[j][o]))
    if not joins:
        return
    ids = np.array(joins, dtype=np.int64)
    p = np.array([lane_xy[a][-1] for a in ids[:, 0]])
    hp = unit(p - np.array([lane_xy[a][-2] for a in ids[:, 0]]))
    q = np.array([lane_xy[b][0] for b in ids[:, 1]])
    hq = unit(np.array([lane_xy[b][1] for b in ids[:, 1]]) - q)
    for (lid_in, lid_out), curve in zip(joins, _bezier_connect(p, hp, q, hq, SAMPLE_STEP_M), strict=True):
        cid = new_lane(curve)
        lane_succ[lid_in].append(cid)
        lane_succ[cid].append(lid_out)


def _lane_pairs(turn_rad: FloatArray, n_in: list[int], n_out: list[int]) -> set[tuple[int, int, int, int]]:
    """Which lanes join at a node: ``(end in, lane index in, end out, lane index out)`` tuples.

    ``turn_rad[k, j]`` is the turn (radians, > 0 left) from road end ``k`` into road end ``j``
    (NaN on the diagonal: no U-turns); ``n_in``/``n_out`` count each end's incoming/outgoing
    lanes (index 0 innermost). Straight on (and any way on at a 2-road bend) keeps the lane,
    left turns join innermost lanes, right turns outermost. Gaps are then filled so that every
    incoming lane has a successor and every outgoing lane a predecessor.
    """
    deg = len(n_in)
    pairs: set[tuple[int, int, int, int]] = set()

    def natural_lane(k: int, j: int, o: int) -> int:
        phi = turn_rad[k, j]
        if deg == 2 or abs(phi) < _TURN_RAD:
            return min(o, n_in[k] - 1)
        return 0 if phi > 0 else n_in[k] - 1

    for k in range(deg):
        for j in range(deg):
            if j == k:
                continue
            phi = turn_rad[k, j]
            if deg == 2 or abs(phi) < _TURN_RAD:
                for i in range(n_in[k]):
                    pairs.add((k, i, j, min(i, n_out[j] - 1)))
                for o in range(n_in[k], n_out[j]):
                    pairs.add((k, n_in[k] - 1, j, o))
            else:
                o = 0 if phi > 0 else n_out[j] - 1
                pairs.add((k, natural_lane(k, j, o), j, o))
    for k in range(deg):
        served = {i for kk, i, _, _ in pairs if kk == k}
        j_best = int(np.nanargmin(np.abs(turn_rad[k])))
        pairs.update((k, i, j_best, min(i, n_out[j_best] - 1)) for i in range(n_in[k]) if i not in served)
    for j in range(deg):
        fed = {o for _, _, jj, o in pairs if jj == j}
        k_best = int(np.nanargmin(np.abs(turn_rad[:, j])))
        pairs.update((k_best, natural_lane(k_best, j, o), j, o) for o in range(n_out[j]) if o not in fed)
    return pairs


def _trace_curbs(ends: list[list[_End]], roads: list[_Road]) -> list[FloatArray]:
    """Closed curb polylines (N + 1, 2), one per face of the road graph, curb returns included.

    Half-edge ``2e`` runs a -> b of edge ``e``, ``2e + 1`` runs b -> a; each carries the curb on
    its left. Arriving at a node through road end ``k`` (counter-clockwise order), the face on the
    left continues along the road end ``k - 1`` clockwise next to it.
    """
    n_half = 2 * len(roads)

    def curb(h: int) -> FloatArray:
        r = roads[h // 2]
        return r.curb_left if h % 2 == 0 else r.curb_right[::-1]

    nxt = np.full(n_half, -1, dtype=np.int64)
    for lst in ends:
        deg = len(lst)
        for k, end in enumerate(lst):
            h_arr = 2 * end.edge if end.side == 1 else 2 * end.edge + 1
            dep = lst[(k - 1) % deg]
            nxt[h_arr] = 2 * dep.edge if dep.side == 0 else 2 * dep.edge + 1
    has_next = np.flatnonzero(nxt >= 0)
    p = np.array([curb(h)[-1] for h in has_next]).reshape(-1, 2)
    hp = unit(p - np.array([curb(h)[-2] for h in has_next]).reshape(-1, 2))
    q = np.array([curb(int(nxt[h]))[0] for h in has_next]).reshape(-1, 2)
    hq = unit(np.array([curb(int(nxt[h]))[1] for h in has_next]).reshape(-1, 2) - q)
    arc: list[FloatArray | None] = [None] * n_half
    for h, curve in zip(has_next, _bezier_connect(p, hp, q, hq, SAMPLE_STEP_M), strict=True):
        arc[h] = curve[1:-1]
    rings: list[FloatArray] = []
    seen = np.zeros(n_half, dtype=bool)
    for h0 in range(n_half):
        if seen[h0] or nxt[h0] < 0:
            continue
        parts: list[FloatArray] = []
        h = h0
        while not seen[h]:
            seen[h] = True
            parts.append(curb(h))
            tail = arc[h]
            if tail is not None and len(tail):
                parts.append(tail)
            h = int(nxt[h])
        parts.append(parts[0][:1])
        rings.append(np.concatenate(parts))
    return rings

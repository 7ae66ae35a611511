"""The per-element change test: has a piece of the map changed since the tours before? (``docs/freshness.md``)

Per class, what the tours drew (each tour's lines, dilated by ``dilation_px``) where at least two
tours drew it is cut into **pieces**: its connected parts cut by a grid of ``piece_m`` squares
aligned to the tile. Each tour that sensed a piece (well inside its footprint) gives it one
observation: **drawn** (its lines, within ``aside_within_m``, cover at least half the piece) or
**missed**. Pixels of one element are not independent evidence (a tour that misses a line misses
all of it), so a piece counts once per tour, however many pixels it has.

Each piece's observations, in time order, feed Page's CUSUM (Page 1954), one per direction:

* **removal** (before: present, drawn with ``p``; after: absent, drawn with ``q``), each tour adding
  ``log(q / p)`` when it drew the piece and ``log((1 - q) / (1 - p))`` when it missed it;
* **addition** (before: absent; after: present), the same with the roles swapped.

``S_t = max(0, S_{t-1} + l_t)``. The current excursion (since the last ``S = 0``, the CUSUM's
maximum-likelihood change point) is a change once it reaches ``h`` and the observations up to
that reset establish the state before by ``h`` too (against the opposite state), so "since" falls
between the last pre-change and the first post-change observation. Lorden (1971): a CUSUM at
``h`` alarms falsely at most once per ``e^h`` observations; ``h`` is derived per tile from the
region's budget of false changes per 10 km^2 and night and the tile's observations per night
(:func:`alarm_threshold_nats`). ``p`` and ``q`` are estimated from the tile's pieces per class (a
two-component binomial mixture, :func:`estimate_rates`). A removal weighs each observation
against the place's own rate as its record so far predicts it, with a Beta prior whose strength
(how far places differ) is estimated from the tile's pieces (:func:`_removal_llr`,
:func:`piece_prior_tours`): a place the tours miss on every pass (an occlusion) makes each miss
weaker evidence, and a chance run of hits does not make the next misses stronger evidence than
the data support; a few places of a rate of their own among places alike are a mixture
(:func:`own_rate_share`). An addition's ``q`` is the place's own where it draws more ghosts than the
class. A removal whose post-change tours still draw the piece more often than ghosts
explain is refused (:func:`_drawn_too_often`). A move (an old place empties, a new one
within ``moved_within_m`` fills) is also tested jointly, each tour adding both places' evidence
(:func:`move_changes`): it alarms well before its slower half, the removal, would alone. A line
moved too little to leave its old place empty (old and new course in one piece) is tested by
the offsets of the tours' drawings across its piece (:func:`shift_changes`). Changed pieces next
to each other form one change; a removed and an added change of one class within
``moved_within_m`` are one ``moved`` change.

Frames: rasters are the tile's halo raster (:class:`pipeline.core.tiles.TileGrid`); outlines are
CRS metres. A change is reported by the tile whose proper area holds its centre (neighbours see
it in their halo too), but its stale evidence is dropped over the whole halo raster.

About 1,000 lines: the observations, the rates, the CUSUMs (alone, jointly, of offsets) and the
grouping of changed pieces are one test; each step's docstring states the law it assumes, which
the next step relies on.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import shapely
from scipy.spatial.distance import cdist
from scipy.special import bdtrc, betaln, gammaln

from pipeline.change.config import NS_PER_DAY, FreshnessConfig
from pipeline.core.elements import CATEGORIES, Category, FloatArray
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.observations import FOOTPRINT_CHANNEL, TileObservations

#: Share of a piece a tour's lines must cover to have drawn it, and of its footprint to have sensed it.
_HIT_SHARE = 0.5
_SENSED_SHARE = 0.5
#: Pieces smaller than this are slivers at the squares' corners: too few pixels to observe, m^2.
_MIN_PIECE_M2 = 0.5
#: Weight of the class rate, in tours, against a piece's own record (a Beta prior).
_PRIOR_TOURS = 4.0
#: The dating interval misses the true change point with at most this probability: it holds every
#: change point whose likelihood is within ln(1 / this) of the best (a likelihood-ratio bound).
_DATING_MISS = 0.01
#: A removal is refused when its post-change tours drew the piece so often that ghosts at the
#: class's rate explain it with at most this probability (a true removal is refused this rarely).
_STILL_DRAWN = 0.01
#: Bounds of the estimated rates: no tour source draws every piece, or never draws a ghost.
_RATE_BOUNDS = (0.005, 0.98)
#: A piece is a line, whose drawings have a lateral offset, when it is at least this many times
#: as long as it is wide (by its pixels' second moments): a 6.4 m piece holding a line's old and
#: new course 2 m apart is 3.2 times.
_LINE_ELONGATION = 2.0
#: Pixels a tour must draw in a piece for the offset of its drawing to be measured.
_MIN_OFFSET_PX = 8
#: The residual spread of offsets when a tile has too few to estimate it, m (and its floor: the
#: raster's quantisation).
_OFFSET_SIGMA_M = (0.3, 0.05)
#: Offsets a tile needs to estimate their spread itself.
_MIN_OFFSETS = 30
#: Bounds of the share of offsets that are outliers (a ghost or a line drawn far aside in the
#: piece): never 0, which would let one tour's offset weigh without bound.
_OUTLIER_SHARE_BOUNDS = (0.01, 0.5)
#: Bounds of the estimated prior strength of a place's own hit rate, tours: at the upper bound a
#: place's record barely moves its rate (places alike); at the lower, a few tours set it.
_PRIOR_TOURS_BOUNDS = (2.0, 200.0)
#: Bounds of the share of places with a hit rate of their own (:func:`own_rate_share`): never 0,
#: which would weigh the misses of a place the source sees badly as if it were an average one.
_OWN_RATE_SHARE_BOUNDS = (0.01, 0.5)
#: The prior strength of a place of its own rate, tours: the lower bound of the places' prior.
_OWN_RATE_PRIOR_TOURS = _PRIOR_TOURS_BOUNDS[0]


class ChangeKind(StrEnum):
    ADDED = "added"
    REMOVED = "removed"
    MOVED = "moved"


@dataclass(frozen=True, slots=True)
class TileChange:
    """One change of the world that a tile's tours show.

    Attributes:
        category: the class that changed.
        kind: added, removed or moved (a removed and an added area of the class side by side).
        tile: the tile that reports it.
        outline_xy_m: (N, 2) ring around the changed place, CRS metres, N >= 3 (not closed).
        since_ns: start of the first tour after the change (UTC ns): the world changed between
            ``before_ns`` and ``since_ns``.
        before_ns: start of the last tour before it.
        n_before, n_after: tours that sensed the place before / after the change (drew or missed it).
        evidence_nats: the CUSUM's peak over the change, nats (at least the tile's threshold).
        area_m2: the changed pixels' area.
    """

    category: Category
    kind: ChangeKind
    tile: TileKey
    outline_xy_m: FloatArray
    since_ns: int
    before_ns: int
    n_before: int
    n_after: int
    evidence_nats: float
    area_m2: float

    def to_json(self) -> dict[str, Any]:
        return {
            "category": self.category.value,
            "kind": self.kind.value,
            "tile": [self.tile.ix, self.tile.iy],
            "outline_xy_m": np.round(self.outline_xy_m, 3).tolist(),
            "since_ns": int(self.since_ns),
            "before_ns": int(self.before_ns),
            "n_before": int(self.n_before),
            "n_after": int(self.n_after),
            "evidence_nats": round(float(self.evidence_nats), 3),
            "area_m2": round(float(self.area_m2), 3),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any], crs: str) -> TileChange:
        return cls(
            Category(obj["category"]),
            ChangeKind(obj["kind"]),
            TileKey(crs, int(obj["tile"][0]), int(obj["tile"][1])),
            np.asarray(obj["outline_xy_m"], dtype=np.float64),
            int(obj["since_ns"]),
            int(obj["before_ns"]),
            int(obj["n_before"]),
            int(obj["n_after"]),
            float(obj["evidence_nats"]),
            float(obj["area_m2"]),
        )


@dataclass(slots=True)
class ChangeTest:
    """A tile's change test.

    Attributes:
        changes: the changes the tile reports (centre in its proper area).
        stale_px: (T, H, W) bool, per tour of the observations (their order), where its evidence
            is stale: around every change the test found in the halo raster, for the tours before
            that change's split. None when nothing is stale.
    """

    changes: list[TileChange]
    stale_px: npt.NDArray[np.bool_] | None


@dataclass(slots=True)
class _Area:
    kind: ChangeKind
    mask: npt.NDArray[np.bool_]
    centre_px: tuple[float, float]
    evidence: float
    n_before: int
    n_after: int
    reset: int
    last_before: int
    first_after: int


@dataclass(frozen=True, slots=True)
class PieceRecord:
    """The observations of a tile's pieces of one class, tours in time order.

    Attributes:
        labels: (H, W) int, piece index + 1 per pixel of the halo raster, 0 outside every piece.
        seen: (T, P) int8, per tour and piece: 1 drawn, 0 missed, -1 not sensed.
        part_seen: (T, E) int8, the same per element (connected part): sensed if any piece was.
        part_of: (P,) the element (column of ``part_seen``) of each piece.
        near_pairs: (M, 2) pieces ``i < j`` of different elements within ``moved_within_m`` of
            each other: where one element may have moved to the other's place (the joint test,
            :func:`move_changes`).
        offset_m: (T, P) per tour and piece, the signed distance across the piece from its
            pixels' centre to the centre of what the tour drew there, metres; NaN where the tour
            did not draw it, drew fewer than :data:`_MIN_OFFSET_PX` pixels, or the piece is not
            a line (:func:`_offsets`; empty for crossings).
    """

    labels: npt.NDArray[np.int32]
    seen: npt.NDArray[np.int8]
    part_seen: npt.NDArray[np.int8]
    part_of: npt.NDArray[np.intp]
    near_pairs: npt.NDArray[np.intp] = field(default_factory=lambda: np.zeros((0, 2), np.intp))
    offset_m: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def n_pieces(self) -> int:
        return int(self.seen.shape[1])


@dataclass(frozen=True, slots=True)
class Rates:
    """A class's estimated rates in a tile: ``p`` (a tour draws a present piece) and ``q`` (draws
    an absent one), from the pieces' records; ``prior_tours``, how far the places of the class
    differ in ``p``, as the strength (in tours) of the Beta prior that a place's own rate is drawn
    from (:func:`place_prior_tours`): large when every place is drawn at ``p``, small when some
    are seen far better or worse than others; ``own_share``, the share of places whose rate is
    their own instead (a prior worth :data:`_OWN_RATE_PRIOR_TOURS`, :func:`own_rate_share`):
    a few places that the source sees much worse than the rest, among places alike."""

    p: float
    q: float
    prior_tours: float = _PRIOR_TOURS
    own_share: float = 0.0


@dataclass(frozen=True, slots=True)
class PieceChange:
    """A piece whose CUSUM alarmed (tour indices in time order): ``reset``, the CUSUM's last reset
    (the maximum-likelihood change point: tours up to it are pre-change); the change happened
    between ``last_before`` and ``first_after`` (the dating interval, :data:`_DATING_MISS`);
    ``score``, the excursion's peak, nats."""

    piece: int
    kind: ChangeKind
    reset: int
    last_before: int
    first_after: int
    score: float
    n_before: int
    n_after: int


def detect_tile_changes(obs: TileObservations, grid: TileGrid, config: FreshnessConfig) -> ChangeTest:
    """Run the change test on one tile's observations (see the module docstring)."""
    order = _timed_order(obs)
    if not config.detect or len(order) < config.min_tours_before + config.min_tours_after:
        return ChangeTest([], None)
    times = obs.started_ns[order]
    records = piece_records(obs.rasters[order], grid, config)
    h = alarm_threshold_nats(records, times, grid, config)
    changes: list[TileChange] = []
    stale = np.zeros((obs.n_tours, *obs.rasters.shape[2:]), dtype=bool)
    margin = np.ones((2 * round(config.stale_margin_m / grid.resolution_m) + 1,) * 2, np.uint8)
    within_px = config.moved_within_m / grid.resolution_m
    min_px = max(1, round(config.min_area_m2 / grid.resolution_m**2))
    rates = tile_rates(records, config)
    priors = piece_prior_tours(records, rates)  # each piece's own
    offsets = offset_law(records, config)
    for c, category in enumerate(CATEGORIES):
        record = records[c]
        if record.n_pieces == 0:
            continue
        found = piece_changes(record.seen, rates[c], h, config, priors[c])
        found += move_changes(record, rates[c], h, config, priors[c], found)
        found += shift_changes(record.offset_m, offsets, h, config)
        for area in _pair_moves(_areas(found, record.labels, min_px), within_px):
            stale[order[: area.reset + 1]] |= cv2.dilate(area.mask.astype(np.uint8), margin).astype(bool)[None]
            if _in_tile_proper(area.centre_px, grid):
                changes.append(
                    TileChange(
                        category,
                        area.kind,
                        obs.key,
                        _outline_xy_m(area.mask, grid, obs.key),
                        int(times[area.first_after]),
                        int(times[area.last_before]),
                        area.n_before,
                        area.n_after,
                        area.evidence,
                        float(area.mask.sum()) * grid.resolution_m**2,
                    )
                )
    return ChangeTest(changes, stale if stale.any() else None)


def tile_statistics(
    obs: TileObservations, grid: TileGrid, config: FreshnessConfig
) -> tuple[float, dict[Category, Rates]]:
    """The tile's alarm threshold (nats) and each class's estimated rates, as the test uses them
    (for the benchmark's bound ``ln(N) / I``)."""
    order = _timed_order(obs)
    records = piece_records(obs.rasters[order], grid, config)
    h = alarm_threshold_nats(records, obs.started_ns[order], grid, config)
    return h, dict(zip(CATEGORIES, tile_rates(records, config), strict=True))


def _timed_order(obs: TileObservations) -> npt.NDArray[np.int64]:
    """The indices of the tours of known time, in time order (stable)."""
    if len(obs.started_ns) != obs.n_tours:
        return np.zeros(0, np.int64)
    timed = np.flatnonzero(obs.started_ns > 0)
    return timed[np.argsort(obs.started_ns[timed], kind="stable")]


def piece_records(rasters: npt.NDArray[np.uint8], grid: TileGrid, config: FreshnessConfig) -> list[PieceRecord]:
    """Per class, the pieces and their observations (module docstring); ``rasters``: (T, 4, H, W),
    tours in time order."""
    footprint = rasters[:, FOOTPRINT_CHANNEL]
    classes = rasters[:, :FOOTPRINT_CHANNEL]
    drawn = _dilated(classes, config.dilation_px) & (footprint > 0)[:, None]
    near = _dilated(classes, round(config.aside_within_m / grid.resolution_m))
    sensed = _eroded(footprint, round(config.sensed_margin_m / grid.resolution_m))
    size = rasters.shape[-1]
    piece_px = max(1, round(config.piece_m / grid.resolution_m))
    cells = (np.arange(size) - grid.halo_px) // piece_px  # squares aligned to the tile proper
    cell_id = (cells[:, None] - cells.min()) * (cells.max() - cells.min() + 1) + (cells[None, :] - cells.min())
    min_px = max(1, round(_MIN_PIECE_M2 / grid.resolution_m**2))
    out = []
    for c in range(FOOTPRINT_CHANNEL):
        support = (drawn[:, c].sum(axis=0) >= 2).astype(np.uint8)
        n_parts, parts = cv2.connectedComponents(support, connectivity=8)
        labels = np.zeros((size, size), np.int32)
        if n_parts > 1:
            key = np.where(parts > 0, parts.astype(np.int64) * (cell_id.max() + 1) + cell_id, -1)
            _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
            inverse = inverse.reshape(size, size)
            # index 0 is the background (key -1); slivers go to the background too
            keep = counts >= min_px
            keep[0] = False
            remap = np.zeros(len(counts), np.int32)
            remap[keep] = np.arange(1, int(keep.sum()) + 1)
            labels = remap[inverse]
        n_pieces = int(labels.max())
        seen = np.full((len(rasters), n_pieces), -1, np.int8)
        if n_pieces:
            # per tour and piece, the share of its pixels drawn near / sensed: one bincount over the
            # pieces' pixels only (a few thousand of the raster's 83,000), every tour at once;
            # 30x faster than a bincount of the whole raster per tour (measured, 60 tours)
            at = np.flatnonzero(labels)
            piece = labels.ravel()[at] - 1
            slot = (np.arange(len(rasters))[:, None] * n_pieces + piece[None, :]).ravel()
            cells_tp = len(rasters) * n_pieces
            area = np.bincount(piece, minlength=n_pieces).astype(np.float64)
            near_px = near[:, c].reshape(len(rasters), -1)[:, at].ravel()
            sensed_px = sensed.reshape(len(rasters), -1)[:, at].ravel()
            covered = np.bincount(slot, weights=near_px, minlength=cells_tp).reshape(-1, n_pieces) / area
            inside = np.bincount(slot, weights=sensed_px, minlength=cells_tp).reshape(-1, n_pieces) / area
            seen[:] = np.where(covered >= _HIT_SHARE, 1, np.where(inside >= _SENSED_SHARE, 0, -1))
        part_of = np.zeros(n_pieces, np.int64)
        if n_pieces:
            part_of[labels[labels > 0] - 1] = parts[labels > 0]
        _, part_index = np.unique(part_of, return_inverse=True)
        part_seen = np.full((len(rasters), int(part_index.max(initial=-1)) + 1), -1, np.int8)
        if n_pieces:
            np.maximum.at(part_seen, (slice(None), part_index), seen)
        near_pairs = _near_pairs(labels, part_index, cells, config.moved_within_m / grid.resolution_m)
        offset = np.zeros((0, 0))
        if CATEGORIES[c] is not Category.PED_CROSSING and n_pieces:
            offset = _offsets((classes[:, c] > 0) & (footprint > 0), labels, seen) * grid.resolution_m
        out.append(PieceRecord(labels, seen, part_seen, part_index.astype(np.intp), near_pairs, offset))
    return out


def _offsets(
    drawn: npt.NDArray[np.bool_], labels: npt.NDArray[np.int32], seen: npt.NDArray[np.int8]
) -> npt.NDArray[np.float64]:
    """(T, P) offsets of each tour's drawing across each piece, pixels (:attr:`PieceRecord.offset_m`);
    ``drawn`` (T, H, W): the tour's undilated lines of the class inside its footprint. Across is
    the direction of the least spread of the piece's pixels (their second moments): a piece that
    holds a line's old and new course (a move smaller than what two or more tours drew covers)
    has its centre between them, and each tour's drawing on one side or the other."""
    at = np.flatnonzero(labels)
    n_pieces = int(labels.max())
    piece = labels.ravel()[at] - 1
    rows, cols = np.divmod(at, labels.shape[1])
    area = np.bincount(piece, minlength=n_pieces).astype(np.float64)
    dr = rows - (np.bincount(piece, rows, n_pieces) / area)[piece]
    dc = cols - (np.bincount(piece, cols, n_pieces) / area)[piece]
    a = np.bincount(piece, dr * dr, n_pieces) / area
    b = np.bincount(piece, dr * dc, n_pieces) / area
    c = np.bincount(piece, dc * dc, n_pieces) / area
    root = np.sqrt((a - c) ** 2 / 4 + b**2)
    least, most = (a + c) / 2 - root, (a + c) / 2 + root
    # eigenvector of the least spread: (b, least - a), or an axis where the moments are uncorrelated
    nr, nc = (
        np.where(np.abs(b) > 1e-9, b, np.where(a <= c, 1.0, 0.0)),
        np.where(np.abs(b) > 1e-9, least - a, np.where(a <= c, 0.0, 1.0)),
    )
    norm = np.hypot(nr, nc)
    nr, nc = nr / norm, nc / norm
    line = most >= _LINE_ELONGATION**2 * np.maximum(least, 1e-9)
    across = dr * nr[piece] + dc * nc[piece]
    t = len(drawn)
    px = drawn.reshape(t, -1)[:, at].astype(np.float64)
    slot = (np.arange(t)[:, None] * n_pieces + piece[None, :]).ravel()
    count = np.bincount(slot, weights=px.ravel(), minlength=t * n_pieces).reshape(t, n_pieces)
    total = np.bincount(slot, weights=(px * across[None, :]).ravel(), minlength=t * n_pieces).reshape(t, n_pieces)
    offset = total / np.maximum(count, 1.0)
    offset[(count < _MIN_OFFSET_PX) | (seen != 1) | ~line[None, :]] = np.nan
    return offset


def _near_pairs(
    labels: npt.NDArray[np.int32], part_of: npt.NDArray[np.intp], cells: npt.NDArray[np.int64], within_px: float
) -> npt.NDArray[np.intp]:
    """(M, 2) pieces ``i < j`` of different elements whose pixels come within ``within_px``.
    Only pieces in the same or a neighbouring square can (``within_px`` is below a square's
    edge), so the exact pixel distance is computed for those pairs alone: a tile has a few
    hundred pieces, and all pixel pairs within the distance would be millions."""
    at = np.flatnonzero(labels)
    if len(at) == 0:
        return np.zeros((0, 2), np.intp)
    piece = labels.ravel()[at] - 1
    order = np.argsort(piece, kind="stable")
    rows, cols = np.divmod(at[order], labels.shape[1])
    starts = np.searchsorted(piece[order], np.arange(int(piece.max()) + 2))
    squares = np.column_stack([cells[rows[starts[:-1]]], cells[cols[starts[:-1]]]])  # each piece's square
    by_square: dict[tuple[int, int], list[int]] = {}
    for i, (sy, sx) in enumerate(squares.tolist()):
        by_square.setdefault((sy, sx), []).append(i)
    pairs = []
    for i, (sy, sx) in enumerate(squares.tolist()):
        a = np.column_stack([rows[starts[i] : starts[i + 1]], cols[starts[i] : starts[i + 1]]])
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                for j in by_square.get((sy + dy, sx + dx), ()):
                    if j <= i or part_of[i] == part_of[j]:
                        continue
                    b = np.column_stack([rows[starts[j] : starts[j + 1]], cols[starts[j] : starts[j + 1]]])
                    if cdist(a, b).min() <= within_px:
                        pairs.append((i, j))
    return np.array(sorted(pairs), np.intp).reshape(-1, 2)


def alarm_threshold_nats(
    records: Sequence[PieceRecord], times_ns: npt.NDArray[np.int64], grid: TileGrid, config: FreshnessConfig
) -> float:
    """``h = ln(n / f)``: ``n``, the tile's tests per night (element observations over the span of its
    tours' times, at least one night); ``f``, the false changes the budget allows the tile per night.
    A CUSUM alarms falsely at most once per ``e^h`` observations (Lorden 1971), so the expected
    false changes per night stay within ``n e^{-h} = f``. An element (a connected part of the
    drawn pixels) counts once per tour that sensed it, not once per piece: a tour misses a whole
    line at once, so its pieces' false alarms come together and are reported as one change.
    The joint tests of moves (:func:`move_changes`) count the same way: two per pair of elements
    near each other (either may be the one that moved) and tour that sensed both; and the shift
    tests of lines (:func:`shift_changes`), two per element and tour that drew it (either side).
    Never below 1 nat (a tile of almost no observations)."""
    n_obs = sum(int((r.part_seen >= 0).sum()) + _pair_observations(r) + _shift_observations(r) for r in records)
    nights = max(1.0, float(times_ns.max() - times_ns.min()) / NS_PER_DAY) if len(times_ns) else 1.0
    tile_km2 = grid.tile_size_m**2 / 1e6
    allowed = config.false_changes_per_10km2_night * tile_km2 / 10.0
    return max(1.0, math.log(max(n_obs / nights, 1.0) / allowed))


def _shift_observations(record: PieceRecord) -> int:
    """Tests of the shift test in one class: two per element and tour that drew it, for lines."""
    return 2 * int((record.part_seen == 1).sum()) if record.offset_m.size else 0


def _pair_observations(record: PieceRecord) -> int:
    """Tests of the joint move test in one class: per pair of elements with pieces near each
    other, two per tour that sensed both."""
    if len(record.near_pairs) == 0:
        return 0
    parts = np.unique(np.sort(record.part_of[record.near_pairs], axis=1), axis=0)
    sensed = record.part_seen >= 0
    return 2 * int((sensed[:, parts[:, 0]] & sensed[:, parts[:, 1]]).sum())


def estimate_rates(seen: npt.NDArray[np.int8], config: FreshnessConfig, iterations: int = 30) -> Rates:
    """``p`` and ``q`` of one class from its pieces' records ``seen`` (T, P) (``prior_tours``:
    :data:`_PRIOR_TOURS`; :func:`tile_rates` estimates it).

    Each piece's record is split at its maximum-likelihood change point (two Bernoulli segments,
    :func:`_segments`), so a piece that changed gives a present and an absent segment instead of
    one record between the two rates. The segments (drawn k of n sensing tours) are fitted by a
    two-component binomial mixture, by EM, with Beta priors worth :data:`_PRIOR_TOURS` tours at
    ``hit_prob`` and ``ghost_prob`` (a tile of few pieces keeps the priors)."""
    k, n = _segments(seen)
    p0, q0 = config.hit_prob, config.ghost_prob
    p, q, share = p0, q0, 0.5
    lo, hi = _RATE_BOUNDS
    for _ in range(iterations):
        log_p = k * math.log(p) + (n - k) * math.log(1 - p) + math.log(share)
        log_q = k * math.log(q) + (n - k) * math.log(1 - q) + math.log(1 - share)
        w = 1.0 / (1.0 + np.exp(np.clip(log_q - log_p, -50, 50)))  # P(present | segment)
        p = float((np.dot(w, k) + _PRIOR_TOURS * p0) / (np.dot(w, n) + _PRIOR_TOURS))
        q = float((np.dot(1 - w, k) + _PRIOR_TOURS * q0) / (np.dot(1 - w, n) + _PRIOR_TOURS))
        share = float(np.clip(w.mean() if len(w) else 0.5, 0.01, 0.99))
        q = min(max(q, lo), hi)
        p = min(max(p, 2 * q), hi)
    return Rates(p, q)


def tile_rates(records: Sequence[PieceRecord], config: FreshnessConfig) -> list[Rates]:
    """Each class's :class:`Rates` in a tile: ``p`` and ``q`` per class (:func:`estimate_rates`),
    ``prior_tours`` pooled over the classes (:func:`place_prior_tours`): how unevenly a tour source
    sees places is a property of the source and the streets more than of a class, and one class
    of a tile often has too few elements to tell; ``own_share`` pooled likewise
    (:func:`own_rate_share`)."""
    rates = [estimate_rates(r.seen, config) for r in records]
    _, excess, pairs = _pooled_dispersion(records, rates)
    w = place_prior_tours(excess, pairs)
    share = own_rate_share(records, [replace(c, prior_tours=w) for c in rates])
    return [replace(c, prior_tours=w, own_share=share) for c in rates]


def piece_prior_tours(records: Sequence[PieceRecord], rates: Sequence[Rates]) -> list[npt.NDArray[np.float64]]:
    """Per class, each piece's ``prior_tours`` with its own element's pieces left out of the
    estimate: an element that changed but whose record does not yet show a change point (a few
    misses after many hits) reads as a place of another rate, and would weaken the test of its own
    removal."""
    terms, excess, pairs = _pooled_dispersion(records, rates)
    out = []
    for r, (e, n) in zip(records, terms, strict=True):
        n_parts = r.part_seen.shape[1]
        by_part_e = np.bincount(r.part_of, weights=e, minlength=n_parts)
        by_part_n = np.bincount(r.part_of, weights=n, minlength=n_parts)
        own_e, own_n = by_part_e[r.part_of], by_part_n[r.part_of]
        out.append(np.array([place_prior_tours(excess - a, pairs - b) for a, b in zip(own_e, own_n, strict=True)]))
    return out


def _pooled_dispersion(
    records: Sequence[PieceRecord], rates: Sequence[Rates]
) -> tuple[list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]], float, float]:
    """Per class, :func:`_dispersion_terms` of its pieces; and their sums over the classes."""
    terms = [_dispersion_terms(r.seen, c.p, c.q) for r, c in zip(records, rates, strict=True)]
    return terms, sum(float(e.sum()) for e, _ in terms), sum(float(n.sum()) for _, n in terms)


def place_prior_tours(excess: float, pairs: float) -> float:
    """How far places differ in their hit rate, as a Beta prior's strength ``w`` in tours (a
    place's rate ~ Beta(w p, w (1 - p))), from the sums of :func:`_dispersion_terms`.

    Method of moments of the beta-binomial: for ``k`` hits in ``n`` tours,
    ``E[(k - n p)^2] = n p (1 - p) (1 + (n - 1) rho)`` with ``rho = 1 / (w + 1)``; ``rho`` is the
    excess of the squared deviations over the binomial's, per pair of tours. Without excess (every
    place at ``p``, as a source whose misses are the same everywhere), ``w`` is at its upper bound
    and a place's record barely moves its rate: a chance run of hits does not make the next
    misses stronger evidence of a removal. Without records, :data:`_PRIOR_TOURS`."""
    lo, hi = _PRIOR_TOURS_BOUNDS
    if pairs <= 1e-9:
        return _PRIOR_TOURS
    if excess <= 0:
        return hi
    return float(min(max(pairs / excess - 1.0, lo), hi))


def own_rate_share(records: Sequence[PieceRecord], rates: Sequence[Rates], iterations: int = 30) -> float:
    """The share of a tile's places whose hit rate is their own, by EM over the pieces' whole
    records (no change point, :func:`_splits`; each weighted by how likely it is a present
    element's: :func:`_whole_records`), pooled over the classes.

    The law of a place's hits: a mixture of the class's places alike (its rate ~ Beta with the
    strength ``prior_tours``) and, at this share, places of their own rate (a Beta worth
    :data:`_OWN_RATE_PRIOR_TOURS`, 2 tours). One strength for every place is the
    method-of-moments average: where nearly every place is drawn at ``p`` it is large, and a
    piece that the source draws at 0.4 where the class is at 0.7 (the edge of the tours' range, a
    lane that sees it through traffic) was weighed as a place at 0.7, each miss strong evidence
    of a removal: false removals under the ghosts family. Bounded by
    :data:`_OWN_RATE_SHARE_BOUNDS`."""
    log_bf: list[npt.NDArray[np.float64]] = []  # per piece: log Bayes factor, own rate against alike
    weights: list[npt.NDArray[np.float64]] = []
    for r, c in zip(records, rates, strict=True):
        k, n, present = _whole_records(r.seen, c.p, c.q)
        own = _beta_binomial_ll(k, n, c.p, _OWN_RATE_PRIOR_TOURS)
        log_bf.append(own - _beta_binomial_ll(k, n, c.p, c.prior_tours))
        weights.append(present)
    lo, hi = _OWN_RATE_SHARE_BOUNDS
    present = np.concatenate(weights) if weights else np.zeros(0)
    if present.sum() <= 1e-9:
        return lo
    bf = np.concatenate(log_bf)
    share = lo
    for _ in range(iterations):
        resp = 1.0 / (1.0 + np.exp(np.clip(-(bf + math.log(share / (1 - share))), -50, 50)))
        share = float(np.clip(np.dot(present, resp) / present.sum(), lo, hi))
    return share


def _beta_binomial_ll(
    k: npt.NDArray[np.float64], n: npt.NDArray[np.float64], p: float, w: float
) -> npt.NDArray[np.float64]:
    """Log probability of a record of ``k`` hits in ``n`` tours, in a given order, when the place's
    rate is Beta(``w p``, ``w (1 - p)``)."""
    return betaln(w * p + k, w * (1 - p) + n - k) - betaln(w * p, w * (1 - p))


def _dispersion_terms(
    seen: npt.NDArray[np.int8], p: float, q: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per piece of one class (its record in ``seen`` (T, P)): the excess of its squared
    deviation from ``n p`` over the binomial's, and ``p (1 - p)`` times its pairs of tours, each
    weighted by how likely the record is a present element's rather than a ghost's. Records with
    a change point (:func:`_splits`) or of fewer than two tours count 0.

    Pieces, not elements, because the test runs on pieces: an element's record (drawn where any
    of its pieces was) varies with how much of it a tour covered, which its pieces do not. The
    pieces of one element are not independent, but a ratio of sums is not biased by that; it
    weighs long elements more (measured on the two 800 m benchmark cities: removals found 0-9
    tours sooner than with element records, one false change more in 12 city-nights)."""
    k, n, present = _whole_records(seen, p, q)
    var = p * (1 - p)
    return present * ((k - n * p) ** 2 - n * var), present * n * (n - 1) * var


def _whole_records(
    seen: npt.NDArray[np.int8], p: float, q: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per piece of one class (its record in ``seen`` (T, P)): hits ``k``, sensing tours ``n``,
    and how likely the record is a present element's rather than a ghost's (at ``p`` and ``q``),
    0 for a record with a change point (:func:`_splits`) or of fewer than two tours: what the
    estimates of how far places differ are made from."""
    sensed = seen >= 0
    n = sensed.sum(axis=0).astype(np.float64)
    k = ((seen == 1) & sensed).sum(axis=0).astype(np.float64)
    # a record with a change point is left out: a changed element is not a place of another rate
    # (this leaves out a chance run too, which errs towards places alike)
    whole = ~_splits(seen)[0]
    use = ((n >= 2) & whole).astype(np.float64)
    log_ratio = k * math.log(q / p) + (n - k) * math.log((1 - q) / (1 - p))
    return k, n, use / (1.0 + np.exp(np.clip(log_ratio, -50, 50)))


def _segments(seen: npt.NDArray[np.int8]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(hits, observations) of each piece's two segments, split where two Bernoulli rates fit the
    record best (:func:`_splits`; a record it does not split is one segment); flat arrays, piece
    after piece."""
    split, (k1, n1, k2, n2) = _splits(seen)
    width = 1 + split.astype(np.intp)
    start = np.cumsum(width) - width
    hits, counts = np.empty(int(width.sum())), np.empty(int(width.sum()))
    hits[start], counts[start] = k1, n1
    hits[start[split] + 1], counts[start[split] + 1] = k2[split], n2[split]
    return hits, counts


def _splits(
    seen: npt.NDArray[np.int8],
) -> tuple[npt.NDArray[np.bool_], tuple[npt.NDArray[np.float64], ...]]:
    """Per piece of ``seen`` (T, P): whether its record (the tours that sensed it, in order) has
    a change point, and (hits, observations) before and after it (a record without one: the whole
    record, then zeros). The point is where two Bernoulli rates fit the record best; it counts
    when they fit better than one rate by more than the extra parameters cost (BIC: a rate and a
    change point, ``1.5 ln m`` for ``m`` observations), so an unchanged record stays whole. All
    pieces at once: the records are packed to the top of their columns."""
    sensed = seen >= 0
    m = sensed.sum(axis=0).astype(np.float64)
    order = np.argsort(~sensed, axis=0, kind="stable")
    cum = np.cumsum(np.take_along_axis(seen == 1, order, axis=0), axis=0, dtype=np.float64)
    total = cum[-1] if len(cum) else np.zeros(seen.shape[1])
    n_pieces = seen.shape[1]
    if seen.shape[0] < 2 or n_pieces == 0:
        zeros = np.zeros(n_pieces)
        return np.zeros(n_pieces, dtype=bool), (total, m, zeros, zeros)
    j = np.arange(1, seen.shape[0], dtype=np.float64)[:, None]  # observations before the point
    valid = j < m[None, :]
    k1, k2 = cum[:-1], total[None, :] - cum[:-1]
    ll = _bernoulli_ll(k1, np.where(valid, j, 1.0)) + _bernoulli_ll(k2, np.where(valid, m - j, 1.0))
    ll = np.where(valid, ll, -np.inf)
    best = np.argmax(ll, axis=0)
    cols = np.arange(n_pieces)
    gain = ll[best, cols] - _bernoulli_ll(total, np.maximum(m, 1.0))
    split = (m >= 2) & (gain >= 1.5 * np.log(np.maximum(m, 2.0)))
    n1 = best + 1.0
    return split, (
        np.where(split, k1[best, cols], total),
        np.where(split, n1, m),
        np.where(split, k2[best, cols], 0.0),
        np.where(split, m - n1, 0.0),
    )


def _bernoulli_ll(k: npt.NDArray[np.float64], n: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """Maximised log likelihood of k hits in n Bernoulli trials (0 log 0 = 0)."""
    r = k / n
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.nan_to_num(k * np.log(r)) + np.nan_to_num((n - k) * np.log1p(-r))


def piece_changes(
    seen: npt.NDArray[np.int8],
    rates: Rates,
    h: float,
    config: FreshnessConfig,
    prior_tours: npt.NDArray[np.float64] | None = None,
) -> list[PieceChange]:
    """The pieces whose current CUSUM excursion is a change (module docstring); ``seen`` (T, P);
    ``prior_tours`` (P,): each piece's (:func:`piece_prior_tours`; default the class's)."""
    out = []
    for piece in range(seen.shape[1]):
        mine = rates if prior_tours is None else replace(rates, prior_tours=float(prior_tours[piece]))
        x = seen[:, piece]
        steps = np.flatnonzero(x >= 0)
        if len(steps) < config.min_tours_before + config.min_tours_after:
            continue
        drawn = x[steps] == 1
        for kind in (ChangeKind.REMOVED, ChangeKind.ADDED):
            found = _cusum_change(drawn, mine, h, kind, config)
            if found is not None:
                reset, lo, hi, score, n_before, n_after = found
                out.append(
                    PieceChange(
                        piece, kind, int(steps[reset]), int(steps[lo]), int(steps[hi + 1]), score, n_before, n_after
                    )
                )
    return out


def move_changes(
    record: PieceRecord,
    rates: Rates,
    h: float,
    config: FreshnessConfig,
    prior_tours: npt.NDArray[np.float64] | None,
    alone: Sequence[PieceChange],
) -> list[PieceChange]:
    """Moves found by the joint test of two places near each other (``record.near_pairs``): the
    old place empties and the new one fills, observed by the same tours, so each tour's evidence
    is the sum of the removal's and the addition's log likelihood ratios (Kullback-Leibler
    information ``I_removal + I_addition`` per tour, about 2.6 times a removal's), and a move
    alarms in that many fewer tours than its slower half alone (issue 24's bound table). The
    pieces of a move whose halves both alarmed alone (``alone``) are not tested again; a piece is
    reported once, by its strongest test."""
    done = {(f.piece, f.kind) for f in alone}
    best: dict[tuple[int, ChangeKind], PieceChange] = {}
    for i, j in record.near_pairs:
        for r, a in ((int(i), int(j)), (int(j), int(i))):
            if (r, ChangeKind.REMOVED) in done and (a, ChangeKind.ADDED) in done:
                continue
            mine = rates if prior_tours is None else replace(rates, prior_tours=float(prior_tours[r]))
            found = _joint_move(record.seen[:, r], record.seen[:, a], mine, h, config)
            if found is None:
                continue
            reset, lo, hi, score, n_before, n_after = found
            for piece, kind in ((r, ChangeKind.REMOVED), (a, ChangeKind.ADDED)):
                key = (piece, kind)
                if key not in done and (key not in best or best[key].score < score):
                    best[key] = PieceChange(piece, kind, reset, lo, hi, score, n_before, n_after)
    return list(best.values())


def _joint_move(
    x_removed: npt.NDArray[np.int8], x_added: npt.NDArray[np.int8], rates: Rates, h: float, config: FreshnessConfig
) -> tuple[int, int, int, float, int, int] | None:
    """(reset, dating interval's first and last change point, peak, observations before, after),
    tour indices, of the joint CUSUM of "the place of ``x_removed`` emptied and that of
    ``x_added`` filled" when it is a change, else None; the two records as in
    :attr:`PieceRecord.seen`.

    The two places' observations by one tour are not independent: a tour whose residual pose
    error draws the line 1-3 m aside misses the old place and draws the new one in the same pass,
    as a move would. So "no change" is weighed by the pair's own joint law as its record so far
    predicts it (:func:`_joint_llr`), and a source that draws a line aside often makes that
    outcome weak evidence. The checks of a change alone hold jointly: the excursion reaches
    ``h``, both places were sensed by enough tours on both sides, the emptied place is not drawn
    after more than ghosts explain, and the state before is established by ``h``, with each
    place on its own side (the old place rather present, the new one rather absent: two lines
    that were both there are no move, however their misses fall)."""
    steps = np.flatnonzero((x_removed >= 0) | (x_added >= 0))
    sr, sa = x_removed[steps] >= 0, x_added[steps] >= 0
    dr, da = x_removed[steps] == 1, x_added[steps] == 1
    if min(int(sr.sum()), int(sa.sum())) < config.min_tours_before + config.min_tours_after:
        return None
    llr = _joint_llr(dr, da, sr, sa, rates)
    reset, peak = _cusum(llr)
    if reset < 0 or peak < h:
        return None
    pre, post = slice(0, reset + 1), slice(reset + 1, None)
    n_before = min(int(sr[pre].sum()), int(sa[pre].sum()))
    n_after = min(int(sr[post].sum()), int(sa[post].sum()))
    if n_before < config.min_tours_before or n_after < config.min_tours_after:
        return None
    p, q = rates.p, rates.q
    if _drawn_too_often(dr[post][sr[post]], q):
        return None
    hits_r, n_r = float(dr[pre][sr[pre]].sum()), int(sr[pre].sum())
    hits_a, n_a = float(da[pre][sa[pre]].sum()), int(sa[pre].sum())
    present_r = hits_r * math.log(p / q) + (n_r - hits_r) * math.log((1 - p) / (1 - q))
    absent_a = -(hits_a * math.log(p / q) + (n_a - hits_a) * math.log((1 - p) / (1 - q)))
    if present_r <= 0 or absent_a <= 0 or present_r + absent_a < h:
        return None
    # dated with the law before the change held fixed (the predictive law learns from the
    # post-change tours, which would flatten the likelihood of later change points)
    fixed = _joint_llr(dr, da, sr, sa, rates, learn_until=reset)
    lo, hi = _dating_interval(fixed, reset)
    return int(steps[reset]), int(steps[lo]), int(steps[hi + 1]), peak, n_before, n_after


def _joint_llr(
    dr: npt.NDArray[np.bool_],
    da: npt.NDArray[np.bool_],
    sr: npt.NDArray[np.bool_],
    sa: npt.NDArray[np.bool_],
    rates: Rates,
    learn_until: int | None = None,
) -> npt.NDArray[np.float64]:
    """Per tour (of those that sensed either place), the log likelihood ratio of "moved" (old
    place drawn at ``q``, new at ``p``, independently) against "no change", the pair's outcome
    law (drawn or missed at each place, four outcomes) as the tours before predict it: a
    Dirichlet posterior mean whose prior is the two places independent at ``p`` and ``q``, worth
    :data:`_PRIOR_TOURS` tours. A tour that sensed one place only weighs that place alone by the
    same rule. ``learn_until``: the posterior stops learning after that tour (for dating).
    Why predictive: as for a removal (:func:`_removal_llr`), the ratios' product is then of mean
    one under "no change" whatever the pair's own law, which keeps Lorden's bound."""
    p, q = rates.p, rates.q
    w = _PRIOR_TOURS
    n = len(dr)
    outcome = 2 * dr.astype(np.intp) + da.astype(np.intp)  # 0 neither drawn, 1 new only, 2 old only, 3 both
    prior = np.array([(1 - p) * (1 - q), (1 - p) * q, p * (1 - q), p * q])
    moved = np.array([(1 - q) * (1 - p), (1 - q) * p, q * (1 - p), q * p])
    learn = np.ones(n, dtype=bool) if learn_until is None else np.arange(n) <= learn_until
    both = sr & sa
    counts = np.zeros((n, 4))
    counts[np.flatnonzero(both & learn), outcome[both & learn]] = 1.0
    seen_before = np.vstack([np.zeros((1, 4)), np.cumsum(counts, axis=0)[:-1]])
    pred = (w * prior + seen_before) / (w + seen_before.sum(axis=1, keepdims=True))
    llr = np.where(both, np.log(moved[outcome]) - np.log(pred[np.arange(n), outcome]), 0.0)
    # one place only: its own rate as the tours before predict it (drawn at p_old and q_new)
    for sensed, drawn, mine, rate, after in ((sr & ~sa, dr, sr, p, q), (sa & ~sr, da, sa, q, p)):
        hit = (drawn & mine & learn).astype(np.float64)
        obs = (mine & learn).astype(np.float64)
        hits_before = np.concatenate([[0.0], np.cumsum(hit)[:-1]])
        obs_before = np.concatenate([[0.0], np.cumsum(obs)[:-1]])
        r_t = np.clip((w * rate + hits_before) / (w + obs_before), _RATE_BOUNDS[0], _RATE_BOUNDS[1])
        one = np.where(drawn, np.log(after / r_t), np.log((1 - after) / (1 - r_t)))
        llr = np.where(sensed, one, llr)
    return llr


@dataclass(frozen=True, slots=True)
class OffsetLaw:
    """How a tile's tours scatter the offsets of a line they drew (:func:`offset_law`):
    ``sigma_m``, the spread of the inliers (a normal's sigma, metres); ``outlier_share``, the
    share of offsets that are outliers, spread evenly over ``width_m`` (a ghost drawn beside the
    line within its piece, a tour drawn far aside)."""

    sigma_m: float
    outlier_share: float
    width_m: float


def offset_law(records: Sequence[PieceRecord], config: FreshnessConfig) -> OffsetLaw:
    """The :class:`OffsetLaw` of a tile's line pieces, pooled over the line classes (the residual
    pose error, the perception's jitter and its ghosts belong to the tour source, not a class).
    Each offset is taken from its piece's median (pieces measured by at least 4 tours). The
    spread: their median absolute deviation scaled to a normal's sigma, robust, so a moved line's
    offsets barely move it (:data:`_OFFSET_SIGMA_M` with fewer than :data:`_MIN_OFFSETS`
    offsets). The outliers: the share beyond 4 sigma (where a normal leaves 6e-5), over the share
    of ``width_m`` (``2 moved_within_m``, the most a piece spans across) that lies beyond,
    within :data:`_OUTLIER_SHARE_BOUNDS`."""
    residuals = []
    for r in records:
        for x in r.offset_m.T:
            x = x[np.isfinite(x)]
            if len(x) >= 4:
                residuals.append(x - np.median(x))
    default, floor = _OFFSET_SIGMA_M
    width = 2.0 * config.moved_within_m
    lo, hi = _OUTLIER_SHARE_BOUNDS
    if not residuals or sum(len(x) for x in residuals) < _MIN_OFFSETS:
        return OffsetLaw(default, lo, width)
    every = np.concatenate(residuals)
    sigma = max(float(np.median(np.abs(every))) * 1.4826, floor)
    beyond = float(np.mean(np.abs(every) > 4 * sigma))
    room = max(1.0 - 8 * sigma / width, 0.1)
    return OffsetLaw(sigma, min(max(beyond / room, lo), hi), width)


def shift_changes(
    offset_m: npt.NDArray[np.float64], law: OffsetLaw, h: float, config: FreshnessConfig
) -> list[PieceChange]:
    """Lines that moved across by at least ``aside_within_m`` (a move too small to leave its old
    place empty), one CUSUM per piece and side over the offsets of the tours that drew it
    (:func:`_shift_llr`): ``offset_m`` (T, P) as in :attr:`PieceRecord.offset_m`. A move of 1 m
    against offsets that scatter by 0.15 m is worth up to about ``log(1 + t(0) width / share)``
    nats per tour (about 7 at a 1 % share), where drawn-or-missed gives 1 to 2; the
    drawn-or-missed tests cannot see it at all while the old and new course lie in one piece."""
    out = []
    delta = config.aside_within_m
    for piece in range(offset_m.shape[1]):
        x = offset_m[:, piece]
        steps = np.flatnonzero(np.isfinite(x))
        if len(steps) < config.min_tours_before + config.min_tours_after or delta <= 0:
            continue
        xs = x[steps]
        best: tuple[int, float, npt.NDArray[np.float64]] | None = None
        for side in (1.0, -1.0):
            reset, peak = _cusum(_shift_llr(xs, law, side * delta))
            if reset >= 0 and peak >= h and (best is None or peak > best[1]):
                best = (reset, peak, _shift_llr(xs, law, side * delta, learn_until=reset))
        if best is None:
            continue
        reset, peak, fixed = best
        n_before, n_after = reset + 1, len(xs) - reset - 1
        if n_before < config.min_tours_before or n_after < config.min_tours_after:
            continue
        if abs(float(np.mean(xs[reset + 1 :]) - np.mean(xs[: reset + 1]))) < delta / 2:
            continue  # a wider scatter, not a shift
        lo, hi = _dating_interval(fixed, reset)
        out.append(
            PieceChange(
                piece, ChangeKind.MOVED, int(steps[reset]), int(steps[lo]), int(steps[hi + 1]), peak, n_before, n_after
            )
        )
    return out


def _shift_llr(
    x: npt.NDArray[np.float64], law: OffsetLaw, shift_m: float, learn_until: int | None = None
) -> npt.NDArray[np.float64]:
    """Per offset of one piece (time order), the log likelihood ratio of "shifted by ``shift_m``"
    against "where the offsets before predict". The inliers: the Student-t predictive of a normal
    law with unknown mean and spread (a flat prior on the mean, an inverse-gamma prior on the
    variance at ``law.sigma_m`` worth :data:`_PRIOR_TOURS` tours); mixed with the outliers, even
    over ``law.width_m`` at ``law.outlier_share``, under both hypotheses. Why predictive: as for a
    removal (:func:`_removal_llr`), the ratios' product is then of mean one under "no change"
    whatever the place's own mean and spread. Why the outliers: without them one tour drawn a
    metre aside (a ghost beside the line, a pose error) weighs about 20 nats, a change by
    itself; with them it weighs at most about ``log(1 + t(0) / (share / width))``, and a shift
    takes several tours that agree. The first offset says nothing (0). ``learn_until``: the law
    stops learning after that offset (for dating)."""
    n = len(x)
    learn = np.ones(n, dtype=bool) if learn_until is None else np.arange(n) <= learn_until
    xl = np.where(learn, x, 0.0)
    count = np.concatenate([[0.0], np.cumsum(learn)[:-1]])
    s1 = np.concatenate([[0.0], np.cumsum(xl)[:-1]])
    s2 = np.concatenate([[0.0], np.cumsum(xl * xl)[:-1]])
    known = count >= 1
    c = np.maximum(count, 1.0)
    mean = s1 / c
    squares = np.maximum(s2 - c * mean * mean, 0.0)
    dof = _PRIOR_TOURS + count - 1.0
    var = (_PRIOR_TOURS * law.sigma_m**2 + squares) / np.maximum(dof, 1.0)
    scale = np.sqrt(var * (1.0 + 1.0 / c))
    # the t's density written out (gammaln for its constant): scipy's logpdf per piece and side
    # cost more than the rest of the change test (measured)
    log_norm = gammaln((dof + 1) / 2) - gammaln(dof / 2) - 0.5 * np.log(dof * math.pi) - np.log(scale)

    def mixture(z: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        inlier = np.exp(log_norm - (dof + 1.0) / 2.0 * np.log1p(z**2 / dof))
        return (1.0 - law.outlier_share) * inlier + law.outlier_share / law.width_m

    llr = np.log(mixture((x - mean - shift_m) / scale)) - np.log(mixture((x - mean) / scale))
    return np.where(known, llr, 0.0)


def _cusum_change(
    drawn: npt.NDArray[np.bool_], rates: Rates, h: float, kind: ChangeKind, config: FreshnessConfig
) -> tuple[int, int, int, float, int, int] | None:
    """(reset, dating interval's first and last change point, peak, observations before, after) of
    the current excursion of one piece's CUSUM when it is a change, else None (observation
    indices; a change point ``k`` is "between observations ``k`` and ``k + 1``").

    A removal weighs each observation against the place's rate as its record so far predicts
    it (:func:`_removal_llr`). An addition runs two passes: the first with the class rates finds
    the change point; the second with the place's own ghost rate before it, where that is above
    the class's (a place where the source draws ghosts again and again, such as a shifted copy
    of a real line, makes each hit weaker evidence; below the class's, the class rate stands, so
    a place never seen drawn is not more sensitive than the budget assumed)."""
    if kind is ChangeKind.REMOVED:
        llr, p_before = _removal_llr(drawn, rates)
        reset, peak = _cusum(llr)
        p, q = (float(p_before[reset + 1]) if 0 <= reset < len(drawn) - 1 else rates.p), rates.q
    else:
        p_class, q_class = rates.p, rates.q
        p, q = p_class, q_class
        for _ in range(2):
            llr = np.where(drawn, math.log(p / q), math.log((1 - p) / (1 - q)))
            reset, peak = _cusum(llr)
            if reset < 0:
                break
            before = drawn[: reset + 1]
            q_own = (float(before.sum()) + _PRIOR_TOURS * q_class) / (len(before) + _PRIOR_TOURS)
            q = min(max(q_own, q_class), p_class / 2)
    if reset < 0:
        return None  # the excursion runs from the first observation: no state before it
    if peak < h:
        return None
    n_before, n_after = reset + 1, len(drawn) - reset - 1
    if n_before < config.min_tours_before or n_after < config.min_tours_after:
        return None
    if kind is ChangeKind.REMOVED and _drawn_too_often(drawn[reset + 1 :], q):
        return None
    # the state before must itself be established by h against the opposite state
    hits = float(drawn[: reset + 1].sum())
    present_llr = hits * math.log(p / q) + (n_before - hits) * math.log((1 - p) / (1 - q))
    if (present_llr if kind is ChangeKind.REMOVED else -present_llr) < h:
        return None
    if kind is ChangeKind.REMOVED:
        # dated with the place's rate before the change held fixed: the predictive rate after it
        # learns from the misses, which would flatten the likelihood of later change points
        llr = np.where(drawn, math.log(q / p), math.log((1 - q) / (1 - p)))
    lo, hi = _dating_interval(llr, reset)
    return reset, lo, hi, peak, n_before, n_after


def _cusum(llr: npt.NDArray[np.float64]) -> tuple[int, float]:
    """Page's CUSUM over ``llr``: (the index of its last reset, -1 if none; the current
    excursion's peak, nats)."""
    s, reset, peak = 0.0, -1, 0.0
    for t, step in enumerate(llr):
        s = max(0.0, s + float(step))
        if s == 0.0:
            reset, peak = t, 0.0
        peak = max(peak, s)
    return reset, peak


def _removal_llr(drawn: npt.NDArray[np.bool_], rates: Rates) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per observation of a piece, the log likelihood ratio of "removed" (drawn at ``q``) against
    "still there", and the place's hit rate that "still there" predicts from every observation
    before it: ``p_t = (w p + hits so far) / (w + tours so far)``, its Beta posterior mean with
    the class's prior (``w`` = :attr:`Rates.prior_tours`).

    Why predictive: under "no change" the place's own rate is unknown and its record is the
    evidence about it. A rate fitted on the tours before the CUSUM's reset is biased up (the
    reset follows a hit), so a chance run of hits made the next misses look like strong evidence
    of a removal; the predictive rate is the place's true conditional law under "no change", so
    the product of the ratios from any start is a martingale of mean 1 and Lorden's bound (a false
    alarm at most once per ``e^h`` observations) holds whatever the place's rate. ``w`` from the
    data (:func:`place_prior_tours`) says how much a place's record may move its rate: an
    occluded place (drawn rarely) makes each miss weak evidence. Where ``w`` is large (places
    alike), the law is a mixture with places of their own rate at :attr:`Rates.own_share`
    (:func:`own_rate_share`), and the predictive is the mixture's: a place whose record departs
    from the class's rate is weighed by its own."""
    hits_before = np.concatenate([[0.0], np.cumsum(drawn, dtype=np.float64)[:-1]])
    tours_before = np.arange(len(drawn), dtype=np.float64)
    w = rates.prior_tours
    p_t = (w * rates.p + hits_before) / (w + tours_before)
    if rates.own_share > 0:
        # the mixture's predictive: each component's, weighed by its posterior after the record so far
        w_own = _OWN_RATE_PRIOR_TOURS
        log_odds = _beta_binomial_ll(hits_before, tours_before, rates.p, w_own) - _beta_binomial_ll(
            hits_before, tours_before, rates.p, w
        )
        own = 1.0 / (1.0 + np.exp(-np.clip(log_odds + math.log(rates.own_share / (1 - rates.own_share)), -50, 50)))
        p_t = (1 - own) * p_t + own * (w_own * rates.p + hits_before) / (w_own + tours_before)
    p_t = np.clip(p_t, 2 * rates.q, _RATE_BOUNDS[1])
    llr = np.where(drawn, np.log(rates.q / p_t), np.log((1 - rates.q) / (1 - p_t)))
    return llr, p_t


def _drawn_too_often(after: npt.NDArray[np.bool_], q: float) -> bool:
    """A removal's tours after the change drew the piece more often than ghosts explain: the
    chance of at least that many hits at the ghost rate ``q`` is below :data:`_STILL_DRAWN`. The
    CUSUM weighs two laws only, present at ``p`` and absent at ``q``; an element whose rate
    merely fell (a run of tours from a lane that sees it badly) drifts towards "absent" when its
    new rate is nearer ``q`` than ``p``, although it is still there."""
    # P(X >= drawn) for X ~ Binomial(len(after), q); scipy.special's, not scipy.stats' (a second to import)
    return bool(bdtrc(int(after.sum()) - 1, len(after), q) < _STILL_DRAWN)


def _dating_interval(llr: npt.NDArray[np.float64], reset: int) -> tuple[int, int]:
    """The change points ``k`` around ``reset`` whose log likelihood (of "the law switched after
    observation ``k``", ``sum(llr[k + 1:])``) is within ``ln(1 / _DATING_MISS)`` of the reset's: the
    true change point lies outside with probability at most :data:`_DATING_MISS`. A few tours that
    missed an element by chance just before it went look like post-change ones; the interval
    holds them. The last change point keeps one observation after it."""
    after = np.concatenate([np.cumsum(llr[::-1])[::-1], [0.0]])  # after[k + 1] = sum(llr[k + 1:])
    best = after[reset + 1]
    slack = math.log(1.0 / _DATING_MISS)
    lo = reset
    while lo > 0 and best - after[lo] <= slack:
        lo -= 1
    hi = reset
    while hi + 2 < len(after) - 1 and best - after[hi + 2] <= slack:
        hi += 1
    return lo, hi


def _dilated(rasters: npt.NDArray[np.uint8], radius_px: int) -> npt.NDArray[np.bool_]:
    """(T, C, H, W) {0, 1} -> bool, each image dilated by a square of half-size ``radius_px``.
    OpenCV per image: 5x faster than ``scipy.ndimage.maximum_filter`` over the stack (measured,
    30 tours: 10 ms against 50 ms), and the change test runs on every fused tile."""
    if radius_px == 0:
        return rasters > 0
    kernel = np.ones((2 * radius_px + 1,) * 2, np.uint8)
    t, c, h, w = rasters.shape
    images = rasters.reshape(t * c, h, w)
    return np.stack([cv2.dilate(img, kernel) for img in images]).reshape(t, c, h, w) > 0


def _eroded(masks: npt.NDArray[np.uint8], radius_px: int) -> npt.NDArray[np.bool_]:
    """(T, H, W) {0, 1} -> bool, each mask eroded by a square of half-size ``radius_px`` (outside
    the raster counts as sensed, ``BORDER_REPLICATE``: a footprint does not end at the tile's edge)."""
    kernel = np.ones((2 * radius_px + 1,) * 2, np.uint8)
    return np.stack([cv2.erode(m, kernel, borderType=cv2.BORDER_REPLICATE) for m in masks]) > 0


def _areas(found: Sequence[PieceChange], labels: npt.NDArray[np.int32], min_px: int) -> list[_Area]:
    """Changed pieces of one kind that touch (8-neighbourhood), as one area each, dated by its
    strongest piece; areas under ``min_px`` pixels are dropped."""
    out: list[_Area] = []
    for kind in (ChangeKind.REMOVED, ChangeKind.ADDED, ChangeKind.MOVED):
        mine = [f for f in found if f.kind is kind]
        if not mine:
            continue
        by_piece = {f.piece + 1: f for f in mine}
        mask = np.isin(labels, list(by_piece)).astype(np.uint8)
        n, groups = cv2.connectedComponents(mask, connectivity=8)
        for g in range(1, n):
            area = groups == g
            if int(area.sum()) < min_px:
                continue
            members = [by_piece[int(i)] for i in np.unique(labels[area])]
            # the group's change point: its strongest piece's (pieces of one element agree)
            lead = max(members, key=lambda f: f.score)
            rows, cols = np.nonzero(area)
            out.append(
                _Area(
                    kind,
                    area,
                    (float(cols.mean()), float(rows.mean())),
                    lead.score,
                    lead.n_before,
                    lead.n_after,
                    lead.reset,
                    lead.last_before,
                    lead.first_after,
                )
            )
    return out


def _pair_moves(areas: list[_Area], within_px: float) -> list[_Area]:
    """Removed and added areas of one class within ``within_px`` of each other, nearest first,
    as one ``moved`` area each; the rest as they are."""
    removed = [a for a in areas if a.kind is ChangeKind.REMOVED]
    added = [a for a in areas if a.kind is ChangeKind.ADDED]
    if not removed or not added:
        return areas
    pts = [np.argwhere(a.mask) for a in removed], [np.argwhere(a.mask) for a in added]
    geoms_r = [shapely.multipoints(p) for p in pts[0]]
    geoms_a = [shapely.multipoints(p) for p in pts[1]]
    dist = np.array([[shapely.distance(r, a) for a in geoms_a] for r in geoms_r])
    used_r: set[int] = set()
    used_a: set[int] = set()
    out: list[_Area] = []
    for flat in np.argsort(dist, axis=None):
        i, j = np.unravel_index(flat, dist.shape)
        if dist[i, j] > within_px:
            break
        if i in used_r or j in used_a:
            continue
        used_r.add(int(i))
        used_a.add(int(j))
        r, a = removed[i], added[j]
        mask = r.mask | a.mask
        rows, cols = np.nonzero(mask)
        lead = r if r.evidence >= a.evidence else a
        out.append(
            _Area(
                ChangeKind.MOVED,
                mask,
                (float(cols.mean()), float(rows.mean())),
                max(r.evidence, a.evidence),
                lead.n_before,
                lead.n_after,
                lead.reset,
                min(r.last_before, a.last_before),
                max(r.first_after, a.first_after),
            )
        )
    out += [a for i, a in enumerate(removed) if i not in used_r]
    out += [a for j, a in enumerate(added) if j not in used_a]
    return out


def _in_tile_proper(centre_px: tuple[float, float], grid: TileGrid) -> bool:
    lo, hi = grid.halo_px, grid.halo_px + grid.tile_size_px
    return lo <= centre_px[0] < hi and lo <= centre_px[1] < hi


def _outline_xy_m(mask: npt.NDArray[np.bool_], grid: TileGrid, key: TileKey) -> FloatArray:
    """A ring around the area (its pixels' convex hull, pixel edges included), CRS metres."""
    rows, cols = np.nonzero(mask)
    corners = np.concatenate(
        [np.column_stack([cols + dx, rows + dy]) for dx in (0.0, 1.0) for dy in (0.0, 1.0)]
    ).astype(np.float32)
    hull = cv2.convexHull(corners).reshape(-1, 2).astype(np.float64)
    return grid.xy_m_from_px(key, hull)

"""Where the length of noise-free tours is lost between the tours and the release
(``gnmap bench length-loss``, issue 25).

Noise-free tours (:meth:`SimulatorConfig.noiseless`: exact poses, every element seen, no ghosts)
of one map are followed through the stages of the shipped path. The ground truth is sampled every
:data:`STEP_M` along each element (a crossing along its outline, as the metric scores it); a
sample counts where some tour's footprint covered it ("sensed"), and is *kept* by a stage where
that stage has something of the sample's class within :data:`TOL_M` (the metric's 0.5 m):

* ``rasters``: a pixel of the class in some tour's raster (:func:`observe_tile`);
* ``fused pixels``: the method's class mask (its probabilities through the vectorizer's
  hysteresis, :func:`masks_from_probs`);
* ``vectorized tiles``: the tile's vectorised elements (:func:`vectorize_tile`, clipped to the
  tile, as the metric's tile-clipped maps were);
* ``release``: the release the service publishes (:func:`build_full_release`: stitched, ids,
  confidence, fragments suppressed), both layers, and its map layer alone.

The samples lost in the release are then attributed, first match wins, to the causes the issue
names: near a line's end (within :data:`END_M` of it), near an element of another class (within
:data:`ASIDE_M`), in a short element (shorter than :data:`SHORT_M`), else "elsewhere". A picture
shows them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import shapely
from scipy import ndimage
from scipy.spatial import cKDTree

from bench.quality import Scenario, simulate_world_tours
from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import CATEGORIES, Category, MapElement, element_polyline
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.fusion.registry import cached_method
from pipeline.raster.observations import FOOTPRINT_CHANNEL, observe_tile
from pipeline.release.builder import TILE_BATCH, build_full_release, tile_inputs
from pipeline.release.publish import FeatureRow
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.road_map import RoadMap
from pipeline.vectorize.masks import masks_from_probs
from pipeline.vectorize.tile import vectorize_tile

#: Spacing of the ground-truth samples, metres (each stands for this much length).
STEP_M = 0.2
#: A stage keeps a sample with something of its class this near (the metric's tolerance).
TOL_M = 0.5
#: Causes of a loss: within END_M of a line's end; within ASIDE_M of another class's element;
#: in an element shorter than SHORT_M.
END_M = 10.0
ASIDE_M = 1.5
SHORT_M = 10.0
#: An element enters the per-element figure when its tours sensed at least this much of it.
MIN_ELEMENT_SENSED_M = 1.0

STAGES: tuple[str, ...] = ("rasters", "fused pixels", "vectorized tiles", "release, both layers", "release map")
CAUSES: tuple[str, ...] = ("near a line end", "near another class", "short element", "elsewhere")

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class ClassLoss:
    """One class: the sensed ground-truth length, what each stage keeps of it, and the causes of
    what the release's map layer lost (metres)."""

    category: str
    sensed_m: float
    kept_m: dict[str, float]
    lost_by_cause_m: dict[str, float]
    #: the smallest share of its sensed length that the map layer keeps of one element (elements
    #: sensed over at least :data:`MIN_ELEMENT_SENSED_M`; NaN when there is none): the issue's
    #: ">= 99 % of each element's length" reads this, which a class total can hide.
    worst_element_kept: float = float("nan")

    def kept_share(self, stage: str) -> float:
        return self.kept_m[stage] / self.sensed_m if self.sensed_m else float("nan")


@dataclass(frozen=True, slots=True)
class LengthLossReport:
    map: str
    method: str
    tours: int
    tiles: int
    classes: list[ClassLoss] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return asdict(self)

    def markdown(self) -> str:
        head = (
            "| class | sensed (m) | "
            + " | ".join(STAGES)
            + " | worst element, map |\n|---|---:|"
            + "---:|" * (len(STAGES) + 1)
            + "\n"
        )
        rows = "".join(
            f"| {c.category} | {c.sensed_m:,.0f} | "
            + " | ".join(f"{100 * c.kept_share(s):.1f} %" for s in STAGES)
            + f" | {100 * c.worst_element_kept:.1f} % |\n"
            for c in self.classes
        )
        causes = (
            "| class | lost in the map (m) | " + " | ".join(CAUSES) + " |\n|---|---:|" + "---:|" * len(CAUSES) + "\n"
        )
        causes += "".join(
            f"| {c.category} | {c.sensed_m - c.kept_m['release map']:,.0f} | "
            + " | ".join(f"{c.lost_by_cause_m[k]:,.0f}" for k in CAUSES)
            + " |\n"
            for c in self.classes
        )
        return head + rows + "\n" + causes


@dataclass(slots=True)
class _Samples:
    """The ground truth's samples of one class: positions, the element each belongs to, and the
    causes a loss there would be put down to."""

    xy_m: FloatArray
    near_end: BoolArray
    short: BoolArray
    element: npt.NDArray[np.intp]
    aside: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))


def _sample(elements: Sequence[MapElement]) -> dict[Category, _Samples]:
    out: dict[Category, _Samples] = {}
    for category in CATEGORIES:
        xy, end, short, index = [], [], [], []
        for i, e in enumerate(e for e in elements if e.category == category):
            line = shapely.LineString(element_polyline(e))
            length = line.length
            if length <= 0:
                continue
            at = np.arange(STEP_M / 2, length, STEP_M)
            points = shapely.get_coordinates(shapely.line_interpolate_point(line, at))
            xy.append(points)
            # a crossing's outline has no ends; a line's are its first and last metres
            end.append(np.zeros(len(at), bool) if category.is_polygon else np.minimum(at, length - at) < END_M)
            short.append(np.full(len(at), length < SHORT_M and not category.is_polygon))
            index.append(np.full(len(at), i, dtype=np.intp))
        if xy:
            out[category] = _Samples(*(np.concatenate(a) for a in (xy, end, short, index)))
    for category, s in out.items():  # near an element of another class
        others = [o.xy_m for c, o in out.items() if c != category]
        if others:
            distance, _ = cKDTree(np.concatenate(others)).query(s.xy_m, distance_upper_bound=ASIDE_M)
            s.aside = np.isfinite(distance)
        else:
            s.aside = np.zeros(len(s.xy_m), dtype=bool)
    return out


def _disk(radius_px: float) -> BoolArray:
    r = int(np.ceil(radius_px))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return (xx * xx + yy * yy) <= radius_px * radius_px


def _pixels_at(grid: TileGrid, key: TileKey, xy_m: FloatArray) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """(rows, cols) of the halo raster's pixels holding ``xy_m`` (inside the tile proper)."""
    px = np.floor(grid.px_from_xy_m(key, xy_m)).astype(np.intp)
    top = grid.raster_size_px - 1
    return np.clip(px[:, 1], 0, top), np.clip(px[:, 0], 0, top)


def _near_points(points_xy_m: Sequence[FloatArray], samples: FloatArray) -> BoolArray:
    if not points_xy_m or not len(samples):
        return np.zeros(len(samples), dtype=bool)
    distance, _ = cKDTree(np.concatenate(points_xy_m)).query(samples, distance_upper_bound=TOL_M)
    return np.isfinite(distance)


def _element_points(elements: Sequence[MapElement], category: Category) -> list[FloatArray]:
    """Points every STEP_M / 2 along the elements of a class (a crossing: its outline)."""
    out = []
    for e in elements:
        if e.category != category:
            continue
        line = shapely.LineString(element_polyline(e))
        at = np.arange(0.0, line.length + STEP_M / 2, STEP_M / 2)
        out.append(shapely.get_coordinates(shapely.line_interpolate_point(line, at)))
    return out


def run_length_loss(
    name: str,
    road_map: RoadMap,
    *,
    method_spec: str = "gnmap",
    tours_per_tile: float = 5.0,
    n_tours: int | None = None,
    route_length_m: tuple[float, float] | None = None,
    seed: int = 2026,
    picture: Path | None = None,
) -> LengthLossReport:
    """Follow noise-free tours of ``road_map`` through each stage. ``route_length_m``: the tours'
    length range (default the simulator's); short tours end their coverage inside the map, where
    lines' ends are then sensed."""
    simulator = SimulatorConfig.noiseless(**({"route_length_m": route_length_m} if route_length_m else {}))
    scenario = Scenario(name, road_map, tours_per_tile, seed, simulator)
    world, _ = simulate_world_tours(scenario, n_tours)
    grid = TileGrid(road_map.crs)
    inputs = tile_inputs(world, grid)
    choice = cached_method(method_spec)
    method = choice.method
    samples = _sample(road_map.elements.elements)
    sensed = {c: np.zeros(len(s.xy_m), bool) for c, s in samples.items()}
    kept = {stage: {c: np.zeros(len(s.xy_m), bool) for c, s in samples.items()} for stage in STAGES}
    # each sample's tile (ix, iy), as TileGrid.key_at computes it, for all samples at once
    tiles_of = {c: np.floor(s.xy_m / grid.tile_size_m).astype(np.int64) for c, s in samples.items()}
    reach = _disk(TOL_M / grid.resolution_m)
    vectorized: list[MapElement] = []
    keys = sorted(inputs)
    for start in range(0, len(keys), TILE_BATCH):
        batch = [observe_tile(inputs[k], k, grid) for k in keys[start : start + TILE_BATCH]]
        live = [o for o in batch if o.n_tours > 0]
        probs = method.fuse_batch(live, grid) if live else []
        for obs, p in zip(live, probs, strict=True):
            footprint = obs.rasters[:, FOOTPRINT_CHANNEL].any(axis=0)
            masks = masks_from_probs(p)
            drawn = obs.rasters[:, : len(CATEGORIES)].any(axis=0)
            vectorized += vectorize_tile(
                p, grid, obs.key, clip_to_tile=True, exclusive_classes=method.exclusive_classes
            )
            for c, s in samples.items():
                here = np.flatnonzero((tiles_of[c] == (obs.key.ix, obs.key.iy)).all(axis=1))
                if not len(here):
                    continue
                rows, cols = _pixels_at(grid, obs.key, s.xy_m[here])
                ch = CATEGORIES.index(c)
                sensed[c][here] |= footprint[rows, cols]
                kept["rasters"][c][here] |= ndimage.binary_dilation(drawn[ch], reach)[rows, cols]
                kept["fused pixels"][c][here] |= ndimage.binary_dilation(masks[ch], reach)[rows, cols]
    release = build_full_release(inputs, grid, method, freshness=FreshnessConfig())
    both = [r.element() for r in release.features]
    in_map = release.map().elements
    for c, s in samples.items():
        kept["vectorized tiles"][c] = _near_points(_element_points(vectorized, c), s.xy_m)
        kept["release, both layers"][c] = _near_points(_element_points(both, c), s.xy_m)
        kept["release map"][c] = _near_points(_element_points(in_map, c), s.xy_m)
    classes = []
    for c, s in samples.items():
        lost = sensed[c] & ~kept["release map"][c]
        causes: dict[str, float] = {}
        left = lost.copy()
        for cause, mask in zip(CAUSES, (s.near_end, s.aside, s.short, np.ones_like(lost)), strict=True):
            causes[cause] = float((left & mask).sum() * STEP_M)
            left &= ~mask
        classes.append(
            ClassLoss(
                c.value,
                float(sensed[c].sum() * STEP_M),
                {stage: float((kept[stage][c] & sensed[c]).sum() * STEP_M) for stage in STAGES},
                causes,
                _worst_element_kept(s.element, sensed[c], kept["release map"][c]),
            )
        )
    if picture is not None:
        _draw(picture, road_map.elements.elements, samples, sensed, kept, name)
        lost_xy = np.concatenate([s.xy_m[sensed[c] & ~kept["release map"][c]] for c, s in samples.items()])
        if len(lost_xy):
            worst = picture.with_name(f"{picture.stem}_worst{picture.suffix}")
            _draw_worst(worst, road_map.elements.elements, release.features, lost_xy, name)
    n_tiles = sum(1 for k in keys if inputs[k])
    label = method_spec + (f" (model {choice.model['sha256'][:12]})" if choice.model else "")
    return LengthLossReport(name, label, len(world), n_tiles, classes)


def _worst_element_kept(element: npt.NDArray[np.intp], sensed: BoolArray, kept: BoolArray) -> float:
    """The smallest kept share of the sensed samples of one element, over the elements sensed
    over at least :data:`MIN_ELEMENT_SENSED_M`."""
    if not len(element):
        return float("nan")
    n = int(element.max()) + 1
    sensed_n = np.bincount(element, weights=sensed, minlength=n)
    kept_n = np.bincount(element, weights=sensed & kept, minlength=n)
    enough = sensed_n * STEP_M >= MIN_ELEMENT_SENSED_M
    return float((kept_n[enough] / sensed_n[enough]).min()) if enough.any() else float("nan")


def _draw(
    path: Path,
    ground_truth: Sequence[MapElement],
    samples: dict[Category, _Samples],
    sensed: dict[Category, BoolArray],
    kept: dict[str, dict[Category, BoolArray]],
    title: str,
) -> None:
    """The ground truth in grey; each sensed sample the map lost, coloured by the first stage
    that lost it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(STAGES, ("black", "tab:red", "tab:orange", "tab:purple", "tab:blue"), strict=True))
    fig, ax = plt.subplots(figsize=(10, 10), dpi=90)
    for e in ground_truth:
        xy = element_polyline(e)
        ax.plot(xy[:, 0], xy[:, 1], color="0.8", linewidth=0.6)
    for stage in STAGES:
        before = STAGES[: STAGES.index(stage)]
        pts = []
        for c, s in samples.items():
            first = sensed[c] & ~kept[stage][c]
            for b in before:
                first &= kept[b][c]
            pts.append(s.xy_m[first])
        xy = np.concatenate(pts) if pts else np.zeros((0, 2))
        ax.scatter(
            xy[:, 0], xy[:, 1], s=1.5, color=colours[stage], label=f"first lost: {stage} ({len(xy) * STEP_M:.0f} m)"
        )
    ax.set_aspect("equal")
    ax.set_title(f"ground truth lost from noise-free tours, {title}")
    ax.legend(loc="upper right", markerscale=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


#: Edge of the close-up of the place that lost most, metres.
CLOSE_UP_M = 24.0
_CLASS_COLOURS = {"ped_crossing": "tab:green", "divider": "tab:orange", "boundary": "black"}


def _draw_worst(
    path: Path, ground_truth: Sequence[MapElement], features: Sequence[FeatureRow], lost_xy: FloatArray, title: str
) -> None:
    """A close-up of the :data:`CLOSE_UP_M` square that lost most: the ground truth thick and
    faint, the release's features thin (dashed: provisional), the lost samples in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = np.floor(lost_xy / (CLOSE_UP_M / 2)).astype(np.int64)  # half-overlapping windows
    values, counts = np.unique(cells, axis=0, return_counts=True)
    x0, y0 = (values[np.argmax(counts)] - 0.5) * (CLOSE_UP_M / 2)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=90)
    for e in ground_truth:
        xy = element_polyline(e)
        ax.plot(xy[:, 0], xy[:, 1], color=_CLASS_COLOURS[e.category.value], linewidth=5, alpha=0.25)
    for row in features:
        e = row.element()
        xy = element_polyline(e)
        style = "--" if row.provisional else "-"
        ax.plot(xy[:, 0], xy[:, 1], style, color=_CLASS_COLOURS[e.category.value], linewidth=1.2)
    ax.scatter(lost_xy[:, 0], lost_xy[:, 1], s=4, color="tab:red", zorder=3, label="lost by the map layer")
    ax.set_xlim(x0, x0 + CLOSE_UP_M)
    ax.set_ylim(y0, y0 + CLOSE_UP_M)
    ax.set_aspect("equal")
    ax.set_title(f"{title}: ground truth (thick), release (thin; dashed provisional)")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_length_loss(reports: Sequence[LengthLossReport], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "length_loss.json").write_text(json.dumps([r.as_dict() for r in reports], indent=2) + "\n")
    text = "# Where noise-free tours lose length (`gnmap bench length-loss`)\n\n"
    text += (
        "Ground truth sampled every 0.2 m, scored where some tour's footprint covered it; a stage keeps"
        " a sample with something of its class within 0.5 m. Losses of the map layer by cause (first"
        f" match): within {END_M:.0f} m of a line's end, within {ASIDE_M} m of another class's element,"
        f' in an element shorter than {SHORT_M:.0f} m. "worst element": the smallest share of one element\'s'
        f" sensed length that the map layer keeps (elements sensed over {MIN_ELEMENT_SENSED_M:.0f} m or more).\n\n"
    )
    for r in reports:
        text += f"## {r.map} ({r.tours} tours, {r.tiles} tiles, {r.method})\n\n" + r.markdown() + "\n"
    (out / "length_loss.md").write_text(text)

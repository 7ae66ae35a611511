"""The paper's GMM baseline: a Gaussian mixture over the tours' element points, per category.

Per tile and category, the tours' points (line vertices densified, or a lattice inside crossing
outlines; CRS metres, within the tile's halo raster) are fitted with a full-covariance
:class:`sklearn.mixture.GaussianMixture`. A component is one short piece of a line (or a blob of a
crossing); it is kept when enough of the tours that observed it contributed to it, and the kept
components are drawn back on the tile's halo pixel grid (:mod:`pipeline.core.tiles`) the way
:func:`pipeline.raster.draw.rasterize_tile` draws tour elements, so the shared vectorizer sees the
same kind of raster as from any other method.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import shapely
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from pipeline.core.elements import CATEGORIES, Category, FloatArray, MapElement
from pipeline.core.geometry import densify
from pipeline.core.tiles import TileGrid
from pipeline.fusion.confidence import ConfidenceModel
from pipeline.fusion.vote import Float32Array, background_probs, calibrate_fraction, probs_from_categories
from pipeline.raster.draw import draw_polylines
from pipeline.raster.observations import FOOTPRINT_CHANNEL, TileObservations

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class GMMFusion:
    """Gaussian-mixture fusion of the tours' vector elements (the paper's 'GMM' row).

    Attributes:
        min_fraction: keep a component when its support (the tours contributing points to it, each
            counted up to once against the median contribution, so a tour's repeated frames count
            once) is at least this fraction of the tours that observed it (footprint at the
            component's mean, or contributing). In (0, 1].
        point_spacing_m: line points are densified to half this and thinned to one per
            ``point_spacing_m`` cell per tour (removes a tour's duplicate frames).
        crossing_spacing_m: lattice step of the points sampled inside crossing outlines.
        metres_per_component: about one component per this much line per tour (crossings: per
            this squared of area per tour).
        max_components: cap on components per category (bounds the fit time).
        max_points: cap on points per fit (a seeded subsample; support uses all points).
        max_iter: EM iterations (at most).
        tol: EM stops when the mean log-likelihood per point improves by less than this.
        min_sigma_m: added in quadrature to every component's spread (sklearn ``reg_covar``).
            Without it, long EM runs split a line into one thin component per tour (tours'
            copies sit a pose error apart), each then supported by a single tour.
        length_sigmas: a line component is drawn as a segment of +/- this many sigmas along its
            major axis (sqrt(3) spans a uniform piece; a little less keeps line ends from
            overshooting, and the drawn round caps still bridge to the next component).
        width_sigmas: half-width of a drawn line component in sigmas of its minor axis, at least
            ``line_width_px``.
        crossing_sigmas: Mahalanobis radius of a drawn crossing component (sqrt(3) = 1.73 is the
            edge of a uniform rectangle along its axes).
        line_width_px: drawing width, as :func:`pipeline.raster.draw.rasterize_tile` (default 3).
        random_state: seeds the subsample and the mixture's initialisation.
    """

    min_fraction: float = 0.5
    point_spacing_m: float = 0.25
    crossing_spacing_m: float = 0.4
    metres_per_component: float = 2.5
    max_components: int = 48
    max_points: int = 3000
    max_iter: int = 60
    tol: float = 1e-3
    min_sigma_m: float = 0.2
    length_sigmas: float = 1.5
    width_sigmas: float = 1.5
    crossing_sigmas: float = 1.9
    line_width_px: int = 3
    random_state: int = 0
    name: str = field(default="gmm", init=False)
    exclusive_classes: bool = field(default=False, init=False)
    #: calibration of the element scores (:mod:`pipeline.fusion.confidence`); None: raw scores
    confidence: ConfidenceModel | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.min_fraction <= 1.0:
            raise ValueError("min_fraction must be in (0, 1]")
        positive = (self.point_spacing_m, self.crossing_spacing_m, self.metres_per_component)
        if min(positive) <= 0 or self.max_components < 1 or self.max_points < 10 or self.max_iter < 1:
            raise ValueError("spacings and caps must be positive")

    def fuse(self, tile: TileObservations, grid: TileGrid) -> Float32Array:
        """(4, H, W) float32 probabilities over (background, *CATEGORIES*), summing to 1."""
        if tile.n_tours == 0:
            return background_probs(tile, grid)
        h, w = tile.rasters.shape[-2:]
        # Process tours in id order: the seeded subsample then does not depend on the input order.
        order = sorted(range(tile.n_tours), key=lambda t: tile.tour_ids[t])
        footprints = tile.rasters[order, FOOTPRINT_CHANNEL] > 0  # (T, H, W)
        bounds = grid.bounds_xy_m(tile.key, with_halo=True)
        category = np.zeros((len(CATEGORIES), h, w), dtype=np.float32)
        for ch, cat in enumerate(CATEGORIES):
            pts, tour = self._points(cat, [tile.elements[t] for t in order], bounds)
            if len(pts) >= 3:
                category[ch] = self._fuse_points(cat, pts, tour, footprints, grid, tile)
        return probs_from_categories(category)

    def fuse_batch(self, tiles: Sequence[TileObservations], grid: TileGrid) -> list[Float32Array]:
        """:meth:`fuse` per tile: each tile's mixtures are fitted on their own."""
        return [self.fuse(tile, grid) for tile in tiles]

    # ----------------------------------------------------------------------------------------

    def _points(
        self, cat: Category, elements: list[list[MapElement]], bounds: tuple[float, float, float, float]
    ) -> tuple[FloatArray, IntArray]:
        """(N, 2) CRS points of one category and (N,) their tour index, one per cell per tour."""
        step = self.crossing_spacing_m if cat.is_polygon else self.point_spacing_m
        all_pts: list[FloatArray] = []
        all_tour: list[IntArray] = []
        for t, els in enumerate(elements):
            if cat.is_polygon:
                parts = [_lattice_inside(e.xy_m, step) for e in els if e.category is cat and len(e.xy_m) >= 3]
            else:
                parts = [densify(e.xy_m, step / 2) for e in els if e.category is cat and len(e.xy_m) >= 2]
            if not parts:
                continue
            pts = np.concatenate(parts)
            x0, y0, x1, y1 = bounds
            pts = pts[(pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)]
            if len(pts) == 0:
                continue
            _, first = np.unique(np.floor(pts / step + 0.5).astype(np.int64), axis=0, return_index=True)
            pts = pts[np.sort(first)]
            all_pts.append(pts)
            all_tour.append(np.full(len(pts), t, dtype=np.int64))
        if not all_pts:
            return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        return np.concatenate(all_pts), np.concatenate(all_tour)

    def _fuse_points(
        self,
        cat: Category,
        pts: FloatArray,
        tour: IntArray,
        footprints: npt.NDArray[np.bool_],
        grid: TileGrid,
        tile: TileObservations,
    ) -> Float32Array:
        """(H, W) probability of one category from its (N, 2) CRS points."""
        n_tours = footprints.shape[0]
        step = self.crossing_spacing_m if cat.is_polygon else self.point_spacing_m
        contributing = max(1, len(np.unique(tour)))
        if cat.is_polygon:
            per_tour = len(pts) * step * step / contributing
            k = math.ceil(per_tour / self.metres_per_component**2)
        else:
            per_tour = len(pts) * step / contributing
            k = math.ceil(per_tour / self.metres_per_component)
        rng = np.random.default_rng(self.random_state)
        fit_pts = pts if len(pts) <= self.max_points else pts[np.sort(rng.choice(len(pts), self.max_points, False))]
        k = int(np.clip(k, 1, min(self.max_components, len(fit_pts) // 3)))
        if k < 1:
            return np.zeros(footprints.shape[1:], dtype=np.float32)
        mixture = GaussianMixture(
            n_components=k,
            covariance_type="full",
            reg_covar=self.min_sigma_m**2,
            max_iter=self.max_iter,
            init_params="k-means++",
            tol=self.tol,
            random_state=self.random_state,
        )
        # Tiny 2-D problems: BLAS/OpenMP threads only oversubscribe the batch workers' cores.
        with warnings.catch_warnings(), threadpool_limits(limits=1):
            warnings.simplefilter("ignore", ConvergenceWarning)
            mixture.fit(fit_pts)
            label = mixture.predict(pts)
        means: FloatArray = mixture.means_
        eigval, eigvec = np.linalg.eigh(mixture.covariances_)  # ascending: [:, 0] minor, [:, 1] major
        eigval = np.maximum(eigval, 0.0)

        # Support: each contributing tour counts up to once, against the median contribution, so
        # a tour's repeated frames (near-duplicate points) never make it count as several tours.
        counts = np.bincount(tour * k + label, minlength=n_tours * k).reshape(n_tours, k).astype(np.float64)
        masked = np.where(counts > 0, counts, np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: empty components
            typical = np.nan_to_num(np.nanmedian(masked, axis=0), nan=1.0)
        support = np.minimum(1.0, counts / np.maximum(typical, 1.0)[None]).sum(axis=0)
        mean_px = grid.px_from_xy_m(tile.key, means)
        h, w = footprints.shape[1:]
        col = np.clip(np.floor(mean_px[:, 0]).astype(np.int64), 0, w - 1)
        row = np.clip(np.floor(mean_px[:, 1]).astype(np.int64), 0, h - 1)
        observers = (footprints[:, row, col] | (counts > 0)).sum(axis=0)
        prob = calibrate_fraction(support / np.maximum(observers, 1), self.min_fraction)

        canvas = np.zeros((h, w), dtype=np.uint8)
        for i in np.argsort(prob, kind="stable"):  # ascending: later (higher) overwrite = max
            value = round(255 * float(prob[i]))
            if value == 0:
                continue
            if cat.is_polygon:
                theta = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
                axes = eigvec[i] * np.sqrt(eigval[i])[None]  # columns scaled by sigma
                ring = means[i] + self.crossing_sigmas * (np.column_stack([np.cos(theta), np.sin(theta)]) @ axes.T)
                outline = grid.px_from_xy_m(tile.key, np.concatenate([ring, ring[:1]]))
                draw_polylines(canvas, [outline], self.line_width_px, closed=True, filled=True, value=value)
            else:
                half = self.length_sigmas * math.sqrt(eigval[i, 1]) * eigvec[i][:, 1]
                segment = grid.px_from_xy_m(tile.key, np.stack([means[i] - half, means[i] + half]))
                width = max(
                    self.line_width_px, round(2 * self.width_sigmas * math.sqrt(eigval[i, 0]) / grid.resolution_m)
                )
                draw_polylines(canvas, [segment], width, value=value)
        return canvas.astype(np.float32) / 255.0


def _lattice_inside(outline_xy_m: FloatArray, step: float) -> FloatArray:
    """(M, 2) points of the global ``step`` lattice (CRS metres) inside a polygon outline."""
    poly = shapely.Polygon(outline_xy_m)
    if not poly.is_valid:
        # keep polygonal parts only: a collapsed outline has no inside
        poly = shapely.union_all([g for g in shapely.get_parts(shapely.make_valid(poly)) if g.area > 0])
    if poly.is_empty or poly.area <= 0:
        return np.zeros((0, 2))
    x0, y0, x1, y1 = poly.bounds
    xs = np.arange(math.floor(x0 / step), math.ceil(x1 / step) + 1) * step
    ys = np.arange(math.floor(y0 / step), math.ceil(y1 / step) + 1) * step
    gx, gy = np.meshgrid(xs, ys)
    inside = shapely.contains_xy(poly, gx.ravel(), gy.ravel())
    return np.column_stack([gx.ravel()[inside], gy.ravel()[inside]])

"""Training samples for the fusion model, generated on the fly (numpy only, no torch).

An *episode* is one ground-truth map (a fresh procedural city or a training patch of a real
map), randomly rotated, mirrored and shifted against the tile grid (random crops), with freshly
simulated tours under randomly drawn noise settings; it yields tiles with 1..``max_tours`` of
their tours, the ground-truth class map and the ground-truth binary image for pretraining.
Episode ``e`` of a sampler depends only on ``(seed, e)``, so a resumed training run regenerates
exactly the batches it would have seen.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from pipeline.core.elements import MapElement, VectorMap
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid
from pipeline.raster.draw import class_map, rasterize_tile
from pipeline.raster.observations import RasterConfig, observe_tile, tours_by_tile
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.families import training_config
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.maps.road_map import Lane, RoadMap
from pipeline.sim.routes import routes_covering
from pipeline.sim.simulate import simulate_tours


@dataclass(frozen=True, slots=True)
class TrainingDataConfig:
    """How training tiles are drawn.

    Attributes:
        max_tours: most tours given to the model per tile (tiles with more get a random subset).
        tours_per_tile: (min, max) coverage target of an episode's simulation.
        city_size_m: (min, max) edge of an episode's procedural city, metres.
        real_map_probability: chance that an episode uses one of the real training maps (if any).
        noise_spread: simulator noise knobs vary log-uniformly within [1/spread, spread] x default
            (``noise = "randomized"``).
        noise: ``randomized`` (:meth:`SimulatorConfig.randomized`) or ``families`` (every noise
            family of :mod:`pipeline.sim.families` drawn wide, :func:`~pipeline.sim.families.training_config`).
        held_out_family: with ``families``, the family kept at the base config's values.
        tiles_per_episode: tiles drawn from one episode.
        raster: how tours are drawn (must match inference).
    """

    max_tours: int = 8
    tours_per_tile: tuple[float, float] = (3.0, 8.0)
    city_size_m: tuple[float, float] = (250.0, 450.0)
    real_map_probability: float = 0.3
    noise_spread: float = 2.0
    noise: str = "randomized"
    held_out_family: str | None = None
    tiles_per_episode: int = 48
    raster: RasterConfig = field(default_factory=RasterConfig)


@dataclass(slots=True)
class TrainingBatch:
    """One batch, numpy.

    Attributes:
        tours: (B, T, 4, H, W) uint8 tour rasters (T = the most tours in the batch, zero-padded).
        tour_mask: (B, T) float32, 1 for a real tour.
        target: (B, H, W) int64 class map (0 background, 1 ped_crossing, 2 divider, 3 boundary).
        gt_image: (B, 1, H, W) float32 ground truth as one channel (element pixels 1).
    """

    tours: npt.NDArray[np.uint8]
    tour_mask: npt.NDArray[np.float32]
    target: npt.NDArray[np.int64]
    gt_image: npt.NDArray[np.float32]


def transform_road_map(road_map: RoadMap, angle_rad: float, mirror: bool, offset_m: npt.NDArray[np.float64]) -> RoadMap:
    """Rotate (about the map centre), optionally mirror, and shift a road map (CRS metres)."""
    xmin, ymin, xmax, ymax = road_map.elements.bounds_xy_m()
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    rot = np.array([[c, -s], [s, c]])
    if mirror:
        rot = rot @ np.diag([-1.0, 1.0])

    def tf(xy: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return (xy - centre) @ rot.T + centre + offset_m

    def tf_outline(e: MapElement) -> npt.NDArray[np.float64]:
        xy = tf(e.xy_m)
        return xy[::-1].copy() if (mirror and e.category.is_polygon) else xy  # keep outlines CCW

    elements = VectorMap(road_map.crs, [e.transformed(tf_outline(e)) for e in road_map.elements.elements])
    lanes = [Lane(lane.lane_id, tf(lane.centerline_xy_m), lane.successors) for lane in road_map.lanes]
    return RoadMap(road_map.name, elements, lanes, road_map.origin_lonlat_deg)


class TrainingSampler:
    """Endless, deterministic stream of training tiles from procedural cities and real maps."""

    def __init__(
        self,
        grid_template: TileGrid,
        config: TrainingDataConfig | None = None,
        real_maps: Sequence[RoadMap] = (),
        seed: int = 0,
        base_simulator: SimulatorConfig | None = None,
    ) -> None:
        self.grid_template = grid_template
        self.config = config or TrainingDataConfig()
        # A real map without drivable lanes (Karlsruhe patch C has none) cannot be driven.
        self.real_maps = [m for m in real_maps if m.lanes]
        self.seed = seed
        self.base_simulator = base_simulator or SimulatorConfig()

    def episode_map(self, rng: np.random.Generator) -> RoadMap:
        cfg = self.config
        if self.real_maps and rng.random() < cfg.real_map_probability:
            base = self.real_maps[int(rng.integers(len(self.real_maps)))]
        else:
            size = float(rng.uniform(*cfg.city_size_m))
            base = generate_city(CityConfig(seed=int(rng.integers(1 << 30)), size_m=(size, size)))
        offset = rng.uniform(0.0, self.grid_template.tile_size_m, size=2)
        return transform_road_map(base, float(rng.uniform(0, 2 * math.pi)), bool(rng.random() < 0.5), offset)

    def episode(self, index: int) -> list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]]:
        """Tiles of episode ``index``: a list of ((T, 4, H, W) tour rasters, (3, H, W) gt raster)."""
        rng = np.random.default_rng([self.seed, index])
        cfg = self.config
        road_map = self.episode_map(rng)
        grid = replace(self.grid_template, crs=road_map.crs)
        if cfg.noise == "families":
            sim = training_config(rng, self.base_simulator, cfg.held_out_family)
        else:
            sim = SimulatorConfig.randomized(rng, self.base_simulator, cfg.noise_spread)
        n_tours = routes_covering(road_map, float(rng.uniform(*cfg.tours_per_tile)), sim)
        projector = Projector(road_map.crs)
        tours = [
            project_to_world(t, projector) for t in simulate_tours(road_map, sim, n_tours, int(rng.integers(1 << 30)))
        ]
        index_by_tile = tours_by_tile(tours, grid)
        keys = sorted(index_by_tile)
        if not keys:
            return []
        chosen = rng.choice(len(keys), size=min(cfg.tiles_per_episode, len(keys)), replace=False)
        out = []
        gt_elements = road_map.elements.elements
        for i in np.sort(chosen):
            key = keys[int(i)]
            candidates = index_by_tile[key]
            obs = observe_tile(candidates, key, grid, cfg.raster)
            if obs.n_tours == 0:
                continue
            k = int(rng.integers(1, min(cfg.max_tours, obs.n_tours) + 1))
            pick = np.sort(rng.choice(obs.n_tours, size=k, replace=False))
            gt = rasterize_tile(gt_elements, grid, key, line_width_px=cfg.raster.line_width_px)
            out.append((obs.rasters[pick], gt))
        return out

    def gt_episode(self, index: int) -> list[npt.NDArray[np.uint8]]:
        """Ground-truth tiles only (for pretraining): (3, H, W) rasters of tiles with elements."""
        rng = np.random.default_rng([self.seed, index, 2])
        road_map = self.episode_map(rng)
        grid = replace(self.grid_template, crs=road_map.crs)
        keys = sorted(grid.keys_near_elements(road_map.elements.elements))
        chosen = np.sort(rng.choice(len(keys), size=min(self.config.tiles_per_episode, len(keys)), replace=False))
        elements = road_map.elements.elements
        width = self.config.raster.line_width_px
        return [rasterize_tile(elements, grid, keys[int(i)], line_width_px=width) for i in chosen]

    def gt_rasters_from(self, step: int, batch_size: int) -> Iterator[npt.NDArray[np.float32]]:
        """Pretraining batches ``step, step + 1, ...``: (B, 3, H, W) float32 {0, 1} GT rasters
        (ped_crossing, divider, boundary)."""
        per_episode = max(1, self.config.tiles_per_episode // batch_size)
        b = step
        while True:
            episode = b // per_episode
            tiles = self.gt_episode(episode)
            order = np.random.default_rng([self.seed, episode, 3]).permutation(len(tiles))
            for j in range(b % per_episode, per_episode):
                sel = order[j * batch_size : (j + 1) * batch_size]
                if len(sel) == 0:
                    break
                yield np.stack([tiles[i] for i in sel]).astype(np.float32)
                b += 1
            b = (episode + 1) * per_episode

    def batches_from(self, step: int, batch_size: int) -> Iterator[TrainingBatch]:
        """Batches ``step, step + 1, ...``: batch ``b`` is drawn from episodes in a fixed order."""
        per_episode = max(1, self.config.tiles_per_episode // batch_size)
        b = step
        while True:
            episode = b // per_episode
            tiles = self.episode(episode)
            rng = np.random.default_rng([self.seed, episode, 1])
            order = rng.permutation(len(tiles))
            for j in range(b % per_episode, per_episode):
                sel = order[j * batch_size : (j + 1) * batch_size]
                if len(sel) == 0:
                    break
                yield stack_batch([tiles[i] for i in sel])
                b += 1
            b = (episode + 1) * per_episode

    def pooled_batches_from(self, step: int, batch_size: int, pool_batches: int) -> Iterator[TrainingBatch]:
        """A *limited* data set: the first ``pool_batches`` batches of :meth:`batches_from`,
        cycled from ``step`` on, each time under one of the 8 symmetries of the square (seeded by
        ``(seed, step)``, so a resumed run sees the same batches).

        Stands in for a small set of real tours with ground truth: the paper's setting, in which
        pretraining on ground truth alone is meant to pay off (``docs/model.md`` measures whether
        it does here). :meth:`batches_from` instead draws fresh simulated tours for every step.
        """
        if pool_batches < 1:
            raise ValueError("pool_batches must be >= 1")
        pool = list(itertools.islice(self.batches_from(0, batch_size), pool_batches))
        for s in itertools.count(step):
            symmetry = int(np.random.default_rng([self.seed, s, 4]).integers(8))
            yield square_symmetry(pool[s % pool_batches], symmetry)


def square_symmetry(batch: TrainingBatch, k: int) -> TrainingBatch:
    """One of the 8 symmetries of the square raster, alike on tours, target and GT image:
    ``k % 4`` quarter turns, mirrored (left-right) first when ``k >= 4``. ``k = 0`` is the identity."""

    def apply(a: npt.NDArray[np.generic]) -> npt.NDArray[np.generic]:
        a = a[..., ::-1] if k >= 4 else a
        return np.ascontiguousarray(np.rot90(a, k % 4, axes=(-2, -1)))

    return TrainingBatch(apply(batch.tours), batch.tour_mask, apply(batch.target), apply(batch.gt_image))


def stack_batch(tiles: Sequence[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]]) -> TrainingBatch:
    """Pad the tours axis to the largest T in the batch and stack."""
    t_max = max(t.shape[0] for t, _ in tiles)
    b = len(tiles)
    _, c, h, w = tiles[0][0].shape
    tours = np.zeros((b, t_max, c, h, w), dtype=np.uint8)
    mask = np.zeros((b, t_max), dtype=np.float32)
    target = np.zeros((b, h, w), dtype=np.int64)
    gt_image = np.zeros((b, 1, h, w), dtype=np.float32)
    for i, (t, gt) in enumerate(tiles):
        tours[i, : t.shape[0]] = t
        mask[i, : t.shape[0]] = 1.0
        target[i] = class_map(gt)
        gt_image[i, 0] = gt.any(axis=0)
    return TrainingBatch(tours, mask, target, gt_image)

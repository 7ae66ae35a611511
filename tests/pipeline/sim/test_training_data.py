"""Training samples (pipeline/sim/training_data.py): shapes, determinism, restartable batch streams."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.tiles import TileGrid
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.training_data import (
    TrainingBatch,
    TrainingDataConfig,
    TrainingSampler,
    square_symmetry,
    transform_road_map,
)

#: A small grid (48 px tiles + 8 px halo = 64 px) keeps the test fast.
GRID = TileGrid("EPSG:32632", tile_size_m=9.6, resolution_m=0.2, halo_px=8)
CONFIG = TrainingDataConfig(max_tours=3, city_size_m=(150.0, 200.0), tiles_per_episode=6)


def test_batches_have_the_model_layout() -> None:
    sampler = TrainingSampler(GRID, CONFIG, seed=3)
    batch = next(sampler.batches_from(0, 2))
    b, t, c, h, w = batch.tours.shape
    assert (b, c, h, w) == (2, 4, 64, 64) and 1 <= t <= 3
    assert batch.tour_mask.shape == (2, t)
    assert set(np.unique(batch.tour_mask)) <= {0.0, 1.0}
    assert (batch.tour_mask.sum(axis=1) >= 1).all()
    assert batch.target.shape == (2, 64, 64) and batch.target.max() <= 3
    assert set(np.unique(batch.gt_image)) <= {0.0, 1.0}
    # padded tours are all zero
    for i in range(b):
        n = int(batch.tour_mask[i].sum())
        assert batch.tours[i, n:].sum() == 0


def test_streams_are_deterministic_and_restartable() -> None:
    a = TrainingSampler(GRID, CONFIG, seed=5)
    b = TrainingSampler(GRID, CONFIG, seed=5)
    first = [x.target for _, x in zip(range(4), a.batches_from(0, 2), strict=False)]
    resumed = next(b.batches_from(3, 2)).target
    np.testing.assert_array_equal(first[3], resumed)
    gt0 = [x for _, x in zip(range(4), a.gt_rasters_from(0, 2), strict=False)]
    np.testing.assert_array_equal(gt0[2], next(b.gt_rasters_from(2, 2)))
    other = next(TrainingSampler(GRID, CONFIG, seed=6).batches_from(0, 2)).target
    assert not np.array_equal(first[0], other)


def _same_up_to_symmetry(a: TrainingBatch, b: TrainingBatch) -> bool:
    return any(np.array_equal(square_symmetry(a, k).target, b.target) for k in range(8))


def test_pooled_stream_cycles_a_fixed_set_and_is_restartable() -> None:
    sampler = TrainingSampler(GRID, CONFIG, seed=5)
    fresh = [x for _, x in zip(range(3), sampler.batches_from(0, 2), strict=False)]
    pooled = [x for _, x in zip(range(7), sampler.pooled_batches_from(0, 2, 3), strict=False)]
    for s, batch in enumerate(pooled):  # batch s is pool item s % 3, under some symmetry
        assert _same_up_to_symmetry(fresh[s % 3], batch)
        assert batch.tours.shape == fresh[s % 3].tours.shape
        np.testing.assert_array_equal(batch.tour_mask, fresh[s % 3].tour_mask)
    resumed = next(TrainingSampler(GRID, CONFIG, seed=5).pooled_batches_from(5, 2, 3))
    np.testing.assert_array_equal(resumed.tours, pooled[5].tours)
    np.testing.assert_array_equal(resumed.target, pooled[5].target)


def test_square_symmetries_are_eight_and_move_every_array_alike() -> None:
    rng = np.random.default_rng(0)
    tours = rng.integers(0, 2, size=(1, 2, 4, 6, 6), dtype=np.uint8)
    target = tours[:, 0, 0].astype(np.int64) + 2 * tours[:, 1, 1]  # (1, 6, 6), a function of the tours
    batch = TrainingBatch(tours, np.ones((1, 2), np.float32), target, tours[:, :1, 2].astype(np.float32))
    np.testing.assert_array_equal(square_symmetry(batch, 0).tours, tours)  # k = 0 is the identity
    images = {square_symmetry(batch, k).target.tobytes() for k in range(8)}
    assert len(images) == 8
    for k in range(8):
        moved = square_symmetry(batch, k)
        np.testing.assert_array_equal(moved.target, moved.tours[:, 0, 0] + 2 * moved.tours[:, 1, 1])
        np.testing.assert_array_equal(moved.gt_image[:, 0], moved.tours[:, 0, 2])
        assert moved.tours.flags.c_contiguous


def test_pooled_stream_needs_a_pool() -> None:
    with pytest.raises(ValueError, match="pool_batches"):
        next(TrainingSampler(GRID, CONFIG, seed=5).pooled_batches_from(0, 2, 0))


def test_transform_keeps_geometry_rigid_and_outlines_ccw() -> None:
    city = generate_city(CityConfig(seed=1, size_m=(150.0, 150.0)))
    moved = transform_road_map(city, 0.7, True, np.array([3.0, -2.0]))
    for e0, e1 in zip(city.elements.elements, moved.elements.elements, strict=True):
        d0 = np.linalg.norm(np.diff(e0.xy_m, axis=0), axis=1).sum()
        d1 = np.linalg.norm(np.diff(e1.xy_m, axis=0), axis=1).sum()
        assert abs(d0 - d1) < 1e-6  # lengths kept (tolerance 1 um)
        if e1.category.is_polygon:
            x, y = e1.xy_m[:, 0], e1.xy_m[:, 1]
            assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
    assert len(moved.lanes) == len(city.lanes)


def test_family_noise_draws_other_episodes_and_the_model_config_checks_it() -> None:
    import dataclasses

    from models.config import GNMapConfig
    from models.recipe import make_sampler

    families = dataclasses.replace(CONFIG, noise="families", held_out_family="ghosts")
    a = next(TrainingSampler(GRID, CONFIG, seed=5).batches_from(0, 2)).tours
    b = next(TrainingSampler(GRID, families, seed=5).batches_from(0, 2)).tours
    assert a.shape != b.shape or not np.array_equal(a, b)
    config = GNMapConfig(training_noise="families", held_out_family="ghosts")
    data = make_sampler(config, 0, use_real_maps=False, log=lambda _: None).config
    assert (data.noise, data.held_out_family) == ("families", "ghosts")
    with pytest.raises(ValueError, match="held_out_family"):
        GNMapConfig(held_out_family="ghosts")  # needs training_noise='families'
    with pytest.raises(ValueError, match="held_out_family"):
        GNMapConfig(training_noise="families", held_out_family="weather")
    with pytest.raises(ValueError, match="training_noise"):
        GNMapConfig(training_noise="gaussian")

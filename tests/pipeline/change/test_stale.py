"""The window and the dropping of stale evidence."""

from __future__ import annotations

import numpy as np

from pipeline.change.config import FreshnessConfig
from pipeline.change.detect import detect_tile_changes
from pipeline.change.stale import within_window, without_stale
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.raster.observations import TileObservations

GRID = TileGrid("EPSG:32632")
KEY = TileKey("EPSG:32632", 0, 0)
DAY_NS = 86_400 * 10**9


def _obs(days: list[float]) -> TileObservations:
    size = GRID.raster_size_px
    rasters = np.ones((len(days), 4, size, size), np.uint8)
    times = np.array([round(d * DAY_NS) for d in days], dtype=np.int64)
    return TileObservations(KEY, rasters, [f"t{i}" for i in range(len(days))], [], times)


def test_the_window_keeps_recent_tours_and_never_too_few() -> None:
    obs = _obs([1, 2, 50, 60, 61, 62])
    assert within_window(obs, FreshnessConfig(window_days=15, min_recent_tours=3)).tour_ids == ["t2", "t3", "t4", "t5"]
    # only 2 tours within 5 days: the newest 3 are kept
    assert within_window(obs, FreshnessConfig(window_days=1.5, min_recent_tours=3)).tour_ids == ["t3", "t4", "t5"]
    assert within_window(obs, FreshnessConfig()) is obs


def test_one_tour_with_a_wrong_clock_does_not_make_the_others_old() -> None:
    # one copy dated years later made every older tour stale (#28 item 12): the window is
    # anchored on the min_recent_tours-th newest tour
    obs = _obs([1, 2, 3, 4, 5, 6, 1500])
    kept = within_window(obs, FreshnessConfig(window_days=30, min_recent_tours=3)).tour_ids
    assert kept == [f"t{i}" for i in range(7)]


def test_tours_of_unknown_time_stay() -> None:
    obs = _obs([0, 1, 50, 60, 61])
    assert within_window(obs, FreshnessConfig(window_days=15, min_recent_tours=2)).tour_ids == ["t0", "t2", "t3", "t4"]


def test_stale_evidence_is_erased_for_the_old_tours_only() -> None:
    obs = _obs([1, 2, 3, 4, 5, 6, 7, 8, 9, 10])
    obs.rasters[:, :3] = 0
    obs.rasters[:5, 1, 100:103, 50:200] = 1  # a divider the first five tours drew, the last five not
    test = detect_tile_changes(obs, GRID, FreshnessConfig())
    fresh = without_stale(obs, test)
    assert len(test.changes) == 1
    assert fresh.rasters[:5, :, 101, 120].sum() == 0  # drawing and footprint of the old tours: gone
    assert (fresh.rasters[5:, 3, 101, 120] == 1).all() and (fresh.rasters[:, 3, 10, 10] == 1).all()
    assert obs.rasters[:5, 1, 101, 120].all()  # the input is not changed

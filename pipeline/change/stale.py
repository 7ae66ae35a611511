"""Dropping what no longer describes the world: the window and the stale evidence of a change.

Old tours stay stored (provenance); only the observations a fusion sees are thinned.
"""

from __future__ import annotations

import numpy as np

from pipeline.change.config import FreshnessConfig
from pipeline.change.detect import ChangeTest
from pipeline.raster.observations import TileObservations


def within_window(obs: TileObservations, config: FreshnessConfig) -> TileObservations:
    """The tours that started at most ``window_days`` before the tile's ``min_recent_tours``-th
    newest tour, unless that leaves fewer than ``min_recent_tours`` (then the newest
    ``min_recent_tours``). The window is anchored on that tour, not the newest, so that one tour
    with a wrong clock cannot make every other tour old. Tours of unknown time are kept: their
    age cannot be judged."""
    window = config.window_ns
    if window is None or obs.n_tours == 0 or len(obs.started_ns) != obs.n_tours:
        return obs
    times = obs.started_ns
    timed = np.flatnonzero(times > 0)
    if len(timed) == 0:
        return obs
    anchor = int(np.sort(times[timed])[-min(config.min_recent_tours, len(timed))])
    keep = (times == 0) | (times >= anchor - window)
    if int(keep[timed].sum()) < min(config.min_recent_tours, len(timed)):
        keep = times == 0
        keep[timed[np.argsort(times[timed], kind="stable")][-config.min_recent_tours :]] = True
    if keep.all():
        return obs
    return obs.subset(np.flatnonzero(keep))


def without_stale(obs: TileObservations, test: ChangeTest) -> TileObservations:
    """The observations with each tour's stale evidence (drawings and footprint) erased: where a
    detected change made it stale, a pre-change tour counts as not having passed at all."""
    if test.stale_px is None:
        return obs
    rasters = obs.rasters.copy()
    rasters *= ~test.stale_px[:, None]
    return TileObservations(obs.key, rasters, obs.tour_ids, obs.elements, obs.started_ns)

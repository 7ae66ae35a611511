"""Fusion of a release's tiles: which tiles a release fuses (:func:`plan_tiles`), their inputs as
stored (payloads, pose corrections, fingerprints), and a batch fused through the release builder
(:func:`pipeline.release.builder.fuse_payloads`) into the fusion cache.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from pipeline.align.correction import PoseCorrection
from pipeline.core.tiles import TileKey
from pipeline.core.timing import timed
from pipeline.core.tours import WorldTour, utc_ns
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.registry import fusion_key
from pipeline.raster.payloads import canonical_json, input_fingerprint, world_tour_from_payload
from pipeline.release.builder import fuse_payloads
from service.regions import freshness_of, grid_of


@dataclass(frozen=True, slots=True)
class TileJob:
    """A tile a release fuses; ``input_version``: its inputs' version when the release was planned
    (:func:`db.queries.mark_clean` keeps a tile dirty whose inputs changed since)."""

    tile_id: int
    key: TileKey
    input_version: int


def plan_tiles(
    sessions: sessionmaker[Session], region_name: str, incremental: bool
) -> tuple[list[TileJob], list[TileJob]]:
    """(tiles to fuse, tiles whose features change). Full: every observed tile, twice.
    Incremental: the dirty tiles, plus their 8 neighbours among observed tiles for stitching."""
    with sessions() as session:
        region = q.get_region(session, region_name)
        if region is None:
            return [], []
        if not incremental:
            tiles = q.tiles_with_observations(session, region.id)
            jobs = [TileJob(t.id, TileKey(t.crs, t.ix, t.iy), t.input_version) for t in tiles]
            return jobs, jobs
        dirty = q.dirty_tiles(session, region.id)
        dirty_keys = {(t.ix, t.iy) for t in dirty}
        around = {(ix + dx, iy + dy) for ix, iy in dirty_keys for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
        tiles = q.tiles_by_keys(session, region.id, around)
        jobs = [TileJob(t.id, TileKey(t.crs, t.ix, t.iy), t.input_version) for t in tiles]
        changed = [j for j in jobs if (j.key.ix, j.key.iy) in dirty_keys]
        return jobs, changed


def fuse_tile_batch(
    sessions: sessionmaker[Session], region_name: str, jobs: Sequence[TileJob], method: FusionMethod, method_key: str
) -> int:
    """Fuse the tiles not yet fused for their current inputs and this method; cache the results.
    Returns how many were fused (the others were cached)."""
    with timed("database"), sessions() as session:
        region = q.get_region(session, region_name)
        assert region is not None
        grid = grid_of(region)
        freshness = freshness_of(region)
        key = fusion_key(method_key, freshness)
        fingerprints = tile_fingerprints(session, [j.tile_id for j in jobs])
        cached = q.cached_fusion_tiles(session, list(fingerprints.items()), key)
        todo = [j for j in jobs if j.tile_id not in cached]
        obs = tile_inputs(session, [j.tile_id for j in todo], grid.crs)  # payloads of those only
    tiles = [(j.key, [wt for _, _, wt in obs[j.tile_id]]) for j in todo]
    payloads = fuse_payloads(tiles, grid, method, freshness) if tiles else []
    with timed("database"), sessions.begin() as session:
        for job, payload in zip(todo, payloads, strict=True):
            q.store_fusion(session, job.tile_id, fingerprints[job.tile_id], key, payload)
        for job in jobs:
            q.set_fingerprint(session, job.tile_id, fingerprints[job.tile_id])
    return len(todo)


def _effective_sha(sha: str, correction: dict[str, Any] | None) -> str:
    """A tour's input hash: its content sha256, combined with its pose correction when it has one."""
    if correction is None:
        return sha
    return hashlib.sha256(f"{sha}|{canonical_json(correction)}".encode()).hexdigest()


def tile_fingerprints(session: Session, tile_ids: Sequence[int]) -> dict[int, str]:
    """Per tile: the input fingerprint of its current observations (no payload is read)."""
    memo: dict[str, str] = {}
    out: dict[int, str] = {}
    for tile_id, rows in q.observation_keys_of_tiles(session, tile_ids).items():
        pairs = []
        for tour_id, sha, correction in rows:
            if tour_id not in memo:
                memo[tour_id] = _effective_sha(sha, correction)
            pairs.append((tour_id, memo[tour_id]))
        out[tile_id] = input_fingerprint(pairs)
    return out


def tile_inputs(session: Session, tile_ids: Sequence[int], crs: str) -> dict[int, list[tuple[str, str, WorldTour]]]:
    """Per tile: (tour_id, effective input hash, the tour's observation there, pose-corrected).

    The effective hash is the tour's content sha256, combined with its pose correction when it
    has one, so a new correction changes the tile's input fingerprint and forces a re-fusion.
    """
    corrections: dict[str, tuple[str, PoseCorrection | None]] = {}
    out: dict[int, list[tuple[str, str, WorldTour]]] = {}
    for tile_id, rows in q.observations_of_tiles(session, tile_ids).items():
        items = []
        for tour_id, sha, payload, correction, started_at in rows:
            if tour_id not in corrections:  # once per tour, not per tile
                pose = PoseCorrection.from_dict(correction) if correction is not None else None
                corrections[tour_id] = (_effective_sha(sha, correction), pose)
            effective, pose = corrections[tour_id]
            wt = world_tour_from_payload(tour_id, crs, payload, utc_ns(started_at))
            if pose is not None:
                wt = pose.apply_to_tour(wt)
            items.append((tour_id, effective, wt))
        out[tile_id] = items
    return out

"""Units of work of the distributed tour alignment (docs/alignment.md, "Distributed alignment").

A run moves through: :func:`plan_alignment` (a run row, the tours to prepare) ->
:func:`prepare_tours` (per batch of tours: model, gauge and sample chunks by 64 m cell, stored
once per tour content and configuration) -> :func:`start_run` (the first state, the blocks to run) ->
per pass: :func:`align_blocks` (per batch of blocks: read the chunks of each block's cells and
halo and the state, write the blocks' sums) -> :func:`advance_run` (add the sums, one Gauss-Newton step; when done,
store every tour's correction in the same transaction).

Every task receives and returns only ids and counts; its inputs are rows. A task that dies is
simply run again: each writes its rows in one transaction, replacing any earlier attempt's.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import AlignmentRun
from pipeline.align.blocks import (
    BlockSums,
    SampleChunk,
    assemble_block,
    block_cells,
    block_of_cell,
    block_round,
    split_into_cells,
    sum_block_sums,
)
from pipeline.align.cell_cache import CellCache
from pipeline.align.codec import (
    decode_chunk,
    decode_state,
    decode_sums,
    decode_tour,
    encode_chunk,
    encode_state,
    encode_sums,
    encode_tour,
)
from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import PoseCorrection
from pipeline.align.estimator import (
    GaugeTable,
    advance_alignment,
    finish_alignment,
    params_from_corrections,
    prepare_tour,
    single_tour_correction,
    start_alignment,
)
from pipeline.align.model import TourModel
from pipeline.align.samples import TourGauge
from pipeline.core.projection import Projector, project_to_world
from pipeline.ingest.records import parse_tour_record
from service.stats import AlignmentRunStats, AlignmentStep

#: The service's alignment: blocks of 256 m (docs/alignment.md: on a 4 km^2 city the largest
#: block holds 3 % of the samples and the result equals the joint estimate).
SERVICE_ALIGNMENT = AlignmentConfig(block_size_m=256.0)


@dataclass(frozen=True, slots=True)
class AlignmentPlan:
    """A new run and the tours whose alignment model must be computed first."""

    run_id: int
    n_tours: int
    to_prepare: list[int]


def plan_alignment(sessions: sessionmaker[Session], region_name: str, config: AlignmentConfig) -> AlignmentPlan | None:
    """A run over every tour of the region (``None`` without the region)."""
    if config.block_size_m is None:
        raise ValueError("the distributed alignment needs AlignmentConfig.block_size_m")
    with sessions.begin() as session:
        region = q.get_region(session, region_name)
        if region is None:
            return None
        tours = q.tour_keys(session, region.id)
        prepared = q.tours_with_alignment(session, region.id, config.fingerprint)
        pks = [pk for pk, _ in tours]
        run = q.create_alignment_run(session, region.id, config.fingerprint, config.as_dict(), pks)
        return AlignmentPlan(run.id, len(pks), [pk for pk in pks if pk not in prepared])


def prepare_tours(sessions: sessionmaker[Session], run_id: int, tour_pks: Sequence[int]) -> int:
    """Compute and store the alignment model and sample chunks of these tours (one transaction)."""
    with sessions.begin() as session:
        run, config = _run(session, run_id)
        projector = Projector(_region_crs(session, run))
        assert config.block_size_m is not None
        for pk, raw in q.tour_records(session, tour_pks):
            prepared = prepare_tour(project_to_world(parse_tour_record(raw), projector), config)
            chunks = split_into_cells(prepared.samples, config.block_size_m)
            q.replace_alignment_tour(
                session,
                pk,
                config.fingerprint,
                len(prepared.samples),
                encode_tour(prepared.model, TourGauge.of(prepared.samples)),
                ((c.key[0], c.key[1], len(c), c.n_query, encode_chunk(c)) for c in chunks),
            )
    return len(tour_pks)


def start_run(
    sessions: sessionmaker[Session], run_id: int, *, warm_start: bool = True, incremental: bool = False
) -> list[tuple[int, int]]:
    """The first state and the blocks every pass runs (empty when the run is already done:
    fewer than two tours, nothing new, or, warm-started, the same tours as the last full run,
    whose corrections stand). ``warm_start`` starts from the stored corrections.

    ``incremental`` (a refuse): only the tours that the region's last completed run did not
    align are estimated, against the others held at their stored corrections; only the blocks
    holding the new tours' samples run (the new tours and their neighbourhood)."""
    with sessions.begin() as session:
        run, config = _run(session, run_id)
        pks = _tour_pks(run)
        if warm_start and not incremental and _same_as_last_full_run(session, run, pks):
            # The region's last full estimate saw exactly these tours (same rows, so the same
            # contents) with this configuration: its stored corrections are the estimate. Running
            # again from them moves every tour by solver noise, and the map with them.
            run.status = "done"
            run.stats = AlignmentRunStats(tours=len(pks), warm_start=True, unchanged=True).record()
            return []
        models, _ = _models_and_gauges(session, run, pks)
        free = None
        if incremental:
            last = q.latest_done_alignment_run(session, run.region_id, run.id)
            if last is not None:
                aligned_before = set(last.tours["tour_pks"])
                free = np.array([pk not in aligned_before for pk in pks])
        if free is not None and not free.any():
            run.status, run.stats = "done", AlignmentRunStats(tours=len(pks), incremental=True).record()
            return []
        if len(pks) < 2:
            if pks:
                tour_id = q.tour_keys_by_pk(session, pks)[pks[0]]
                q.set_pose_corrections(session, {pks[0]: _stored(single_tour_correction(tour_id, models[0]))})
            done = AlignmentRunStats(tours=len(pks), new_tours=len(pks), incremental=free is not None)
            run.status, run.stats = "done", done.record()
            return []
        initial = None
        if warm_start or free is not None:  # anchors are held at their stored corrections
            stored = q.pose_corrections_of(session, pks)
            corrections = [PoseCorrection.from_dict(c) if (c := stored.get(pk)) else None for pk in pks]
            initial = params_from_corrections(models, corrections)
        state = start_alignment(models, config, initial, free)
        estimated = pks if free is None else [pk for pk, f in zip(pks, free, strict=True) if f]
        keys = sorted({block_of_cell(c) for c in q.query_cells_of_tours(session, config.fingerprint, estimated)})
        run.state = encode_state(state)
        run.blocks = {"block_keys": [list(k) for k in keys]}
        run.status = "running"
        run.stats = AlignmentRunStats(
            tours=len(pks),
            new_tours=len(estimated),
            blocks=len(keys),
            warm_start=warm_start,
            incremental=free is not None,
        ).record()
        return keys


def _same_as_last_full_run(session: Session, run: AlignmentRun, pks: Sequence[int]) -> bool:
    """Whether the region's latest completed run estimated every tour (not a refuse's run of the
    new ones only) over exactly ``pks`` with the same configuration."""
    last = q.latest_done_alignment_run(session, run.region_id, run.id)
    if last is None or last.config_key != run.config_key or last.stats.get("incremental", True):
        return False
    return sorted(int(pk) for pk in last.tours["tour_pks"]) == sorted(pks)


def align_blocks(
    sessions: sessionmaker[Session],
    run_id: int,
    reduction: int,
    keys: Sequence[tuple[int, int]],
    cache: CellCache | None = None,
) -> int:
    """One pass over these blocks: each reads its area's chunks, its sums are stored.

    ``cache``: this process's decoded chunks from earlier passes of the run (the same rows,
    so the same sums); cells not in it are read and offered to it."""
    with sessions() as session:
        run, config = _run(session, run_id)
        assert run.state is not None and config.block_size_m is not None
        state = decode_state(run.state)
        if state.reductions != reduction:
            raise RuntimeError(f"alignment run {run_id} is at pass {state.reductions}, not {reduction}")
        index = {pk: i for i, pk in enumerate(_tour_pks(run))}
        cells = (cache if cache is not None else CellCache(0)).for_run((str(session.get_bind().url), run_id))
        r = state.request
        halo_m = r.halo_m(config)
        results = []
        for kx, ky in keys:
            area = block_cells((kx, ky), config.block_size_m, halo_m)
            chunks = _cells_of_area(session, config.fingerprint, area, index, cells)
            block = assemble_block((kx, ky), chunks, config.block_size_m, halo_m, state.free)
            results.append(((kx, ky), block_round(block, r.params, config, r.scale_m, r.previous)))
    with sessions.begin() as session:
        for key, sums in results:
            q.store_block_sums(session, run_id, reduction, key, encode_sums(sums))
    return len(results)


def _cells_of_area(
    session: Session,
    config_key: str,
    area: tuple[tuple[int, int], tuple[int, int]],
    index: dict[int, int],
    cache: CellCache,
) -> list[tuple[int, SampleChunk]]:
    """The run's (tour index, chunk) pairs of every cell in ``area`` (inclusive ranges), from
    ``cache`` where it has the cell, else read (the whole area, once) and decoded."""
    (x0, x1), (y0, y1) = area
    wanted = [(ix, iy) for ix in range(x0, x1 + 1) for iy in range(y0, y1 + 1)]
    found = {cell: cache.get(cell) for cell in wanted}
    missing = {cell for cell, chunks in found.items() if chunks is None}
    if missing:
        read: dict[tuple[int, int], list[tuple[int, SampleChunk]]] = {cell: [] for cell in missing}
        for pk, cell, blob in q.chunks_in_area(session, config_key, *area):
            if cell in missing and pk in index:
                read[cell].append((index[pk], decode_chunk(blob)))
        for cell, chunks in read.items():
            cache.put(cell, chunks)
            found[cell] = chunks
    return [pair for cell in wanted for pair in found[cell] or ()]


def advance_run(sessions: sessionmaker[Session], run_id: int) -> AlignmentStep:
    """Add the pass's block sums and take the next step; when done, store the corrections.

    Holds the run's totals (per tour) and fixed models, never samples. Identity corrections
    (too few matches, divergence, a single tour) are stored as ``None``.
    """
    t0 = time.perf_counter()
    with sessions.begin() as session:
        run, config = _run(session, run_id)
        assert run.state is not None
        state = decode_state(run.state)
        pks = _tour_pks(run)
        n_blocks = len(run.blocks["block_keys"])
        found = q.count_block_sums(session, run_id, state.reductions)
        if found != n_blocks:
            raise RuntimeError(f"alignment run {run_id}, pass {state.reductions}: {found} of {n_blocks} blocks done")
        totals = _totals(q.iter_block_sums(session, run_id, state.reductions), state.request.params)
        models, gauges = _models_and_gauges(session, run, pks)
        lever_m = np.array([g.lever_m for g in gauges])
        state = advance_alignment(state, totals, GaugeTable.of(gauges), lever_m, config)
        run.state = encode_state(state)
        q.delete_block_sums(session, run_id)
        stats = replace(AlignmentRunStats.from_record(run.stats), passes=state.reductions + 1)
        if state.done:
            ids = q.tour_keys_by_pk(session, pks)
            corrections = finish_alignment([ids[pk] for pk in pks], models, state, totals, config)
            free = np.ones(len(pks), dtype=bool) if state.free is None else state.free
            estimated = {pk: _stored(c) for pk, c, f in zip(pks, corrections, free, strict=True) if f}
            q.set_pose_corrections(session, estimated)  # anchors keep theirs
            stats = replace(stats, aligned=sum(c is not None for c in estimated.values()), converged=state.converged)
            run.status = "done"
            run.state = None  # O(tours) per night: a finished run keeps its tours and stats only
        stats = replace(stats, seconds_reduce=round(stats.seconds_reduce + time.perf_counter() - t0, 3))
        run.stats = stats.record()
        return AlignmentStep(state.done, state.reductions)


def run_stats(sessions: sessionmaker[Session], run_id: int) -> AlignmentRunStats:
    """What an alignment run stored about itself."""
    with sessions() as session:
        run, _ = _run(session, run_id)
        return AlignmentRunStats.from_record(run.stats)


def _region_crs(session: Session, run: AlignmentRun) -> str:
    region = q.get_region_by_id(session, run.region_id)
    assert region is not None
    return region.crs


def _run(session: Session, run_id: int) -> tuple[AlignmentRun, AlignmentConfig]:
    run = q.get_alignment_run(session, run_id)
    if run is None:
        raise LookupError(f"no alignment run {run_id}")
    return run, AlignmentConfig(**run.config)


def _tour_pks(run: AlignmentRun) -> list[int]:
    return [int(pk) for pk in run.tours["tour_pks"]]


def _models_and_gauges(
    session: Session, run: AlignmentRun, pks: Sequence[int]
) -> tuple[list[TourModel], list[TourGauge]]:
    blobs = q.alignment_tour_payloads(session, run.config_key, pks)
    missing = [pk for pk in pks if pk not in blobs]
    if missing:
        raise RuntimeError(f"alignment run {run.id}: {len(missing)} tours not prepared, e.g. tour pk {missing[0]}")
    decoded = [decode_tour(blobs[pk]) for pk in pks]
    return [m for m, _ in decoded], [g for _, g in decoded]


def _totals(blobs: Any, params: Any) -> BlockSums:
    """The sum of streamed block sums, added a few at a time (memory: the totals and a batch)."""
    total: BlockSums | None = None
    batch: list[BlockSums] = []
    for blob in blobs:
        batch.append(decode_sums(blob))
        if len(batch) == 32:
            total = sum_block_sums([*([] if total is None else [total]), *batch], params)
            batch = []
    return sum_block_sums([*([] if total is None else [total]), *batch], params)


def _stored(c: PoseCorrection) -> dict[str, Any] | None:
    return None if c.is_identity else c.as_dict()

"""The distributed alignment's steps run one after the other in the test process: what the
rebuild flow's ``_align`` does with tasks, for tests of the units themselves (no Prefect)."""

from __future__ import annotations

import time
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from pipeline.align.cell_cache import DEFAULT_MAX_BYTES, CellCache
from pipeline.align.config import AlignmentConfig
from service.alignment import SERVICE_ALIGNMENT, advance_run, align_blocks, plan_alignment, prepare_tours, start_run
from service.batching import batched


def align_region(
    sessions: sessionmaker[Session],
    region_name: str,
    config: AlignmentConfig = SERVICE_ALIGNMENT,
    *,
    warm_start: bool = True,
    incremental: bool = False,
    batch: int = 16,
    cache_bytes: int = DEFAULT_MAX_BYTES,
) -> dict[str, Any]:
    """Every step of a run, in order, with up to ``cache_bytes`` of decoded chunks kept between
    passes; the run's stats."""
    t0 = time.perf_counter()
    plan = plan_alignment(sessions, region_name, config)
    if plan is None:
        return {"tours": 0}
    for pks in batched(plan.to_prepare, batch):
        prepare_tours(sessions, plan.run_id, pks)
    keys = start_run(sessions, plan.run_id, warm_start=warm_start, incremental=incremental)
    cache = CellCache(cache_bytes)
    done, reduction = not keys, 0
    while not done:
        for part in batched(keys, batch):
            align_blocks(sessions, plan.run_id, reduction, part, cache)
        step = advance_run(sessions, plan.run_id)
        done, reduction = step.done, step.reduction
    with sessions() as session:
        run = q.get_alignment_run(session, plan.run_id)
        assert run is not None
        stats = dict(run.stats)
    return {
        **stats,
        "run_id": plan.run_id,
        "prepared": len(plan.to_prepare),
        "seconds_align": round(time.perf_counter() - t0, 3),
    }

"""The distributed alignment's units of work (service/alignment.py) on SQLite and PostgreSQL.

A 300 m procedural city with ~10 simulated tours (one ~1.5 km, so tours span many 64 m
blocks). Stored through rows and bytes, the run reproduces ``align_tours`` with the same
blocks exactly (same float operations in the same order), and the joint estimate within
1e-6 m per tour (the issue's bound is 1 cm RMS).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from db import queries as q
from db.migrate import upgrade
from db.session import make_engine, session_factory
from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import PoseCorrection
from pipeline.align.estimator import align_tours
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tours import WorldTour
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.ingest.records import parse_tour_record
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from service import alignment
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION
from tests.service.alignment_steps import align_region

CITY = generate_city(CityConfig(seed=4, size_m=(300.0, 300.0)))
JOINT = AlignmentConfig(max_query_points_per_tour=400, drift_knot_spacing_m=150.0)
BLOCKS = replace(JOINT, block_size_m=64.0)


@pytest.fixture()
def sessions(db_url: str, tmp_path: Path):  # type: ignore[no-untyped-def]
    engine = make_engine(db_url)
    upgrade(engine)
    sessions = session_factory(engine)
    sim = SimulatorConfig(route_length_m=(400.0, 900.0))
    tours = simulate_tours(CITY, sim, 9, seed=4)
    tours += simulate_tours(CITY, replace(sim, route_length_m=(1500.0, 1500.0)), 1, seed=4, vehicle_prefix="loop")
    write_tours_jsonl(tours, tmp_path / "tours.jsonl")
    ingest_file(sessions, tmp_path / "tours.jsonl")
    yield sessions
    engine.dispose()


def _stored(sessions) -> tuple[list[WorldTour], list[PoseCorrection | None]]:  # type: ignore[no-untyped-def]
    with sessions() as s:
        region = q.get_region(s, DEFAULT_REGION)
        rows = q.all_tours(s, region.id)
        projector = Projector(region.crs)
        tours = [project_to_world(parse_tour_record(t.raw_record), projector) for t in rows]
        return tours, [PoseCorrection.from_dict(t.pose_correction) if t.pose_correction else None for t in rows]


def _as_stored(c: PoseCorrection) -> PoseCorrection | None:
    return None if c.is_identity else PoseCorrection.from_dict(c.as_dict())


def _rms_m(tours: list[WorldTour], a: list[PoseCorrection | None], b: list[PoseCorrection | None]) -> np.ndarray:
    out = []
    for tour, ca, cb in zip(tours, a, b, strict=True):
        pts = np.concatenate([e.xy_m for e in tour.elements])
        pa = ca.apply(pts) if ca else pts
        pb = cb.apply(pts) if cb else pts
        out.append(np.sqrt(np.sum((pa - pb) ** 2, axis=1).mean()))
    return np.array(out)


def test_run_equals_align_tours_and_the_joint_estimate(sessions) -> None:  # type: ignore[no-untyped-def]
    stats = align_region(sessions, DEFAULT_REGION, BLOCKS, warm_start=False, batch=5)
    tours, stored = _stored(sessions)
    assert stats["tours"] == 10 and stats["prepared"] == 10 and stats["blocks"] >= 16 and stats["converged"]
    assert stored == [_as_stored(c) for c in align_tours(tours, BLOCKS)]  # exactly
    joint = [_as_stored(c) for c in align_tours(tours, JOINT)]
    assert _rms_m(tours, stored, joint).max() < 1e-6
    assert sum(c is not None for c in stored) == stats["aligned"] >= 8


def test_a_warm_start_over_the_same_tours_keeps_their_corrections(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A nightly run over exactly the tours of the last full run estimates nothing: the stored
    corrections stand, bit for bit (running again from them moved every tour by solver noise).
    A new tour, or a cold start, runs the passes again, nothing prepared twice."""
    cold = align_region(sessions, DEFAULT_REGION, BLOCKS, warm_start=False)
    _, first = _stored(sessions)
    warm = align_region(sessions, DEFAULT_REGION, BLOCKS, warm_start=True)
    _, second = _stored(sessions)
    assert warm["prepared"] == 0 and warm["passes"] == 0 and warm["unchanged"] and cold["passes"] > 0
    assert second == first
    again = align_region(sessions, DEFAULT_REGION, BLOCKS, warm_start=False)  # the operator's --cold-start
    assert again["passes"] > 0 and again["prepared"] == 0
    write_tours_jsonl(
        simulate_tours(CITY, SimulatorConfig(route_length_m=(300.0, 500.0)), 1, seed=9), tmp_path / "n.jsonl"
    )
    ingest_file(sessions, tmp_path / "n.jsonl")
    grown = align_region(sessions, DEFAULT_REGION, BLOCKS, warm_start=True)
    assert grown["passes"] > 0 and grown["prepared"] == 1 and grown["warm_start"] and not grown.get("unchanged")


def test_a_retried_block_task_replaces_its_sums_and_a_stale_one_is_refused(sessions) -> None:  # type: ignore[no-untyped-def]
    plan = alignment.plan_alignment(sessions, DEFAULT_REGION, BLOCKS)
    assert plan is not None and len(plan.to_prepare) == 10
    alignment.prepare_tours(sessions, plan.run_id, plan.to_prepare)
    alignment.prepare_tours(sessions, plan.run_id, plan.to_prepare[:3])  # a retried batch
    keys = alignment.start_run(sessions, plan.run_id, warm_start=False)
    alignment.align_blocks(sessions, plan.run_id, 0, keys[:4])
    with pytest.raises(RuntimeError, match=f"4 of {len(keys)} blocks"):
        alignment.advance_run(sessions, plan.run_id)
    alignment.align_blocks(sessions, plan.run_id, 0, keys)  # the first four again
    step = alignment.advance_run(sessions, plan.run_id)
    assert step.reduction == 1 and not step.done
    with pytest.raises(RuntimeError, match="at pass 1, not 0"):
        alignment.align_blocks(sessions, plan.run_id, 0, keys[:1])


def test_config_without_blocks_is_refused(sessions) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="block_size_m"):
        alignment.plan_alignment(sessions, DEFAULT_REGION, JOINT)


def test_incremental_run_aligns_only_the_new_tours_against_the_others(sessions, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A refuse's alignment: the three new tours are estimated against the ten aligned ones
    held fixed, over only the blocks of the new tours: exactly ``align_tours(..., fixed=)``."""
    first = align_region(sessions, DEFAULT_REGION, BLOCKS, warm_start=False)
    _, before = _stored(sessions)
    write_tours_jsonl(
        simulate_tours(CITY, SimulatorConfig(route_length_m=(300.0, 500.0)), 3, seed=9), tmp_path / "new.jsonl"
    )
    ingest_file(sessions, tmp_path / "new.jsonl")
    stats = align_region(sessions, DEFAULT_REGION, BLOCKS, incremental=True)
    tours, after = _stored(sessions)
    old = {c.tour_id for c in before if c is not None}  # every one of the ten was aligned
    assert len(old) == 10
    assert stats["new_tours"] == 3 and stats["prepared"] == 3 and stats["blocks"] < first["blocks"]
    by_id = dict(zip([t.tour_id for t in tours], after, strict=True))
    assert [by_id[c.tour_id] for c in before if c is not None] == [c for c in before if c is not None]  # unmoved
    fixed = {tid: c for tid, c in by_id.items() if tid in old}
    expected = align_tours(tours, BLOCKS, fixed=fixed)
    new = [i for i, t in enumerate(tours) if t.tour_id not in old]
    assert len(new) == 3 and [after[i] for i in new] == [_as_stored(expected[i]) for i in new]
    assert all(after[i] is not None for i in new)
    again = align_region(sessions, DEFAULT_REGION, BLOCKS, incremental=True)
    assert again["new_tours"] == 0 and again["passes"] == 0  # nothing new: nothing to do

"""Partitioned alignment (``AlignmentConfig.block_size_m``) equals the joint estimate.

A small procedural city (300 m x 300 m, pipeline.sim.maps.procedural) driven by simulated tours
(pipeline.sim.simulate: GNSS bias, heading bias, drift, perception noise, ghosts), plus one long
tour (~2.2 km) that drives most streets more than once (a loop over many blocks). Blocks of
64 m, so every tour spans many blocks. Tolerance: the corrections, applied to each tour's own
element vertices, agree within 1 cm RMS (the issue's bound); only the order of float
summations differs, so they agree within 1e-6 m, and statuses and match counts are equal.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.align.blocks import (
    BlockPlan,
    BlockSamples,
    SampleChunk,
    _current_positions,
    assemble_block,
    block_cells,
    block_of_cell,
    block_round,
    correction_bound_m,
    plan_blocks,
    replan_blocks,
    split_into_cells,
    sum_block_sums,
)
from pipeline.align.codec import decode_chunk, decode_state, decode_sums, encode_chunk, encode_state, encode_sums
from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import STATUS_ALIGNED, STATUS_SINGLE_TOUR, STATUS_TOO_FEW_MATCHES, PoseCorrection
from pipeline.align.estimator import (
    GaugeTable,
    advance_alignment,
    align_tours,
    finish_alignment,
    prepare_tour,
    start_alignment,
)
from pipeline.align.model import TourParams, build_tour_model
from pipeline.align.samples import TourGauge, TourSamples, build_tour_samples
from pipeline.core.elements import FloatArray
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tours import WorldTour
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.routes import routes_covering
from pipeline.sim.simulate import simulate_tours

#: Small query subset and 150 m drift knots: fast, and long tours have several knots.
JOINT = AlignmentConfig(max_query_points_per_tour=400, drift_knot_spacing_m=150.0)
BLOCKS = replace(JOINT, block_size_m=64.0)


@pytest.fixture(scope="module")
def city_tours() -> list[WorldTour]:
    """~9 tours of 400-900 m and one of ~2.2 km (the loop) on a 300 m city, in its UTM CRS."""
    city = generate_city(CityConfig(seed=4, size_m=(300.0, 300.0)))
    sim = SimulatorConfig(route_length_m=(400.0, 900.0))
    tours = simulate_tours(city, sim, routes_covering(city, 3.0, sim), seed=4)
    tours += simulate_tours(city, replace(sim, route_length_m=(2200.0, 2200.0)), 1, seed=4, vehicle_prefix="loop")
    projector = Projector(city.crs)
    return [project_to_world(t, projector) for t in tours]


@pytest.fixture(scope="module")
def joint(city_tours: list[WorldTour]) -> list[PoseCorrection]:
    return align_tours(city_tours, JOINT)


def _rms_difference_m(tours: list[WorldTour], a: list[PoseCorrection], b: list[PoseCorrection]) -> FloatArray:
    """Per tour RMS distance (m) between its element vertices corrected by ``a`` and by ``b``."""
    out = []
    for tour, ca, cb in zip(tours, a, b, strict=True):
        pts = np.concatenate([e.xy_m for e in tour.elements]) if tour.elements else np.zeros((1, 2))
        out.append(np.sqrt((np.sum((ca.apply(pts) - cb.apply(pts)) ** 2, axis=1)).mean()))
    return np.array(out)


def _assert_equal(tours: list[WorldTour], a: list[PoseCorrection], b: list[PoseCorrection]) -> None:
    diff = _rms_difference_m(tours, a, b)
    assert np.sqrt((diff**2).mean()) < 0.01  # the bound: 1 cm RMS
    assert diff.max() < 1e-6, diff  # what is expected: float summation order only
    assert [c.status for c in a] == [c.status for c in b]
    assert [c.n_points for c in a] == [c.n_points for c in b]
    for ca, cb in zip(a, b, strict=True):
        for x, y in (
            (ca.residual_rms_before_m, cb.residual_rms_before_m),
            (ca.residual_rms_after_m, cb.residual_rms_after_m),
        ):
            assert (x is None) == (y is None) and (x is None or abs(x - y) < 1e-9)


def test_city_partitioned_equals_joint(city_tours: list[WorldTour], joint: list[PoseCorrection]) -> None:
    blocks = align_tours(city_tours, BLOCKS)
    _assert_equal(city_tours, joint, blocks)
    assert all(c.status == STATUS_ALIGNED for c in joint)
    assert not all(c.is_identity for c in joint)


def test_city_tours_span_many_blocks_and_one_loops(city_tours: list[WorldTour]) -> None:
    """The data exercise what the partition must handle: tours over many blocks, a loop."""
    samples = [build_tour_samples(t, build_tour_model(t, BLOCKS), BLOCKS) for t in city_tours]
    home_blocks = [len(np.unique(np.floor(s.xy / 64.0), axis=0)) for s in samples]
    assert min(home_blocks) >= 5, home_blocks
    loop = city_tours[-1].trajectory_xy_m
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(loop, axis=0).T))]
    pairs = cKDTree(loop).query_pairs(10.0, output_type="ndarray")
    assert s[-1] > 2000.0 and (np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) > 200.0).sum() >= 3  # passes twice
    plan = plan_blocks(samples, BLOCKS)
    assert len(plan) >= 16
    assert plan.largest_working_set < 0.5 * sum(len(x) for x in samples)


def _vector(c: PoseCorrection) -> FloatArray:
    return np.r_[c.dx_m, c.dy_m, c.dtheta_deg, np.ravel(c.drift_knots_dxy_m)]


def _shifted(tour: WorldTour, dxy_m: FloatArray, suffix: str) -> WorldTour:
    return WorldTour(
        tour.tour_id + suffix,
        tour.crs,
        [e.transformed(e.xy_m + dxy_m) for e in tour.elements],
        [f + dxy_m for f in tour.footprints_xy_m],
        tour.trajectory_xy_m + dxy_m,
    )


def test_two_disconnected_groups(city_tours: list[WorldTour]) -> None:
    """Two copies of a city 3 km apart: each group aligned on its own, blocks equal joint."""
    group = [city_tours[i] for i in (9, 1, 2, 5, 6)]  # the loop and four tours it overlaps
    tours = group + [_shifted(t, np.array([3000.0, 0.0]), "-far") for t in group]
    joint = align_tours(tours, JOINT)
    _assert_equal(tours, joint, align_tours(tours, BLOCKS))
    # the far copy is the same problem: the same parameters (tolerance 1e-6 m, 1e-6 deg)
    for n, f in zip(joint[:5], joint[5:], strict=True):
        np.testing.assert_allclose(_vector(f), _vector(n), atol=1e-6)
        assert n.status == f.status
    assert all(c.status == STATUS_ALIGNED for c in joint), [c.status for c in joint]


def test_single_tour_and_empty_tours(city_tours: list[WorldTour]) -> None:
    assert align_tours([], BLOCKS) == []
    (single,) = align_tours(city_tours[:1], BLOCKS)
    assert single.status == STATUS_SINGLE_TOUR and single.is_identity
    crs = city_tours[0].crs
    empty = [WorldTour("e1", crs, []), WorldTour("e2", crs, [], [], np.zeros((0, 2)))]
    assert [c.status for c in align_tours(empty, BLOCKS)] == [STATUS_TOO_FEW_MATCHES] * 2
    tours = [*city_tours[:4], *empty]
    joint = align_tours(tours, JOINT)
    _assert_equal(tours, joint, align_tours(tours, BLOCKS))
    assert [c.status for c in joint[4:]] == [STATUS_TOO_FEW_MATCHES] * 2 and all(c.is_identity for c in joint[4:])


def test_halo_widens_when_corrections_exceed_its_bound(
    city_tours: list[WorldTour], joint: list[PoseCorrection], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A halo bound far below the corrections: the rounds re-plan and still equal joint."""
    calls: list[float] = []
    real = replan_blocks

    def spy(plan: BlockPlan, config: AlignmentConfig, max_correction_m: float) -> BlockPlan:
        calls.append(max_correction_m)
        return real(plan, config, max_correction_m)

    monkeypatch.setattr("pipeline.align.estimator.replan_blocks", spy)  # the name align_tours calls
    blocks = align_tours(city_tours, replace(BLOCKS, max_correction_m=1e-4))
    assert calls and calls == sorted(calls)
    _assert_equal(city_tours, joint, blocks)


def test_correction_bound_covers_every_sample(city_tours: list[WorldTour], joint: list[PoseCorrection]) -> None:
    """The bound of the final parameters is at least every sample's actual move (1e-9 m)."""
    models = [build_tour_model(t, JOINT) for t in city_tours]
    samples = [build_tour_samples(t, m, JOINT) for t, m in zip(city_tours, models, strict=True)]
    params = TourParams.zeros(models)
    values = params.values.copy()
    for i, c in enumerate(joint):
        a = params.start[i]
        vec = np.r_[np.radians(c.dtheta_deg), c.dx_m, c.dy_m, np.ravel(c.drift_knots_dxy_m)]
        values[a : a + len(vec)] = vec
    params = replace(params, values=values)
    plan = plan_blocks(samples, JOINT)
    block = plan.block(0)
    xy, _ = _current_positions(block, params)
    moved = np.hypot(*(xy - block.xy).T).max()
    bound = correction_bound_m(params, np.array([s.lever_m for s in samples]))
    assert 0 < moved <= bound + 1e-9
    assert bound < JOINT.max_correction_m  # the default halo holds on this city


def test_plan_blocks_homes_and_halo() -> None:
    """Every query sample is home in exactly one block; a block's working set holds every sample
    within ``halo_m`` of it and nothing farther than the halo-grown square (brute force)."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-100.0, 300.0, (800, 2))
    n = len(xy)
    tour = TourSamples(
        xy,
        np.tile([1.0, 0.0], (n, 1)),
        xy.copy(),
        np.zeros(n, dtype=np.int64),
        np.ones(n),
        np.full(n, -1, dtype=np.int64),
        np.zeros(n),
        np.arange(n) % 3 == 0,
        np.zeros((1, 2), dtype=np.int64),
        np.array([n]),
        np.array([[float(n)]]),
        np.array([[float(n)]]),
        0.0,
    )
    config = AlignmentConfig(block_size_m=50.0, max_correction_m=2.0)
    plan = plan_blocks([tour], config)
    assert plan.halo_m == pytest.approx(config.max_match_m + 4.0)
    home_count = np.zeros(n, dtype=np.int64)
    for b in range(len(plan)):
        block = plan.block(b)
        lo = np.array(plan.keys[b]) * 50.0
        idx = plan.members[b]
        assert idx is not None
        home_count[idx[block.is_home]] += 1
        d = np.maximum(np.maximum(lo - xy, xy - (lo + 50.0)), 0.0)
        near = np.hypot(d[:, 0], d[:, 1]) <= plan.halo_m
        inside = np.all(d <= plan.halo_m, axis=1)
        assert set(np.flatnonzero(near)) <= set(idx.tolist()) <= set(np.flatnonzero(inside))
        assert np.all(np.diff(idx) > 0)  # tour-major (input) order
    is_query = tour.is_query
    assert (home_count[is_query] == 1).all()
    assert set(home_count[~is_query].tolist()) <= {0, 1}
    with pytest.raises(ValueError, match="block_size_m"):
        AlignmentConfig(block_size_m=0.0)


def _stored_chunks(
    samples: list[TourSamples], block_size_m: float
) -> dict[tuple[int, int], list[tuple[int, SampleChunk]]]:
    """Every tour's chunks through their stored bytes (pipeline.align.codec), by cell."""
    by_key: dict[tuple[int, int], list[tuple[int, SampleChunk]]] = {}
    for t, s in enumerate(samples):
        for chunk in split_into_cells(s, block_size_m):
            by_key.setdefault(chunk.key, []).append((t, decode_chunk(encode_chunk(chunk))))
    return by_key


def _near(by_key: dict, key: tuple[int, int], halo_m: float) -> list[tuple[int, SampleChunk]]:  # type: ignore[type-arg]
    """The chunks a block's task reads: those of :func:`block_cells`."""
    (x0, x1), (y0, y1) = block_cells(key, 64.0, halo_m)
    return [pair for ix in range(x0, x1 + 1) for iy in range(y0, y1 + 1) for pair in by_key.get((ix, iy), [])]


@pytest.mark.parametrize("max_correction_m", [3.0, 40.0])  # 40 m: a halo wider than the 64 m block
def test_blocks_assembled_from_stored_chunks_equal_the_plan(
    city_tours: list[WorldTour], max_correction_m: float
) -> None:
    """What a block's task reads (its and its neighbours' chunks) is exactly the plan's block."""
    samples = [build_tour_samples(t, build_tour_model(t, BLOCKS), BLOCKS) for t in city_tours]
    plan = plan_blocks(samples, BLOCKS, max_correction_m)
    by_key = _stored_chunks(samples, 64.0)
    query_keys = {block_of_cell(k) for k, pairs in by_key.items() if any(c.n_query for _, c in pairs)}
    assert set(plan.keys) == query_keys
    (x0, x1), _ = block_cells((0, 0), 64.0, plan.halo_m)
    assert x1 - x0 + 1 == (6 if max_correction_m == 3.0 else 16)  # 4 own 16 m cells, a ring of 1 or 6
    for b, key in enumerate(plan.keys):
        expected = plan.block(b)
        got = assemble_block(key, _near(by_key, key, plan.halo_m), 64.0, plan.halo_m)
        for name in BlockSamples.__slots__:
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)


def test_state_machine_over_stored_chunks_equals_align_tours(city_tours: list[WorldTour]) -> None:
    """The service's loop (state and sums through their bytes, blocks from chunks) reproduces
    ``align_tours`` with the same blocks exactly (same float operations in the same order)."""
    prepared = [prepare_tour(t, BLOCKS) for t in city_tours]
    models = [p.model for p in prepared]
    gauges = [TourGauge.of(p.samples) for p in prepared]
    gauge = GaugeTable.of(gauges)
    lever_m = np.array([g.lever_m for g in gauges])
    by_key = _stored_chunks([p.samples for p in prepared], 64.0)
    keys = sorted({block_of_cell(k) for k, pairs in by_key.items() if any(c.n_query for _, c in pairs)})
    state = start_alignment(models, BLOCKS)
    while True:
        state = decode_state(encode_state(state))
        r = state.request
        halo_m = r.halo_m(BLOCKS)
        sums = [
            decode_sums(
                encode_sums(
                    block_round(
                        assemble_block(k, _near(by_key, k, halo_m), 64.0, halo_m),
                        r.params,
                        BLOCKS,
                        r.scale_m,
                        r.previous,
                    )
                )
            )
            for k in keys
        ]
        totals = sum_block_sums(sums, r.params)
        state = advance_alignment(state, totals, gauge, lever_m, BLOCKS)
        if state.done:
            break
    got = finish_alignment([t.tour_id for t in city_tours], models, state, totals, BLOCKS)
    assert got == align_tours(city_tours, BLOCKS)

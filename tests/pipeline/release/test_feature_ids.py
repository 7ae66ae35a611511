"""Tests for pipeline.release.feature_ids: stable ids across releases (CRS metres)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import shapely

from pipeline.core.elements import Category, MapElement
from pipeline.core.tiles import TileKey
from pipeline.release.feature_ids import (
    MAX_ID_LENGTH,
    IdMatchConfig,
    assign_feature_ids,
    match_features,
    new_feature_id,
)
from pipeline.release.stitch import StitchedFeature

#: Large UTM-like coordinates, to catch precision problems.
ORIGIN = np.array([512_000.0, 5_401_000.0])


def el(cat: Category, *pts: tuple[float, float]) -> MapElement:
    return MapElement(cat, np.array(pts, dtype=np.float64) + ORIGIN)


def shifted(e: MapElement, dx: float, dy: float = 0.0) -> MapElement:
    return e.transformed(e.xy_m + [dx, dy])


def release() -> list[tuple[str, MapElement]]:
    t = np.linspace(0.0, 1.0, 30)
    arc = np.column_stack([150 * np.cos(t), 150 * np.sin(t)])
    return [
        ("div-a", el(Category.DIVIDER, (0.0, 0.0), (60.0, 0.0))),
        ("div-b", el(Category.DIVIDER, (0.0, 3.5), (60.0, 3.5))),
        ("bnd-a", MapElement(Category.BOUNDARY, arc + ORIGIN)),
        ("ped-a", el(Category.PED_CROSSING, (10.0, -6.0), (14.0, -6.0), (14.0, -1.0), (10.0, -1.0))),
    ]


def test_identical_release_keeps_every_id() -> None:
    prev = release()
    assert assign_feature_ids([e for _, e in prev], prev) == [fid for fid, _ in prev]


def test_shifted_line_keeps_its_id() -> None:
    prev = release()
    new = [e for _, e in prev]
    new[0] = shifted(new[0], 0.0, 0.3)
    assert assign_feature_ids(new, prev) == [fid for fid, _ in prev]


def test_new_line_gets_a_new_id_and_the_others_keep_theirs() -> None:
    prev = release()
    new = [e for fid, e in prev if fid != "div-b"] + [el(Category.DIVIDER, (0.0, 20.0), (60.0, 20.0))]
    ids = assign_feature_ids(new, prev)
    assert ids[:3] == ["div-a", "bnd-a", "ped-a"]
    assert re.fullmatch(r"[0-9a-f]{32}", ids[3]) and len(ids[3]) <= MAX_ID_LENGTH


def test_two_candidates_competing_for_one_id_the_closer_wins() -> None:
    prev = [("old", el(Category.DIVIDER, (0.0, 0.0), (40.0, 0.0)))]
    far = el(Category.DIVIDER, (0.0, 0.7), (40.0, 0.7))
    near = el(Category.DIVIDER, (0.0, 0.2), (40.0, 0.2))
    assert assign_feature_ids([far, near], prev)[1] == "old"
    assert assign_feature_ids([near, far], prev)[0] == "old"
    assert "old" not in (assign_feature_ids([far, near], prev)[0], assign_feature_ids([near, far], prev)[1])


def test_categories_never_match_across() -> None:
    prev = [("old", el(Category.DIVIDER, (0.0, 0.0), (40.0, 0.0)))]
    same_place = el(Category.BOUNDARY, (0.0, 0.0), (40.0, 0.0))
    assert match_features([same_place], prev) == [None]
    assert assign_feature_ids([same_place], prev) != ["old"]


def test_distance_length_and_iou_limits() -> None:
    prev = [
        ("line", el(Category.DIVIDER, (0.0, 0.0), (40.0, 0.0))),
        ("ped", el(Category.PED_CROSSING, (0.0, 10.0), (4.0, 10.0), (4.0, 15.0), (0.0, 15.0))),
    ]
    too_far = el(Category.DIVIDER, (0.0, 1.2), (40.0, 1.2))
    fragment = el(Category.DIVIDER, (0.0, 0.0), (15.0, 0.0))  # length ratio 0.375
    grown = el(Category.DIVIDER, (-30.0, 0.0), (60.0, 0.0))  # 2.25
    ped_shifted = el(Category.PED_CROSSING, (0.5, 10.0), (4.5, 10.0), (4.5, 15.0), (0.5, 15.0))  # IoU 0.78
    ped_far = el(Category.PED_CROSSING, (3.0, 10.0), (7.0, 10.0), (7.0, 15.0), (3.0, 15.0))  # IoU 0.14
    assert match_features([too_far, fragment, grown, ped_far], prev) == [None, None, None, None]
    assert match_features([ped_shifted], prev) == [1]
    assert match_features([el(Category.DIVIDER, (0.0, 0.8), (40.0, 0.8))], prev) == [0]


def test_new_ids_are_deterministic_unique_and_seeded() -> None:
    a = el(Category.DIVIDER, (0.0, 0.0), (40.0, 0.0))
    ids = assign_feature_ids([a, a], [])
    assert len(set(ids)) == 2 and ids == assign_feature_ids([a, a], [])
    assert ids[0] == new_feature_id(a)
    # floating-point noise below the rounding does not change the id
    assert new_feature_id(shifted(a, 1e-9)) == new_feature_id(a)
    assert new_feature_id(a, IdMatchConfig(release_seed="region-7")) != new_feature_id(a)
    # a new id never collides with a previous id that was not inherited
    prev = [(new_feature_id(a), el(Category.DIVIDER, (500.0, 0.0), (540.0, 0.0)))]
    assert assign_feature_ids([a], prev)[0] != prev[0][0]


def test_accepts_stitched_features_and_empty_input() -> None:
    prev = release()
    feats = [StitchedFeature(e, frozenset({TileKey("EPSG:32632", 0, 0)}), 1) for _, e in prev]
    assert assign_feature_ids(feats, prev) == [fid for fid, _ in prev]
    assert assign_feature_ids([], prev) == []
    assert assign_feature_ids([], []) == []


def test_degenerate_geometry_does_not_crash() -> None:
    prev = [("p", el(Category.DIVIDER, (0.0, 0.0), (0.0, 0.0)))]
    new = [
        el(Category.DIVIDER, (0.0, 0.0), (0.0, 0.0)),
        el(Category.PED_CROSSING, (0.0, 0.0), (1.0, 1.0), (0.0, 1.0), (1.0, 0.0)),  # bow tie
    ]
    ids = assign_feature_ids(new, prev)
    assert len(ids) == 2 and len(set(ids)) == 2


def test_invalid_input_is_rejected() -> None:
    e = el(Category.DIVIDER, (0.0, 0.0), (40.0, 0.0))
    with pytest.raises(ValueError, match="unique"):
        assign_feature_ids([e], [("x", e), ("x", e)])
    with pytest.raises(ValueError, match="characters"):
        assign_feature_ids([e], [("x" * 41, e)])
    with pytest.raises(ValueError):
        IdMatchConfig(length_ratio=(2.0, 3.0))
    with pytest.raises(ValueError):
        IdMatchConfig(min_iou=1.0)


def test_many_features_stay_fast_and_one_to_one() -> None:
    """A release of 2000 parallel lines 3.5 m apart, all jittered by 0.1 m: every id kept."""
    y = np.arange(2000) * 3.5
    prev = [(f"f{i}", el(Category.DIVIDER, (0.0, yi), (50.0, yi))) for i, yi in enumerate(y)]
    rng = np.random.default_rng(0)
    new = [shifted(e, *rng.uniform(-0.1, 0.1, 2)) for _, e in prev]
    assert assign_feature_ids(new, prev) == [fid for fid, _ in prev]


def test_a_feature_that_kept_its_id_keeps_its_geometry_within_the_tolerance() -> None:
    import shapely

    from pipeline.release.feature_ids import keep_unchanged_geometry

    previous = release()
    key = TileKey("EPSG:32632", 0, 0)
    # re-fused: 0.2 m off (noise), 0.8 m off (moved), 0.2 m off inside a changed place, and new
    fresh = [
        StitchedFeature(shifted(previous[0][1], 0.0, 0.2).with_evidence(0.9, 5, 7), frozenset({key}), 1),
        StitchedFeature(shifted(previous[1][1], 0.0, 0.8), frozenset({key}), 1),
        StitchedFeature(shifted(previous[3][1], 0.2), frozenset({key}), 1),
        StitchedFeature(el(Category.DIVIDER, (0.0, 40.0), (60.0, 40.0)), frozenset({key}), 1),
    ]
    ids = ["div-a", "div-b", "ped-a", "new"]
    changed = shapely.box(*(ORIGIN + [9.0, -7.0]), *(ORIGIN + [15.0, 0.0]))
    out = keep_unchanged_geometry(ids, fresh, previous, changed)
    np.testing.assert_array_equal(out[0].element.xy_m, previous[0][1].xy_m)  # kept, bit for bit
    assert out[0].element.score == pytest.approx(0.9)  # the evidence is the new one
    for i in (1, 2, 3):
        assert out[i] is fresh[i]
    assert keep_unchanged_geometry(ids, fresh, previous, None, IdMatchConfig(keep_geometry_within_m=0.0)) == fresh


def _stitched(*elements: MapElement) -> list[StitchedFeature]:
    key = TileKey("EPSG:32632", 0, 0)
    return [StitchedFeature(e.with_evidence(0.8, 6, 9), frozenset({key}), 1) for e in elements]


def test_a_split_and_a_merge_of_unchanged_lines_are_undone() -> None:
    from pipeline.release.feature_ids import suppress_reshuffles

    previous = release()
    # div-a re-fused in two pieces (0.1 m off, its ends 1 m short); div-b unchanged
    split = _stitched(
        el(Category.DIVIDER, (1.0, 0.1), (30.0, 0.1)),
        el(Category.DIVIDER, (31.0, 0.1), (59.0, 0.1)),
        previous[1][1],
    )
    out = suppress_reshuffles(split, previous)
    assert len(out) == 2
    np.testing.assert_array_equal(out[0].element.xy_m, previous[0][1].xy_m)  # the parent's line
    assert out[0].element.score == pytest.approx(0.8) and out[0].element.n_tours == 6  # new evidence
    assert assign_feature_ids(out, previous)[:2] == ["div-a", "div-b"]
    # the other way round: a parent in two pieces, fused as one line, stays two pieces
    pieces = [
        ("a1", el(Category.DIVIDER, (0.0, 0.0), (30.0, 0.0))),
        ("a2", el(Category.DIVIDER, (30.5, 0.0), (60.0, 0.0))),
    ]
    merged = suppress_reshuffles(_stitched(el(Category.DIVIDER, (0.0, 0.2), (60.0, 0.2))), pieces)
    assert [f.element.xy_m.tolist() for f in merged] == [e.xy_m.tolist() for _, e in pieces]


def test_a_reshuffle_that_moved_or_met_a_change_is_published() -> None:
    from pipeline.release.feature_ids import suppress_reshuffles

    previous = release()
    moved = _stitched(el(Category.DIVIDER, (0.0, 0.8), (30.0, 0.8)), el(Category.DIVIDER, (31.0, 0.8), (60.0, 0.8)))
    assert suppress_reshuffles(moved, previous) == moved  # 0.8 m away: more than the tolerance
    grown = _stitched(el(Category.DIVIDER, (0.0, 0.1), (30.0, 0.1)), el(Category.DIVIDER, (31.0, 0.1), (66.0, 0.1)))
    assert suppress_reshuffles(grown, previous) == grown  # 6 m longer: more than the ends' 2 m
    split = _stitched(el(Category.DIVIDER, (0.0, 0.1), (30.0, 0.1)), el(Category.DIVIDER, (31.0, 0.1), (60.0, 0.1)))
    changed = shapely.box(*(ORIGIN + [40.0, -1.0]), *(ORIGIN + [45.0, 1.0]))
    assert suppress_reshuffles(split, previous, changed) == split  # the world changed there
    assert suppress_reshuffles(split, previous, None, IdMatchConfig(keep_geometry_within_m=0.0)) == split


def test_line_ends_within_the_tolerance_keep_the_geometry() -> None:
    from pipeline.release.feature_ids import keep_unchanged_geometry

    previous = release()[:1]
    shorter = _stitched(el(Category.DIVIDER, (1.5, 0.1), (58.5, 0.1)))  # ends 1.5 m short
    (kept,) = keep_unchanged_geometry(["div-a"], shorter, previous)
    np.testing.assert_array_equal(kept.element.xy_m, previous[0][1].xy_m)
    strict = IdMatchConfig(keep_ends_within_m=0.0)
    assert keep_unchanged_geometry(["div-a"], shorter, previous, None, strict) == shorter

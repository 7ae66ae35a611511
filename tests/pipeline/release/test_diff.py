"""Tests for pipeline.release.diff: what changed between two releases, by feature id (CRS metres)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement
from pipeline.release.diff import MovedFeature, ReleaseDiff, diff_releases, format_diff

#: Large UTM-like coordinates, to catch precision problems.
UTM_ORIGIN_M = np.array([498_000.0, 5_402_500.0])
#: Tolerance on reported displacements (segmentized Hausdorff: exact to tolerance_m / 4), metres.
DISPLACEMENT_TOL_M = 0.01


def feature(cat: Category, xy_m: list[tuple[float, float]]) -> MapElement:
    return MapElement(cat, np.asarray(xy_m, dtype=np.float64) + UTM_ORIGIN_M)


def moved_by(e: MapElement, dx_m: float, dy_m: float = 0.0) -> MapElement:
    return e.transformed(e.xy_m + [dx_m, dy_m])


@pytest.fixture()
def release_a() -> list[tuple[str, MapElement]]:
    return [
        ("div-1", feature(Category.DIVIDER, [(0.0, 0.0), (30.0, 0.0), (60.0, 2.0)])),
        ("div-2", feature(Category.DIVIDER, [(0.0, 3.5), (60.0, 3.5)])),
        ("bnd-1", feature(Category.BOUNDARY, [(0.0, -7.0), (25.0, -7.5), (60.0, -7.0)])),
        ("ped-1", feature(Category.PED_CROSSING, [(10.0, -6.0), (14.0, -6.0), (14.0, -1.0), (10.0, -1.0)])),
    ]


def test_identical_releases_are_unchanged(release_a: list[tuple[str, MapElement]]) -> None:
    diff = diff_releases(release_a, list(release_a))
    assert diff.unchanged == ("bnd-1", "div-1", "div-2", "ped-1") and not diff.has_changes
    assert diff.added == diff.removed == diff.moved == ()
    assert diff.max_displacement_m == 0.0


def test_shifted_line_is_moved_by_its_displacement(release_a: list[tuple[str, MapElement]]) -> None:
    b = [(fid, moved_by(e, 0.0, 0.3) if fid == "div-1" else e) for fid, e in release_a]
    diff = diff_releases(release_a, b)
    assert [m.feature_id for m in diff.moved] == ["div-1"]
    assert diff.moved[0].max_displacement_m == pytest.approx(0.3, abs=DISPLACEMENT_TOL_M)
    assert diff.max_displacement_m == diff.moved[0].max_displacement_m
    assert len(diff.unchanged) == 3
    text = format_diff(diff)
    assert "1 moved (max 0.30 m)" in text and "div-1 (0.30 m)" in text


def test_crossing_is_compared_by_its_closed_outline(release_a: list[tuple[str, MapElement]]) -> None:
    """Moving one corner of a 4 m x 5 m crossing 1 m along its short side: the old corner is
    5 / sqrt(26) m from the new outline (its slanted edge), although the polygon still covers most
    of itself."""
    ped = dict(release_a)["ped-1"]
    xy = ped.xy_m.copy()
    xy[2] -= [1.0, 0.0]
    b = [(fid, ped.transformed(xy) if fid == "ped-1" else e) for fid, e in release_a]
    (moved,) = diff_releases(release_a, b).moved
    assert moved == MovedFeature("ped-1", Category.PED_CROSSING, pytest.approx(5.0 / 26**0.5, abs=DISPLACEMENT_TOL_M))


def test_moved_features_are_sorted_by_displacement_then_id(release_a: list[tuple[str, MapElement]]) -> None:
    shift_m = {"div-1": 0.2, "div-2": 0.5, "bnd-1": 0.2}
    b = [(fid, moved_by(e, 0.0, shift_m.get(fid, 0.0))) for fid, e in release_a]
    diff = diff_releases(release_a, b)
    assert [m.feature_id for m in diff.moved] == ["div-2", "bnd-1", "div-1"]
    assert diff.unchanged == ("ped-1",)


def test_sub_tolerance_jitter_is_unchanged(release_a: list[tuple[str, MapElement]]) -> None:
    b = [(fid, moved_by(e, 0.02)) for fid, e in release_a]
    diff = diff_releases(release_a, b, tolerance_m=0.05)
    assert not diff.has_changes and len(diff.unchanged) == 4
    assert diff_releases(release_a, b, tolerance_m=0.0).moved != ()


def test_added_removed_and_category_change(release_a: list[tuple[str, MapElement]]) -> None:
    b = [(fid, e) for fid, e in release_a if fid != "div-2"]
    b.append(("div-3", feature(Category.DIVIDER, [(0.0, 20.0), (60.0, 20.0)])))
    b = [(fid, MapElement(Category.BOUNDARY, e.xy_m) if fid == "div-1" else e) for fid, e in b]
    diff = diff_releases(release_a, b)
    assert diff.added == ("div-3",) and diff.removed == ("div-2",)
    assert diff.moved == (MovedFeature("div-1", Category.BOUNDARY, pytest.approx(0.0, abs=1e-6), True),)
    text = format_diff(diff)
    assert text.startswith("1 added, 1 removed, 1 moved (max 0.00 m), 2 unchanged")
    assert "removed: div-2" in text and "div-1 (0.00 m, category changed)" in text


def test_empty_releases_and_degenerate_geometry() -> None:
    point = feature(Category.DIVIDER, [(5.0, 5.0)])
    empty = MapElement(Category.DIVIDER, np.zeros((0, 2)))
    assert format_diff(diff_releases([], [])) == "0 added, 0 removed, 0 moved (max 0.00 m), 0 unchanged"
    assert diff_releases([], [("p", point)]).added == ("p",)
    diff = diff_releases([("p", point), ("e", empty)], [("p", moved_by(point, 3.0, 4.0)), ("e", empty)])
    assert diff.moved[0].feature_id == "p"
    assert diff.moved[0].max_displacement_m == pytest.approx(5.0, abs=DISPLACEMENT_TOL_M)
    assert diff.unchanged == ("e",)


def test_format_lists_at_most_max_listed_ids() -> None:
    diff = ReleaseDiff(added=tuple(f"f{i:02d}" for i in range(12)), removed=(), moved=(), unchanged=())
    text = format_diff(diff, max_listed=3)
    assert text.splitlines()[1] == "  added: f00, f01, f02, ... (+9)"


def test_invalid_input_is_rejected(release_a: list[tuple[str, MapElement]]) -> None:
    e = release_a[0][1]
    with pytest.raises(ValueError, match="unique"):
        diff_releases([("x", e), ("x", e)], [])
    with pytest.raises(ValueError, match="characters"):
        diff_releases([], [("x" * 41, e)])
    with pytest.raises(ValueError):
        diff_releases([], [], tolerance_m=-1.0)


def test_streamed_diff_equals_the_list_diff_across_batch_boundaries() -> None:
    """A merge of two id-sorted streams, geometries compared 3 pairs at a time, gives the same
    diff as the lists (random releases: shared, added, removed, moved and recategorised ids)."""
    from pipeline.release.diff import diff_release_streams

    rng = np.random.default_rng(5)

    def line(i: int, dx: float = 0.0) -> MapElement:
        return MapElement(Category.DIVIDER, np.array([[i, 0.0], [i + 5.0, 1.0]]) + [dx, 0.0])

    a = [(f"f{i:03d}", line(i)) for i in range(40) if i % 7]
    b = [(f"f{i:03d}", line(i, float(rng.choice([0.0, 0.01, 0.5])))) for i in range(5, 45) if i % 5]
    b[3] = (b[3][0], MapElement(Category.BOUNDARY, b[3][1].xy_m))
    streamed = diff_release_streams(a, b, batch=3)
    assert streamed == diff_releases(list(reversed(a)), b)
    assert streamed.added and streamed.removed and streamed.moved and streamed.unchanged
    with pytest.raises(ValueError, match="not strictly increasing"):
        diff_release_streams(list(reversed(a)), b)
    with pytest.raises(ValueError, match="not strictly increasing"):
        diff_release_streams(a, [b[0], b[0]])

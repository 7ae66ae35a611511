"""Which decision a listed change carries and when a rejected change comes back (plain functions)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest
import shapely

from pipeline.release.changes import ChangeRow
from pipeline.release.publish import FeatureRow
from pipeline.release.reviews import (
    ChangeIdentity,
    Decision,
    Review,
    ReviewIndex,
    check_review_text,
    honour_rejections,
    is_listed,
    standing_rejections,
)

T0 = datetime(2026, 12, 1, tzinfo=UTC)


def _row(n_after: int, x_m: float = 0.0) -> ChangeRow:
    ring = shapely.to_wkb(shapely.box(x_m, 0.0, x_m + 4.0, 4.0))
    return ChangeRow(3, "ped_crossing", "removed", 1, 2, ring, 10, 5, 12, n_after, 14.0, 20.0)


def _review(decision: Decision, n_after: int, minutes: int = 0, x_m: float = 0.0) -> Review:
    row = _row(n_after, x_m)
    t = T0 + timedelta(minutes=minutes)
    return Review(ChangeIdentity.of(row), decision, "m", "", 3, n_after, t, row.outline_wkb)


def test_a_rejected_change_comes_back_only_with_as_much_new_evidence_as_it_had() -> None:
    rejected = _review(Decision.REJECTED, 10)
    assert not is_listed(_row(10), rejected) and not is_listed(_row(19), rejected)
    assert is_listed(_row(20), rejected)
    assert is_listed(_row(10), None) and is_listed(_row(10), _review(Decision.CONFIRMED, 10))


def test_the_latest_decision_on_the_same_place_counts() -> None:
    first, second = _review(Decision.REJECTED, 10, 0), _review(Decision.CONFIRMED, 12, 5)
    elsewhere = _review(Decision.REJECTED, 10, 9, x_m=20.0)  # same tile, class and kind, another place
    index = ReviewIndex([second, elsewhere, first])
    assert index.review_of(_row(12, x_m=1.0)) == second
    assert index.review_of(_row(12, x_m=21.0)) == elsewhere
    assert index.review_of(_row(12, x_m=10.0)) is None


@pytest.mark.parametrize(
    ("who", "comment"), [("", "x"), ("a\tb", ""), ("a" * 101, ""), ("m", "\x00"), ("m", "c" * 2001)]
)
def test_names_and_comments_are_checked(who: str, comment: str) -> None:
    with pytest.raises(ValueError):
        check_review_text(who, comment)
    check_review_text("mapper", "two\nlines")


def _feature(feature_id: str, geom: shapely.Geometry, category: str = "ped_crossing") -> FeatureRow:
    x0, y0, x1, y1 = shapely.bounds(geom).tolist()
    return FeatureRow(feature_id, category, shapely.to_wkb(geom), 0, 0, 5, 0.9, x0, y0, x1, y1, 8)


def test_only_rejections_not_listed_again_stand() -> None:
    index = ReviewIndex([_review(Decision.REJECTED, 10)])
    assert standing_rejections([_row(12), _row(25)], index) == [_row(12)]  # 25 >= 2 x 10: listed again
    assert standing_rejections([_row(12)], ReviewIndex([])) == [] and standing_rejections([_row(12)], None) == []
    assert standing_rejections([_row(12)], ReviewIndex([_review(Decision.CONFIRMED, 10)])) == []


def test_a_rejection_keeps_the_earlier_features_there_and_drops_what_was_drawn_anew() -> None:
    """The change's outline is the box (0, 0)-(4, 4); tolerances: the 50 % share and 2 m margin."""
    old_crossing = _feature("old", shapely.box(0.5, 0.5, 3.5, 3.5))
    old_line = _feature("line", shapely.LineString([(0, 1), (4, 1)]), "divider")  # another class: untouched
    far = _feature("far", shapely.box(30, 0, 33, 3))
    new_here = _feature("new", shapely.box(1, 1, 3, 3))  # drawn anew at the rejected place: dropped
    new_edge = _feature("edge", shapely.box(4.5, 0, 14.5, 4))  # 15 % at the place: stays
    rows = [new_here, new_edge, far]
    out = honour_rejections(rows, [old_crossing, old_line, far], [_row(12)])
    assert [r.feature_id for r in out] == ["edge", "far", "old"]
    assert out[-1] == old_crossing  # as it was: id, geometry, counts
    # a row of the same id already in the release, here or elsewhere (held), is not added twice
    assert [r.feature_id for r in honour_rejections([old_crossing], [old_crossing], [_row(12)])] == ["old"]
    assert honour_rejections([], [old_crossing], [_row(12)], held_ids={"old"}) == []
    # the parent's row of an id comes before an earlier release's
    moved = _feature("old", shapely.box(0.6, 0.5, 3.6, 3.5))
    assert honour_rejections([], [moved, old_crossing], [_row(12)]) == [moved]
    # redrawn at the place under its id (a rejected move): back to the earlier geometry
    assert honour_rejections([moved, far], [old_crossing], [_row(12)]) == [old_crossing, far]
    assert honour_rejections(rows, [old_crossing], []) == rows  # nothing rejected: nothing changes

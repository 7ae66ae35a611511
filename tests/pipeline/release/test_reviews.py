"""Which decision a listed change carries and when a rejected change comes back (plain functions)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest
import shapely

from pipeline.release.changes import ChangeRow
from pipeline.release.reviews import (
    ChangeIdentity,
    Decision,
    Review,
    ReviewIndex,
    check_review_text,
    is_listed,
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

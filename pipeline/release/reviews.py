"""Mappers' decisions on detected changes: which decision a listed change carries, and whether a
rejected change is listed again.

A change of the world is known across releases by its identity (:class:`ChangeIdentity`: the
release that first listed it, its tile, class and kind; :mod:`pipeline.release.changes` carries
the first release over while the change stays listed) and its place: a decision applies to a
change of the same identity whose outline meets the outline the mapper decided on (two changes of
one kind and class in a tile are told apart by where they are). The latest such decision counts.
A **confirmed** change is shown as confirmed in every later release. A **rejected** change (the
mapper says the world did not change there) is not listed again until the evidence that arrived
after the decision alone is as strong as the evidence the mapper rejected: at least as many
post-change tours again (``n_after >= 2 x`` the count at the decision). Fewer new tours than that
would not have raised the alarm on their own.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime
from enum import StrEnum

import shapely

from pipeline.release.changes import ChangeRow

#: Longest reviewer name and comment accepted (characters).
MAX_REVIEWER_LENGTH = 100
MAX_COMMENT_LENGTH = 2000


class Decision(StrEnum):
    CONFIRMED = "confirmed"
    REJECTED = "rejected"


@dataclass(frozen=True, slots=True)
class ChangeIdentity:
    """What names one change across releases."""

    first_release_id: int
    tile_ix: int
    tile_iy: int
    category: str
    kind: str

    @classmethod
    def of(cls, row: ChangeRow) -> ChangeIdentity:
        return cls(row.first_release_id, row.tile_ix, row.tile_iy, row.category, row.kind)


@dataclass(frozen=True, slots=True)
class Review:
    """One decision (a ``change_reviews`` row)."""

    identity: ChangeIdentity
    decision: Decision
    reviewer: str
    comment: str
    release_id: int
    n_after: int
    decided_at: datetime
    outline_wkb: bytes


class ReviewIndex:
    """Decisions by change identity, each identity's newest first."""

    def __init__(self, reviews: Iterable[Review]) -> None:
        self._by_identity: dict[ChangeIdentity, list[Review]] = {}
        for r in sorted(reviews, key=lambda r: r.decided_at, reverse=True):
            self._by_identity.setdefault(r.identity, []).append(r)

    def review_of(self, change: ChangeRow) -> Review | None:
        """The decision that counts for ``change``: the newest of its identity whose outline
        meets the change's."""
        outline = change.outline
        for r in self._by_identity.get(ChangeIdentity.of(change), []):
            if shapely.intersects(shapely.from_wkb(r.outline_wkb), outline):
                return r
        return None


def is_listed(change: ChangeRow, review: Review | None) -> bool:
    """Whether the change is listed (module docstring): every change but a rejected one without
    as much new evidence since the decision as before it."""
    if review is None or review.decision is Decision.CONFIRMED:
        return True
    return change.n_after >= 2 * max(review.n_after, 1)


def check_review_text(reviewer: str, comment: str) -> None:
    """Refuse a reviewer name or comment that is empty (name), too long, or has control characters
    other than newlines in a comment."""
    if not reviewer.strip():
        raise ValueError("a decision needs the reviewer's name")
    if len(reviewer) > MAX_REVIEWER_LENGTH or len(comment) > MAX_COMMENT_LENGTH:
        raise ValueError(f"reviewer at most {MAX_REVIEWER_LENGTH} characters, comment at most {MAX_COMMENT_LENGTH}")
    if not reviewer.isprintable() or any(not (c.isprintable() or c == "\n") for c in comment):
        raise ValueError("reviewer and comment must be printable text")

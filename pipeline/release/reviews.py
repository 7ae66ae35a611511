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

**A rejection keeps the map before the change** (:func:`honour_rejections`): while a rejected
change is not listed again, the release draws the place as it was drawn before the change was
first listed. The change test still finds the change each night (the tours disagree with the old
world), and the fusion still sees what the tours show; the release overrides it where the mapper
said the world did not change: the earlier features of the class that meet the change's outline
stay as they were (same id, geometry and counts: the parent's, or the release's before the change
was first listed, which the release that listed it had already drawn the changed way), a feature
the fusion redrew there (a rejected move) goes back to its earlier geometry, and features of the
class that the fusion drew there anew are left out. The geometry keeping
(:mod:`pipeline.release.feature_ids`) does not treat the place as changed either.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from enum import StrEnum
from typing import TYPE_CHECKING

import shapely

from pipeline.release.changes import ChangeRow

if TYPE_CHECKING:
    from pipeline.release.publish import FeatureRow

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


def standing_rejections(changes: Iterable[ChangeRow], reviews: ReviewIndex | None) -> list[ChangeRow]:
    """The changes of a release that a mapper rejected and that are not listed again
    (:func:`is_listed`): where the release keeps its parent's map."""
    if reviews is None:
        return []
    return [c for c in changes if not is_listed(c, review := reviews.review_of(c)) and review is not None]


#: A fresh feature lies "at" a rejected change when at least this share of it (length, or area
#: for a crossing) is within the change's outline grown by :data:`REJECTION_MARGIN_M`.
REJECTION_SHARE = 0.5
#: How far around a rejected change's outline the parent's map is kept, metres (the changed
#: area's margin, :func:`pipeline.release.changes.changed_area`).
REJECTION_MARGIN_M = 2.0


def honour_rejections(
    rows: Sequence[FeatureRow],
    earlier: Sequence[FeatureRow],
    rejected: Sequence[ChangeRow],
    held_ids: Collection[str] = (),
) -> list[FeatureRow]:
    """``rows`` (a release's or an area's) with the earlier map kept at each rejected change
    (module docstring). ``earlier``: the parent's rows, then those of the releases before the
    changes (the first row of each id counts). A row of a rejected change's class that lies at it
    (:data:`REJECTION_SHARE` of it within the outline grown by :data:`REJECTION_MARGIN_M`) is
    replaced by the earlier row of its id, or dropped when it has none (drawn anew); then the
    earlier rows of that class that meet the outline and are neither in the result nor in
    ``held_ids`` (rows the release already holds elsewhere) are added, as they were."""
    if not rejected:
        return list(rows)
    before: dict[str, FeatureRow] = {}
    for r in earlier:
        before.setdefault(r.feature_id, r)
    places = [(c.category, c.outline, shapely.buffer(c.outline, REJECTION_MARGIN_M)) for c in rejected]

    def lies_at_a_rejection(row: FeatureRow) -> bool:
        geom = shapely.from_wkb(row.geometry_wkb)
        size = shapely.area if row.category == "ped_crossing" else shapely.length
        total = float(size(geom))
        return any(
            category == row.category
            and total > 0
            and float(size(shapely.intersection(geom, grown))) >= REJECTION_SHARE * total
            for category, _, grown in places
        )

    kept: list[FeatureRow] = []
    for r in rows:
        if not lies_at_a_rejection(r):
            kept.append(r)
        elif r.feature_id in before:
            kept.append(before[r.feature_id])  # redrawn there: the earlier version
    present = {r.feature_id for r in kept} | set(held_ids)
    carried = [
        p
        for p in before.values()
        if p.feature_id not in present
        and any(
            category == p.category and shapely.intersects(shapely.from_wkb(p.geometry_wkb), outline)
            for category, outline, _ in places
        )
    ]
    return [*kept, *carried]


def check_review_text(reviewer: str, comment: str) -> None:
    """Refuse a reviewer name or comment that is empty (name), too long, or has control characters
    other than newlines in a comment."""
    if not reviewer.strip():
        raise ValueError("a decision needs the reviewer's name")
    if len(reviewer) > MAX_REVIEWER_LENGTH or len(comment) > MAX_COMMENT_LENGTH:
        raise ValueError(f"reviewer at most {MAX_REVIEWER_LENGTH} characters, comment at most {MAX_COMMENT_LENGTH}")
    if not reviewer.isprintable() or any(not (c.isprintable() or c == "\n") for c in comment):
        raise ValueError("reviewer and comment must be printable text")

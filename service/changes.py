"""Detected changes of the world as mappers see them: listed with their decisions, confirmed or
rejected (:mod:`pipeline.release.reviews`). The CLI (``gnmap changes``), the review page and the
release flow's dashboard table read them here."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from pipeline.core.projection import Projector
from pipeline.core.tours import utc_text
from pipeline.export.changes import change_features
from pipeline.release.changes import ChangeRow
from pipeline.release.reviews import ChangeIdentity, Decision, Review, ReviewIndex, check_review_text, is_listed


@dataclass(frozen=True, slots=True)
class ListedChange:
    """A change of a release with the decision that counts for it (None: open).

    Attributes:
        change_id: its ``map_changes`` row in this release (what ``confirm`` / ``reject`` take).
        row: the change.
        review: the latest decision on it, in this or an earlier release.
        lon_deg, lat_deg: the centre of its outline.
    """

    change_id: int
    row: ChangeRow
    review: Review | None
    lon_deg: float
    lat_deg: float

    @property
    def status(self) -> str:
        return "open" if self.review is None else self.review.decision.value

    def as_dict(self) -> dict[str, object]:
        r = self.row
        out: dict[str, object] = {
            "id": self.change_id,
            "category": r.category,
            "kind": r.kind,
            "since": utc_text(r.since_ns),
            "last_before": utc_text(r.before_ns),
            "lon_deg": round(self.lon_deg, 6),
            "lat_deg": round(self.lat_deg, 6),
            "tours_before": r.n_before,
            "tours_after": r.n_after,
            "first_release": r.first_release_id,
            "status": self.status,
        }
        if self.review is not None:
            out |= {
                "reviewer": self.review.reviewer,
                "decided_at": self.review.decided_at.isoformat(timespec="seconds"),
                "decided_on_release": self.review.release_id,
                "comment": self.review.comment,
            }
        return out


def _listed(session: Session, release_id: int, *, include_hidden: bool) -> list[ListedChange]:
    release = q.get_release(session, release_id)
    if release is None:
        raise ValueError(f"no release {release_id}")
    reviews = ReviewIndex(q.reviews_of_region(session, release.region_id))
    projector = Projector(release.crs)
    out = []
    for change_id, row in q.changes_with_ids(session, release_id):
        review = reviews.review_of(row)
        if review is not None and not include_hidden and not is_listed(row, review):
            continue
        if review is not None and review.decision is Decision.REJECTED and is_listed(row, review):
            review = None  # new evidence since the rejection: open again
        lon, lat = projector.lonlat_from_xy_m(row.outline_xy_m.mean(axis=0, keepdims=True))[0]
        out.append(ListedChange(change_id, row, review, float(lon), float(lat)))
    return out


def list_changes(
    sessions: sessionmaker[Session], release_id: int, *, include_hidden: bool = False
) -> list[ListedChange]:
    """A release's changes with their decisions; a rejected change without new evidence since the
    decision is left out unless ``include_hidden``."""
    with sessions() as session:
        return _listed(session, release_id, include_hidden=include_hidden)


def review_change(
    sessions: sessionmaker[Session], change_id: int, decision: Decision, reviewer: str, comment: str = ""
) -> ListedChange:
    """Store a mapper's decision on the change ``change_id`` (a ``map_changes`` row of any release
    of its region) and return the change as listed after it. ``ValueError``: no such change, or a
    name or comment that is empty (name), too long or not printable."""
    check_review_text(reviewer, comment)
    with sessions.begin() as session:
        change = q.get_change(session, change_id)
        if change is None:
            raise ValueError(f"no change {change_id} (`gnmap changes list` shows the latest release's)")
        release = q.get_release(session, change.release_id)
        assert release is not None
        identity = ChangeIdentity(change.first_release_id, change.tile_ix, change.tile_iy, change.category, change.kind)
        review = Review(
            identity, decision, reviewer, comment, release.id, change.n_after, datetime.now(UTC), change.outline_wkb
        )
        q.add_review(session, release.region_id, review)
        # the decision changes what the next release draws there (a rejection keeps the map before
        # the change: pipeline.release.reviews): the change's tile is published again by the next refuse
        q.mark_dirty(
            session, [t.id for t in q.tiles_by_keys(session, release.region_id, [(change.tile_ix, change.tile_iy)])]
        )
        (listed,) = [c for c in _listed(session, release.id, include_hidden=True) if c.change_id == change_id]
        return listed


def changes_geojson(sessions: sessionmaker[Session], release_id: int) -> dict[str, Any]:
    """The release's changes as the review page shows them: the exported layer's features
    (:func:`pipeline.export.changes.change_features`) with each change's id and decision, the
    rejected ones without new evidence included (drawn apart)."""
    listed = list_changes(sessions, release_id, include_hidden=True)
    with sessions() as session:
        release = q.get_release(session, release_id)
        assert release is not None
        crs = release.crs
    collection = change_features([c.row for c in listed], Projector(crs), release_id)
    for feature, c in zip(collection["features"], listed, strict=True):
        d = c.as_dict()
        feature["properties"] |= {k: d[k] for k in ("id", "status", "reviewer", "decided_at", "comment") if k in d}
    return collection


def open_changes(sessions: sessionmaker[Session], release_id: int) -> list[ListedChange]:
    """The release's changes no mapper has decided on yet."""
    return [c for c in list_changes(sessions, release_id) if c.review is None]

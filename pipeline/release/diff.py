"""The difference of two map releases, by stable feature id (:mod:`pipeline.release.feature_ids`).

:func:`diff_releases` sorts the ids into ``added`` / ``removed`` / ``moved`` (same id, geometry
changed by more than a tolerance: the Hausdorff distance, i.e. the largest displacement) /
``unchanged``; :func:`format_diff` prints it for ``gnmap diff``. Frame: every geometry is in the
region's metric CRS (metres).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import shapely

from pipeline.core.elements import Category, FloatArray, MapElement
from pipeline.release.feature_ids import check_feature_ids


@dataclass(frozen=True, slots=True)
class MovedFeature:
    """A feature present in both releases whose geometry changed.

    Attributes:
        feature_id: its id.
        category: its category in the newer release.
        max_displacement_m: Hausdorff distance between the two geometries, metres.
        category_changed: the category differs between the releases (should not happen with
            :func:`assign_feature_ids`, which never matches across categories).
    """

    feature_id: str
    category: Category
    max_displacement_m: float
    category_changed: bool = False


@dataclass(frozen=True, slots=True)
class ReleaseDiff:
    """What changed from release ``a`` to release ``b``, by feature id (each tuple sorted by id;
    ``moved`` by decreasing displacement, then id)."""

    added: tuple[str, ...]
    removed: tuple[str, ...]
    moved: tuple[MovedFeature, ...]
    unchanged: tuple[str, ...]

    @property
    def max_displacement_m(self) -> float:
        """Largest displacement among moved features (0 when none moved)."""
        return max((m.max_displacement_m for m in self.moved), default=0.0)

    @property
    def has_changes(self) -> bool:
        return bool(self.added or self.removed or self.moved)


def diff_releases(
    a: Sequence[tuple[str, MapElement]],
    b: Sequence[tuple[str, MapElement]],
    tolerance_m: float = 0.05,
) -> ReleaseDiff:
    """Compare two releases' ``(feature_id, element)`` lists, in any order
    (:func:`diff_release_streams` of the lists sorted by id)."""
    if not tolerance_m >= 0:
        raise ValueError("tolerance_m must be >= 0")
    check_feature_ids([fid for fid, _ in a])
    check_feature_ids([fid for fid, _ in b])
    return diff_release_streams(sorted(a, key=_id), sorted(b, key=_id), tolerance_m)


def _id(item: tuple[str, MapElement]) -> str:
    return item[0]


def diff_release_streams(
    a: Iterable[tuple[str, MapElement]],
    b: Iterable[tuple[str, MapElement]],
    tolerance_m: float = 0.05,
    batch: int = 1000,
) -> ReleaseDiff:
    """Compare two releases streamed as ``(feature_id, element)`` in increasing id order (CRS
    metres): a merge by id, geometries compared ``batch`` pairs at a time, so memory holds the
    ids and one batch, not the releases. Rules as :func:`_diff_lists`. Raises ``ValueError`` on
    a stream out of order or with a repeated id, or a negative tolerance."""
    if not tolerance_m >= 0:
        raise ValueError("tolerance_m must be >= 0")
    added: list[str] = []
    removed: list[str] = []
    moved: list[MovedFeature] = []
    unchanged: list[str] = []
    pending: list[tuple[str, MapElement, MapElement]] = []

    def flush() -> None:
        d = _diff_lists([(f, e) for f, e, _ in pending], [(f, e) for f, _, e in pending], tolerance_m)
        moved.extend(d.moved)
        unchanged.extend(d.unchanged)
        pending.clear()

    ia, ib = _ordered(a, "A"), _ordered(b, "B")
    x, y = next(ia, None), next(ib, None)
    while x is not None or y is not None:
        if y is None or (x is not None and x[0] < y[0]):
            assert x is not None
            removed.append(x[0])
            x = next(ia, None)
        elif x is None or y[0] < x[0]:
            added.append(y[0])
            y = next(ib, None)
        else:
            pending.append((x[0], x[1], y[1]))
            if len(pending) >= batch:
                flush()
            x, y = next(ia, None), next(ib, None)
    flush()
    return ReleaseDiff(
        added=tuple(added),
        removed=tuple(removed),
        moved=tuple(sorted(moved, key=lambda m: (-m.max_displacement_m, m.feature_id))),
        unchanged=tuple(sorted(unchanged)),
    )


def _ordered(items: Iterable[tuple[str, MapElement]], name: str) -> Iterator[tuple[str, MapElement]]:
    last: str | None = None
    for item in items:
        if last is not None and not item[0] > last:
            raise ValueError(f"release {name}: feature ids not strictly increasing ({last!r}, then {item[0]!r})")
        last = item[0]
        yield item


def _diff_lists(
    a: Sequence[tuple[str, MapElement]],
    b: Sequence[tuple[str, MapElement]],
    tolerance_m: float = 0.05,
) -> ReleaseDiff:
    """Compare two releases' ``(feature_id, element)`` lists (CRS metres) by id.

    A feature in both is ``moved`` when its Hausdorff distance (largest displacement; crossings
    by their outline; exact to ``tolerance_m / 4``, see :func:`_directed_hausdorff`) exceeds
    ``tolerance_m`` or its category changed, else ``unchanged``; identical vertices short-cut
    to 0. The callers check the ids and the tolerance.
    """
    old = dict(a)
    new = dict(b)
    added = tuple(sorted(new.keys() - old.keys()))
    removed = tuple(sorted(old.keys() - new.keys()))
    common = sorted(old.keys() & new.keys())
    changed = [
        fid
        for fid in common
        if old[fid].category is not new[fid].category
        or old[fid].xy_m.shape != new[fid].xy_m.shape
        or not np.array_equal(old[fid].xy_m, new[fid].xy_m)
    ]
    moved: list[MovedFeature] = []
    if changed:
        ga = np.array([_boundary_or_line(old[f]) for f in changed], dtype=object)
        gb = np.array([_boundary_or_line(new[f]) for f in changed], dtype=object)
        step = max(tolerance_m / 2, 1e-3)
        dist = np.maximum(_directed_hausdorff(ga, gb, step), _directed_hausdorff(gb, ga, step))
        for fid, d in zip(changed, dist.tolist(), strict=True):
            recat = old[fid].category is not new[fid].category
            if recat or d > tolerance_m:
                moved.append(MovedFeature(fid, new[fid].category, float(d), recat))
    moved_ids = {m.feature_id for m in moved}
    return ReleaseDiff(
        added=added,
        removed=removed,
        moved=tuple(sorted(moved, key=lambda m: (-m.max_displacement_m, m.feature_id))),
        unchanged=tuple(fid for fid in common if fid not in moved_ids),
    )


def _directed_hausdorff(src: npt.NDArray[np.object_], dst: npt.NDArray[np.object_], step_m: float) -> FloatArray:
    """(K,) max over points of ``src[k]`` of their distance to ``dst[k]``, metres.

    ``src`` is sampled at its vertices and every ``step_m`` along its segments; distances to
    ``dst`` are exact point-to-geometry distances, and a distance is 1-Lipschitz along a segment,
    so the result underestimates by at most ``step_m / 2``. Cost ~ (length / step) x vertices.
    """
    out = np.zeros(len(src))
    coords, owner = shapely.get_coordinates(shapely.segmentize(src, step_m), return_index=True)
    if len(coords):
        d = shapely.distance(shapely.points(coords), dst[owner])
        np.maximum.at(out, owner, np.nan_to_num(d, nan=np.inf))
    return out


def _boundary_or_line(e: MapElement) -> shapely.Geometry:
    """The outline of a crossing (closed ring), the polyline otherwise: displacement of the drawn
    geometry."""
    if e.category.is_polygon and len(e.xy_m) >= 3:
        return shapely.LinearRing(e.xy_m)
    if len(e.xy_m) >= 2:
        return shapely.LineString(e.xy_m)
    return shapely.Point(e.xy_m[0]) if len(e.xy_m) else shapely.Point()


def format_diff(diff: ReleaseDiff, max_listed: int = 10) -> str:
    """Human-readable summary: counts, then up to ``max_listed`` ids per kind (moved ones with
    their displacement in metres, largest first)."""
    lines = [
        f"{len(diff.added)} added, {len(diff.removed)} removed, {len(diff.moved)} moved"
        f" (max {diff.max_displacement_m:.2f} m), {len(diff.unchanged)} unchanged"
    ]

    def listing(label: str, items: Sequence[str]) -> None:
        if not items:
            return
        more = f", ... (+{len(items) - max_listed})" if len(items) > max_listed else ""
        lines.append(f"  {label}: " + ", ".join(items[:max_listed]) + more)

    listing("added", diff.added)
    listing("removed", diff.removed)
    listing(
        "moved",
        [
            f"{m.feature_id} ({m.max_displacement_m:.2f} m{', category changed' if m.category_changed else ''})"
            for m in diff.moved
        ],
    )
    return "\n".join(lines)


@dataclass(frozen=True, slots=True)
class AttributedDiff:
    """A diff split by cause: the features that changed inside the areas where the newer release
    detected a change of the world (``world``), and the rest (``refusion``: noise of re-fusing,
    new tours that saw a little more or less, alignment moving a line by centimetres)."""

    world: ReleaseDiff
    refusion: ReleaseDiff
    n_changes: int


def attribute_diff(
    diff: ReleaseDiff, geometry_of: Mapping[str, shapely.Geometry], changed_area: shapely.Geometry, n_changes: int
) -> AttributedDiff:
    """Split ``diff`` by whether each changed feature's geometry (``geometry_of``: the newer one for
    added and moved features, the older one for removed ones, CRS metres) meets ``changed_area``
    (:func:`pipeline.release.changes.changed_area` of the newer release's changes)."""
    shapely.prepare(changed_area)

    def inside(fid: str) -> bool:
        geom = geometry_of.get(fid)
        return geom is not None and not changed_area.is_empty and bool(changed_area.intersects(geom))

    def part(keep: bool) -> ReleaseDiff:
        return ReleaseDiff(
            added=tuple(f for f in diff.added if inside(f) == keep),
            removed=tuple(f for f in diff.removed if inside(f) == keep),
            moved=tuple(m for m in diff.moved if inside(m.feature_id) == keep),
            unchanged=diff.unchanged if not keep else (),
        )

    return AttributedDiff(part(True), part(False), n_changes)


def format_attributed_diff(attributed: AttributedDiff, max_listed: int = 10) -> str:
    """:func:`format_diff` of each part, under a heading that says which is which."""
    world, noise = attributed.world, attributed.refusion
    return "\n".join(
        [
            f"changes of the world ({attributed.n_changes} detected by the newer release):"
            f" {len(world.added)} added, {len(world.removed)} removed, {len(world.moved)} moved",
            *("  " + line for line in format_diff(world, max_listed).splitlines()[1:]),
            f"re-fusion noise: {format_diff(noise, max_listed)}",
        ]
    )

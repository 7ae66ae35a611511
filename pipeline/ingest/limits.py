"""Plausibility limits of tour input: how large one element, one frame and one tour may be.

A valid but implausible record is an attack surface: a 385-byte GeoJSON tour whose "crossing"
spans 3 km dirties 3,616 tiles (about 25 minutes of fusion), a 60 km two-point divider 2,370.
Every limit has a documented default (``docs/tour-format.md``, "Plausibility limits"), an
operator can change each one per ingest (``gnmap ingest --limit NAME=VALUE``), and a rejection
names the limit it broke.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.core.elements import Category, FloatArray

# Metres per degree of latitude and of longitude at the equator (WGS 84, to 0.5 %): enough for a
# plausibility check on lon/lat input, which has no CRS yet when it is read.
_M_PER_DEG_LAT = 110_574.0
_M_PER_DEG_LON_EQUATOR = 111_320.0


@dataclass(frozen=True, slots=True)
class InputLimits:
    """The limits one ingest applies (defaults in brackets).

    Attributes:
        max_crossing_extent_m: largest bounding-box diagonal of one ``ped_crossing`` [100 m;
            the widest real crossings, over boulevards, are 60-80 m].
        max_line_extent_m: largest bounding-box diagonal of one ``divider`` or ``boundary``
            [1,000 m; a frame's elements already lie within 100 m of its pose, so this binds
            the georeferenced (GeoJSON) tours, whose lines a partner may deliver a street long].
        max_points_per_element: most vertices of one element [10,000].
        max_elements_per_frame: most elements in one frame [1,000; an onboard model reports
            tens].
        max_tiles_per_tour: most tiles one tour may touch [5,000 tiles of 51.2 m: about 80 km of
            road].
        max_tour_extent_m: largest bounding-box diagonal of a tour's positions (its poses, or a
            GeoJSON tour's vertices) [100 km]: one element 20,000 km away from the rest would
            otherwise make tiles on the far side of the earth in the tour's region.
        max_record_bytes: largest JSON record, in bytes: one line of a JSON Lines file, or a file
            of one JSON object [64 MiB; a tour of 80 km with a frame a second and a few dozen
            elements a frame is about 20 MB]. A larger record is rejected by its size before it
            is parsed: parsing it could take the memory of the whole batch.
    """

    max_crossing_extent_m: float = 100.0
    max_line_extent_m: float = 1000.0
    max_points_per_element: int = 10_000
    max_elements_per_frame: int = 1000
    max_tiles_per_tour: int = 5000
    max_tour_extent_m: float = 100_000.0
    max_record_bytes: int = 64 * 2**20

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) > 0:
                raise ValueError(f"limit {f.name} must be positive, got {getattr(self, f.name)!r}")

    def with_overrides(self, assignments: list[str]) -> InputLimits:
        """These limits with ``NAME=VALUE`` assignments applied (the CLI's ``--limit``).

        Raises:
            ValueError: an unknown name or a value that is not a positive number.
        """
        types = {f.name: f.type for f in dataclasses.fields(self)}
        changes: dict[str, float | int] = {}
        for text in assignments:
            name, sep, value = text.partition("=")
            if not sep or name not in types:
                raise ValueError(f"--limit {text!r}: expected NAME=VALUE with NAME one of {', '.join(types)}")
            try:
                changes[name] = int(value) if types[name] in (int, "int") else float(value)
            except ValueError:
                raise ValueError(f"--limit {text!r}: {value!r} is not a number") from None
        return dataclasses.replace(self, **changes)

    def check_element(self, category: Category, xy: FloatArray, *, lonlat: bool = False) -> None:
        """Raise ``ValueError`` naming the limit if one element is implausibly large.

        ``xy`` is (N, 2) metres (ego frame), or lon/lat degrees with ``lonlat``.
        """
        if len(xy) > self.max_points_per_element:
            raise ValueError(
                f"implausible: {len(xy)} points in one element (limit max_points_per_element ="
                f" {self.max_points_per_element})"
            )
        extent_m = _extent_m(xy, lonlat)
        name, limit = (
            ("max_crossing_extent_m", self.max_crossing_extent_m)
            if category.is_polygon
            else ("max_line_extent_m", self.max_line_extent_m)
        )
        if extent_m > limit:
            raise ValueError(f"implausible: the {category.value} extends {extent_m:.1f} m (limit {name} = {limit:g} m)")

    def check_frame(self, n_elements: int) -> None:
        if n_elements > self.max_elements_per_frame:
            raise ValueError(
                f"implausible: {n_elements} elements in one frame (limit max_elements_per_frame ="
                f" {self.max_elements_per_frame})"
            )

    def check_tour_extent(self, lonlat_deg: FloatArray) -> None:
        """Raise ``ValueError`` if a tour's (N, 2) lon/lat positions spread too far."""
        extent_m = _extent_m(lonlat_deg, lonlat=True)
        if extent_m > self.max_tour_extent_m:
            raise ValueError(
                f"implausible: the tour's positions span {extent_m / 1000.0:.1f} km (limit max_tour_extent_m ="
                f" {self.max_tour_extent_m:g} m)"
            )

    def check_tiles(self, n_tiles: int) -> None:
        if n_tiles > self.max_tiles_per_tour:
            raise ValueError(
                f"implausible: the tour touches {n_tiles} tiles (limit max_tiles_per_tour = {self.max_tiles_per_tour})"
            )


#: The limits ingest applies unless an operator overrides them.
DEFAULT_LIMITS = InputLimits()


def _extent_m(xy: FloatArray, lonlat: bool) -> float:
    """Bounding-box diagonal, metres."""
    if len(xy) == 0:
        return 0.0
    span = xy.max(axis=0) - xy.min(axis=0)
    if lonlat:
        lat_mid = float(np.radians((xy[:, 1].max() + xy[:, 1].min()) / 2.0))
        span = span * np.array([_M_PER_DEG_LON_EQUATOR * np.cos(lat_mid), _M_PER_DEG_LAT])
    return float(np.hypot(span[0], span[1]))

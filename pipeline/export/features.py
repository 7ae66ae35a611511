"""One element of a map release as the exporters take it (:class:`ExportFeature`), and their shared batching.

This is the output boundary of a release: a feature is validated on construction, and
:func:`batches` refuses non-features and duplicate ids before anything is written.
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from pipeline.core.elements import Category, MapElement

#: Features converted and written per batch: bounds the memory of both exporters.
BATCH_SIZE = 4096


@dataclass(frozen=True, slots=True)
class ExportFeature:
    """One element of a map release.

    Attributes:
        feature_id: stable, non-empty id, unique within a release.
        element: category and geometry; ``xy_m`` in the region's metric CRS, metres (a crossing
            without the repeated first vertex, N >= 3; a polyline N >= 2), all finite.
            ``element.score`` is not exported: ``confidence`` is.
        release_id: the release (>= 0).
        n_tours: how many tours drew the element (>= 0).
        confidence: in [0, 1]: the calibrated probability that it is real, where the fusion
            method has a confidence model (:mod:`pipeline.fusion.confidence`).
        n_sensed: how many tours passed it, drawn or not (>= 0; 0 in releases before it was counted).

    Integer and float attributes are normalised to ``int`` / ``float`` (numpy scalars accepted).

    Raises:
        ValueError: on any violation of the above.
    """

    feature_id: str
    element: MapElement
    release_id: int
    n_tours: int
    confidence: float
    n_sensed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.feature_id, str) or not self.feature_id:
            raise ValueError(f"feature_id must be a non-empty string, got {self.feature_id!r}")
        where = f"feature {self.feature_id!r}"
        if not isinstance(self.element, MapElement) or not isinstance(self.element.category, Category):
            raise ValueError(f"{where}: element must be a MapElement with a Category")
        for name in ("release_id", "n_tours", "n_sensed"):
            value = getattr(self, name)
            if isinstance(value, bool):
                raise ValueError(f"{where}: {name} must be an integer, got {value!r}")
            try:
                number = operator.index(value)
            except TypeError:
                raise ValueError(f"{where}: {name} must be an integer, got {value!r}") from None
            if number < 0:
                raise ValueError(f"{where}: {name} must be >= 0, got {number}")
            object.__setattr__(self, name, number)
        try:
            confidence = float(self.confidence)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: confidence must be a number, got {self.confidence!r}") from None
        if not 0.0 <= confidence <= 1.0:  # also rejects NaN
            raise ValueError(f"{where}: confidence must be in [0, 1], got {confidence}")
        object.__setattr__(self, "confidence", confidence)
        _check_vertices(self.element, where)


def _check_vertices(element: MapElement, where: str) -> None:
    category = element.category
    try:
        xy = np.asarray(element.xy_m, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: xy_m is not a numeric array") from None
    minimum = 3 if category.is_polygon else 2
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < minimum:
        raise ValueError(f"{where}: {category.value} needs an (N >= {minimum}, 2) xy_m array, got shape {xy.shape}")
    if not np.isfinite(xy).all():
        raise ValueError(f"{where}: xy_m has NaN or inf")
    if category.is_polygon and np.array_equal(xy[0], xy[-1]):
        raise ValueError(f"{where}: ped_crossing outline repeats its first vertex (store it open)")


def batches(features: Iterable[ExportFeature], ids: set[str]) -> Iterator[list[ExportFeature]]:
    """Batches of :data:`BATCH_SIZE` features; refuses non-features and duplicate ids."""
    iterator = iter(features)
    while batch := list(itertools.islice(iterator, BATCH_SIZE)):
        for f in batch:
            if not isinstance(f, ExportFeature):
                raise ValueError(f"expected ExportFeature, got {type(f).__name__}")
            if f.feature_id in ids:
                raise ValueError(f"duplicate feature_id {f.feature_id!r}")
            ids.add(f.feature_id)
        yield batch

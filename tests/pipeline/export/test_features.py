"""Tests for pipeline.export.features: validation of ExportFeature."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement
from pipeline.export.features import ExportFeature
from tests.pipeline.export.conftest import CCW_BOX


def _line(n: int = 2) -> MapElement:
    return MapElement(Category.DIVIDER, np.column_stack([np.arange(n, dtype=float), np.zeros(n)]))


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"feature_id": ""}, "non-empty string"),
        ({"feature_id": 3}, "non-empty string"),
        ({"confidence": 1.5}, r"confidence must be in \[0, 1\]"),
        ({"confidence": -0.1}, r"confidence must be in \[0, 1\]"),
        ({"confidence": float("nan")}, r"confidence must be in \[0, 1\]"),
        ({"confidence": "high"}, "confidence must be a number"),
        ({"n_tours": -1}, "n_tours must be >= 0"),
        ({"n_tours": 2.5}, "n_tours must be an integer"),
        ({"release_id": True}, "release_id must be an integer"),
        ({"element": "not an element"}, "element must be a MapElement"),
        ({"element": _line(1)}, r"needs an \(N >= 2, 2\)"),
        ({"element": MapElement(Category.PED_CROSSING, CCW_BOX[:2])}, r"needs an \(N >= 3, 2\)"),
        ({"element": MapElement(Category.DIVIDER, np.zeros((3, 3)))}, "shape"),
        ({"element": MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [np.nan, 1.0]]))}, "NaN or inf"),
        (
            {"element": MapElement(Category.PED_CROSSING, np.concatenate([CCW_BOX, CCW_BOX[:1]]))},
            "repeats its first vertex",
        ),
    ],
)
def test_export_feature_rejects_invalid(kwargs: dict[str, Any], reason: str) -> None:
    args: dict[str, Any] = {"feature_id": "a", "element": _line(), "release_id": 1, "n_tours": 1, "confidence": 0.5}
    with pytest.raises(ValueError, match=reason):
        ExportFeature(**(args | kwargs))


def test_export_feature_normalises_numpy_scalars() -> None:
    f = ExportFeature("a", _line(), np.int64(3), np.int32(2), np.float32(0.25))
    assert type(f.release_id) is int and type(f.n_tours) is int and type(f.confidence) is float
    assert (f.release_id, f.n_tours, f.confidence) == (3, 2, 0.25)
    assert ExportFeature("b", _line(), 0, 0, 0.0).confidence == 0.0  # closed interval ends are valid
    assert ExportFeature("c", _line(), 0, 0, 1).confidence == 1.0

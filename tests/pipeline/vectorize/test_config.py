"""Tests for pipeline.vectorize.config: validation of VectorizeConfig."""

from __future__ import annotations

import pytest

from pipeline.vectorize.config import VectorizeConfig


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        VectorizeConfig(high_threshold=(0.5, 0.5))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        VectorizeConfig(low_threshold=(0.6, 0.6, 0.6))
    with pytest.raises(ValueError):
        VectorizeConfig(spur_length_m=-1.0)
    with pytest.raises(ValueError):
        VectorizeConfig(crossing_rect_fill=0.0)

"""Tests for pipeline.ingest.element_checks: the checks shared by both tour formats (through the
readers in test_gnmap_tour.py and test_geojson_tours.py, and directly here)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.elements import Category
from pipeline.ingest.element_checks import (
    MAX_ID_LENGTH,
    clean_element_vertices,
    json_type_name,
    parse_category,
    parse_finite_number,
    parse_identifier,
    parse_score,
    parse_timestamp_text,
    parse_vertices,
    required_field,
)


def test_clean_element_vertices_edge_cases() -> None:
    with pytest.raises(ValueError, match="too few points"):
        clean_element_vertices(Category.DIVIDER, np.zeros((0, 2)))
    with pytest.raises(ValueError, match="too few points"):
        clean_element_vertices(Category.BOUNDARY, np.array([[1.0, 2.0], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="too few points"):
        clean_element_vertices(Category.PED_CROSSING, np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="invalid polygon"):  # zero area
        clean_element_vertices(Category.PED_CROSSING, np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    back_and_forth = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(clean_element_vertices(Category.DIVIDER, back_and_forth), back_and_forth)


def test_parse_vertices_shapes_and_types() -> None:
    empty = parse_vertices([], "points")
    assert empty.shape == (0, 2) and empty.dtype == np.float64
    xy = parse_vertices([[8.4, 49.0, 110.0], [8.5, 49.1, 111.0]], "coordinates", allow_z=True)  # altitude dropped
    np.testing.assert_array_equal(xy, [[8.4, 49.0], [8.5, 49.1]])
    assert xy.flags.c_contiguous
    with pytest.raises(ValueError, match=r"\[x, y\] pairs"):
        parse_vertices([[0.0, 1.0, 2.0]], "points")
    with pytest.raises(ValueError, match="must hold numbers"):
        parse_vertices([[0, False]], "points")
    with pytest.raises(ValueError, match="wrong type: points must be a list"):
        parse_vertices({"x": 1}, "points")


def test_scores_categories_and_field_validators() -> None:
    assert parse_score(None) == 1.0 and parse_score(0) == 0.0
    with pytest.raises(ValueError, match=r"confidence 1\.5 is outside"):
        parse_score(1.5, "confidence")
    assert parse_category("ped_crossing") is Category.PED_CROSSING
    with pytest.raises(ValueError, match=r"missing field 'pose\.lon'"):
        required_field({}, "lon", "pose.lon")
    assert parse_finite_number(3, "n") == 3.0
    with pytest.raises(ValueError, match="must be 1-256 printable"):
        parse_identifier("x" * (MAX_ID_LENGTH + 1), "tour_id")
    assert parse_timestamp_text("2026-12-01T08:15:00+01:00", "t") == "2026-12-01T08:15:00+01:00"
    names = [json_type_name(v) for v in (None, {}, [], "", True, 1, 1.0)]
    assert names == ["null", "object", "array", "string", "boolean", "integer", "number"]


@pytest.mark.parametrize(
    "text", ["2263-01-01T00:00:00Z", "9999-12-31T23:59:59Z", "0001-01-01T00:00:00Z", "1989-12-31T23:59:59Z"]
)
def test_tour_times_outside_the_plausible_window_are_refused(text: str) -> None:
    # beyond int64 nanoseconds (1677-2262) every later rebuild of the region failed (#28 item 6)
    with pytest.raises(ValueError, match="outside 1990-01-01"):
        parse_timestamp_text(text, "started_at")


def test_a_tour_time_more_than_a_day_ahead_is_refused() -> None:
    from datetime import UTC, datetime, timedelta

    ahead = datetime.now(UTC) + timedelta(days=2)
    with pytest.raises(ValueError, match="a day from now"):
        parse_timestamp_text(ahead.isoformat(), "started_at")
    soon = datetime.now(UTC) + timedelta(hours=12)  # a clock a little ahead: accepted
    assert parse_timestamp_text(soon.isoformat(), "started_at") == soon.isoformat()
    with pytest.raises(ValueError, match="outside"):
        parse_timestamp_text("0001-01-01T00:30:00+01:00", "t")  # before year 1 in UTC

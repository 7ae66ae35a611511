"""The length-loss diagnostic (bench/length_loss.py): its samples, causes and a small run."""

from __future__ import annotations

import numpy as np
import pytest

from bench.length_loss import STAGES, STEP_M, _sample, run_length_loss
from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.core.projection import Projector, utm_crs_for_lonlat
from pipeline.sim.maps.road_map import Lane, RoadMap


def test_samples_stand_for_their_length_and_carry_the_causes() -> None:
    long_divider = MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [40.0, 0.0]]))
    stub = MapElement(Category.DIVIDER, np.array([[0.0, 30.0], [5.0, 30.0]]))
    curb = MapElement(Category.BOUNDARY, np.array([[10.0, 1.0], [30.0, 1.0]]))  # 1 m beside the divider
    crossing = MapElement(Category.PED_CROSSING, np.array([[50.0, 0.0], [54.0, 0.0], [54.0, 6.0], [50.0, 6.0]]))
    samples = _sample([long_divider, stub, curb, crossing])
    divider, boundary, ped = samples[Category.DIVIDER], samples[Category.BOUNDARY], samples[Category.PED_CROSSING]
    assert len(divider.xy_m) * STEP_M == pytest.approx(45.0, abs=STEP_M)
    assert len(ped.xy_m) * STEP_M == pytest.approx(20.0, abs=STEP_M)  # the outline, closed
    on_long = divider.xy_m[:, 1] == 0.0
    assert divider.near_end[on_long].sum() * STEP_M == pytest.approx(20.0, abs=STEP_M)  # 10 m at each end
    assert divider.short[~on_long].all() and not divider.short[on_long].any()
    beside = on_long & (divider.xy_m[:, 0] > 10.5) & (divider.xy_m[:, 0] < 29.5)
    assert divider.aside[beside].all() and boundary.aside.all() and not ped.near_end.any()


def test_noise_free_tours_of_a_small_city_keep_what_they_drew() -> None:
    """``vote`` on a 150 m city: the rasters keep every sensed metre; no layer holds more than
    both; the causes add up to what the map lost."""
    from pipeline.sim.maps.procedural import CityConfig, generate_city

    city = generate_city(CityConfig(seed=5, size_m=(150.0, 150.0)))
    report = run_length_loss("small", city, method_spec="vote", n_tours=6)
    assert report.tours == 6 and report.tiles > 0
    for c in report.classes:
        assert c.sensed_m > 0
        assert c.kept_share("rasters") >= 0.99, c
        assert c.kept_m["release map"] <= c.kept_m["release, both layers"] <= c.sensed_m
        assert sum(c.lost_by_cause_m.values()) == pytest.approx(c.sensed_m - c.kept_m["release map"], abs=1e-6)
    assert set(report.classes[0].kept_m) == set(STAGES)
    assert "| divider |" in report.markdown()


D, P = Category.DIVIDER, Category.PED_CROSSING
#: Small cases of issue 25, on a straight 300 m road whose curbs run at y = 23 and 37 m (road
#: frame): each element given as (category, vertices in the road frame, metres).
SMALL_CASES: dict[str, list[tuple[Category, list[list[float]]]]] = {
    "a divider across five tile borders": [(D, [[10, 30], [290, 30]])],
    "two dividers 1 m apart": [(D, [[10, 29.5], [290, 29.5]]), (D, [[10, 30.5], [290, 30.5]])],
    "a 5 m divider": [(D, [[150, 33.5], [155, 33.5]])],
    "a divider 1 m from a curb": [(D, [[10, 24], [290, 24]])],
    "a crossing from curb to curb": [(P, [[148, 23], [152, 23], [152, 37], [148, 37]])],
    # Argoverse 2's convention: each leg its own strip, the strips overlapping at the corners
    "a crossing of three overlapping legs": [
        (P, [[148, 23], [152, 23], [152, 38], [148, 38]]),
        (P, [[148, 34], [166, 34], [166, 38], [148, 38]]),
        (P, [[162, 23], [166, 23], [166, 38], [162, 38]]),
    ],
}


def _road(elements: list[tuple[Category, list[list[float]]]]) -> RoadMap:
    """A two-lane road 300 m long with its curbs, in the UTM zone of Karlsruhe; the road frame's
    origin sits on a tile corner, 5 m below the road's tile row so no curb runs on a border."""
    lonlat = (8.40, 49.00)
    crs = utm_crs_for_lonlat(*lonlat)
    corner = np.floor(Projector(crs).xy_m_from_lonlat(np.array([lonlat]))[0] / 51.2) * 51.2 + [0.0, 5.0]

    def world(xy: list[list[float]]) -> np.ndarray:
        return np.asarray(xy, dtype=np.float64) + corner

    lanes = [Lane(0, world([[0, 28.25], [300, 28.25]]), (1,)), Lane(1, world([[300, 31.75], [0, 31.75]]), (0,))]
    curbs = [MapElement(Category.BOUNDARY, world([[0, y], [300, y]])) for y in (23.0, 37.0)]
    found = [MapElement(c, world(xy)) for c, xy in elements]
    return RoadMap("road", VectorMap(crs, curbs + found), lanes, lonlat)


@pytest.mark.parametrize("case", list(SMALL_CASES))
def test_the_published_map_of_noise_free_tours_keeps_each_element(case: str) -> None:
    """Issue 25: through the release builder, the map layer that noise-free tours give keeps
    >= 99 % of the sensed length of every element (within the metric's 0.5 m), the curbs too."""
    report = run_length_loss(case, _road(SMALL_CASES[case]), n_tours=6)
    assert {c.category for c in report.classes} == {"boundary", *(c.value for c, _ in SMALL_CASES[case])}
    for c in report.classes:
        assert c.sensed_m > 0
        assert c.kept_share("release map") >= 0.99 and c.worst_element_kept >= 0.99, c

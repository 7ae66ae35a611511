"""The length-loss diagnostic (bench/length_loss.py): its samples, causes and a small run."""

from __future__ import annotations

import numpy as np
import pytest

from bench.length_loss import STAGES, STEP_M, _sample, run_length_loss
from pipeline.core.elements import Category, MapElement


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

"""Scenario lists of the committed benchmark commands (pipeline/bench/suite.py)."""

from __future__ import annotations

from pipeline.bench.suite import UNSEEN_CITY_SEED, VALIDATION_CITIES, scenarios, validation_scenarios


def test_validation_scenarios_are_disjoint_from_the_test_scenarios() -> None:
    validation = validation_scenarios(quick=True)
    test_names = {s.name for s in scenarios(quick=True, log=lambda _: None)}
    assert [s.name for s in validation] == [f"validation-{seed}" for seed, _ in VALIDATION_CITIES]
    assert not test_names & {s.name for s in validation}
    assert UNSEEN_CITY_SEED not in {seed for seed, _ in VALIDATION_CITIES}
    # more than one noise setting, so a recipe chosen here is not tuned to one simulator setting
    assert len({s.simulator.noise_scale for s in validation}) > 1
    assert all(s.road_map.elements for s in validation)

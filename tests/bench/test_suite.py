"""Scenario lists of the committed benchmark commands (bench/suite.py)."""

from __future__ import annotations

from bench.suite import UNSEEN_CITY_SEED, VALIDATION_CITIES, scenarios, validation_scenarios


def test_validation_scenarios_are_disjoint_from_the_test_scenarios() -> None:
    validation = validation_scenarios(quick=True)
    test_names = {s.name for s in scenarios(quick=True, log=lambda _: None)}
    assert [s.name for s in validation] == [f"validation-{seed}" for seed, _ in VALIDATION_CITIES]
    assert not test_names & {s.name for s in validation}
    assert UNSEEN_CITY_SEED not in {seed for seed, _ in VALIDATION_CITIES}
    # more than one noise setting, so a recipe chosen here is not tuned to one simulator setting
    assert len({s.simulator.noise_scale for s in validation}) > 1
    assert all(s.road_map.elements for s in validation)


def test_real_calibration_maps_are_training_patches_never_a_test_map(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from bench.suite import real_calibration_scenarios
    from pipeline.sim.maps import real_maps

    test_names = {s.name for s in scenarios(quick=True, log=lambda _: None)}
    found = real_calibration_scenarios(log=lambda _: None)
    assert not test_names & {s.name for s in found}
    assert all(s.road_map.lanes and s.name in ("karlsruhe-B", "karlsruhe-C", "karlsruhe-D") for s in found)
    # without the file: the procedural validation cities only, and the log says so
    monkeypatch.setattr(real_maps, "locate_real_map", _missing)
    monkeypatch.setattr("bench.suite.locate_real_map", _missing)
    said: list[str] = []
    assert real_calibration_scenarios(log=said.append) == [] and "procedural validation cities only" in said[0]


def _missing(*args: object, **kwargs: object) -> None:
    raise FileNotFoundError("no Karlsruhe map here")

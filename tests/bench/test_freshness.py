"""The freshness benchmark on a tiny city: it runs end to end and its report adds up."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.freshness import (
    FreshnessScenario,
    _drawn_old,
    freshness_scenarios,
    markdown_report,
    run_freshness,
    write_freshness,
)
from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import Category, MapElement, VectorMap
from pipeline.fusion.vote import VoteFusion
from pipeline.sim.changes import ChangeKind, WorldChange
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city


def test_a_tiny_run_reports_every_change_and_scores_both_maps(tmp_path: Path) -> None:
    city = generate_city(CityConfig(seed=7, size_m=(300.0, 300.0)))
    scenario = FreshnessScenario(
        "tiny",
        city,
        seed=3,
        tours_per_tile=4.0,
        after_factor=1.0,
        per_kind=1,
        simulator=SimulatorConfig(route_length_m=(300.0, 800.0)),
    )
    (result,) = run_freshness([scenario], VoteFusion(), FreshnessConfig(), false_nights=1, log=lambda _: None)
    assert len(result.outcomes) >= 5 and result.n_tours_before == result.n_tours_after > 0
    assert all(o.latency is None or 1 <= o.latency <= o.passes_after for o in result.outcomes)
    assert set(result.maps_changed) == {"today (every tour)", "time-aware", "post-change tours only"}
    assert set(result.maps_unchanged) == {"today (every tour)", "time-aware"} and result.n_changed_tiles > 0
    assert result.false_nights == 1 and result.false_per_10km2_night >= 0
    assert result.stability and all(0 <= n.kept <= n.n_parent for n in result.stability)
    assert set(result.drawn_old) == set(result.maps_changed)
    assert all(0 <= v <= len(result.outcomes) for v in result.drawn_old.values())
    # the listed changes drawn the old way are among the changes drawn so, and among the listed
    n_old, n_listed = result.listed_drawn_old
    assert 0 <= n_old <= min(n_listed, result.drawn_old["time-aware"]) and n_listed <= len(result.outcomes)
    assert all(o.bound is None or o.bound > 0 for o in result.outcomes)
    report = markdown_report([result])
    assert "| all |" in report and "| tiny |" in report and "diff noise" in report
    assert f"| {n_old} of {n_listed} |" in report
    js, md = write_freshness([result], FreshnessConfig(), tmp_path)
    assert json.loads(js.read_text())["results"][0]["scenario"] == "tiny" and md.read_text().startswith("# Freshness")


def test_a_place_is_drawn_the_old_way_where_its_changed_part_is() -> None:
    """A curb 100 m long whose middle 20 m moved 0.8 m: a map of the new curb does not draw it the
    old way (its unchanged 80 m lie on the old course too); a map of the old curb does. A removed
    crossing is drawn the old way while the map has it."""
    old = np.array([[0.0, 0.0], [100.0, 0.0]])
    new = np.array([[0.0, 0.0], [38.0, 0.0], [40.0, 0.8], [60.0, 0.8], [62.0, 0.0], [100.0, 0.0]])
    moved = WorldChange(
        ChangeKind.BOUNDARY_MOVED, 0, (MapElement(Category.BOUNDARY, old),), (MapElement(Category.BOUNDARY, new),)
    )

    def drawn(*lines: np.ndarray) -> VectorMap:
        return VectorMap("EPSG:32632", [MapElement(Category.BOUNDARY, xy) for xy in lines])

    assert not _drawn_old(moved, drawn(new + [0.0, 0.1]))  # drawn on the new course, 0.1 m off
    assert _drawn_old(moved, drawn(old + [0.0, 0.1]))
    assert not _drawn_old(moved, drawn())
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 6.0], [0.0, 6.0]])
    removed = WorldChange(ChangeKind.CROSSING_REMOVED, 0, (MapElement(Category.PED_CROSSING, square),))
    assert _drawn_old(removed, VectorMap("EPSG:32632", [MapElement(Category.PED_CROSSING, square + 0.3)]))
    assert not _drawn_old(removed, VectorMap("EPSG:32632", []))


def test_scenarios_on_a_named_map_and_under_held_out_noise_families() -> None:
    from pipeline.sim.families import FAMILIES

    (default,) = freshness_scenarios(quick=True)
    assert default.name == "procedural-31337" and default.simulator == SimulatorConfig()
    runs = freshness_scenarios(maps=["procedural"], families=["ghosts", "pose"])
    assert [s.name for s in runs] == ["procedural-seed7 / ghosts", "procedural-seed7 / pose"]
    assert runs[0].simulator == FAMILIES["ghosts"].held_out_config() != runs[1].simulator
    assert runs[0].road_map is runs[1].road_map  # one world, two tour sources
    with pytest.raises(ValueError, match="unknown noise family 'fog'"):
        freshness_scenarios(families=["fog"])

"""``gnmap bench incremental-alignment`` on a small city (vote fusion, for speed):
the split, the four maps, both scopes and the paired difference. Three tours are too few for
the quality gain to show (F1 within 0.2 points of each other here); the gain is measured by the
benchmark itself (docs/results/incremental_alignment.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bench import incremental_alignment
from bench.quality import Scenario
from pipeline.fusion.vote import VoteFusion
from pipeline.sim.maps.procedural import CityConfig, generate_city


def test_the_four_maps_are_scored_on_all_tiles_and_on_the_new_tours_tiles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(incremental_alignment, "_method", lambda: ("vote", VoteFusion()))
    scenario = Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))), tours_per_tile=3.0)
    r = incremental_alignment.run(scenario, log=lambda _: None)
    assert r["n_new_tours"] == r["n_tours"] - round(r["n_tours"] * (1 - incremental_alignment.NEW_SHARE)) >= 1
    assert 0 < r["n_tiles_new_tours"] <= r["n_tiles"]
    for scope in ("all tiles", "tiles of the new tours"):
        rows = r[scope]["rows"]
        assert list(rows) == list(incremental_alignment.ROWS)
        assert all(0.0 <= v["F1"] <= 1.0 for v in rows.values())
        d = r[scope]["aligned_minus_reported_f1"]
        assert d["low"] <= d["F1_diff"] <= d["high"] and math.isclose(
            d["F1_diff"],
            rows["refuse, new tours aligned"]["F1"] - rows["refuse, new tours as reported"]["F1"],
            abs_tol=1e-3,
        )
    text = incremental_alignment.markdown([r])
    assert all(f"| {row} |" in text for row in incremental_alignment.ROWS) and "paired bootstrap" in text
    json.dumps(r)  # the report is plain JSON

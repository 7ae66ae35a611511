"""The held-out-family benchmark harness (bench/families.py), with vote as the model."""

from __future__ import annotations

import json
from pathlib import Path

from bench.families import (
    DEFAULT,
    families_markdown,
    families_summary_markdown,
    family_scenarios,
    run_families,
    write_families,
)
from bench.quality import Scenario
from pipeline.fusion.vote import VoteFusion
from pipeline.sim.families import FAMILIES
from pipeline.sim.maps.procedural import CityConfig, generate_city

CITY = Scenario("city", generate_city(CityConfig(seed=5, size_m=(150.0, 150.0))), tours_per_tile=3.0)


def test_family_scenarios_put_the_family_at_its_held_out_setting() -> None:
    assert family_scenarios([CITY], DEFAULT) == [CITY]
    (confused,) = family_scenarios([CITY], "confusion")
    assert confused.name == "city/confusion" and confused.road_map is CITY.road_map
    assert confused.simulator.confusion_prob == FAMILIES["confusion"].held_out["confusion_prob"]


def test_rows_markdown_and_json(tmp_path: Path) -> None:
    rows = run_families(
        [CITY],
        lambda family: (VoteFusion(), "vote stand-in"),
        [DEFAULT, "lateral-offset"],
        vote=VoteFusion(),
        log=lambda _: None,
    )
    assert [(r.family, r.scenario) for r in rows] == [(DEFAULT, "city"), ("lateral-offset", "city/lateral-offset")]
    # the same method on both sides: equal, so it does not beat vote
    assert all(r.model.F1 == r.vote.F1 and not r.beats_vote for r in rows)
    # the offset family is harder for vote than the default noise
    assert rows[1].vote.F1 < rows[0].vote.F1
    text = families_markdown(rows)
    assert text.count("\n") == 4 and "| lateral-offset | city | vote stand-in |" in text
    json_path, md_path = write_families(rows, tmp_path)
    data = json.loads(json_path.read_text())
    assert [d["family"] for d in data] == [DEFAULT, "lateral-offset"] and md_path.read_text().endswith(text)
    summary = families_summary_markdown(rows)
    assert summary.splitlines()[0] == "| family | city | beats vote (F1 and every class) |"
    f1 = f"{100 * rows[1].vote.F1:.1f}"
    assert summary.splitlines()[3] == f"| lateral-offset | {f1} / {f1} | 0 of 1 |"
    assert summary in md_path.read_text()


def test_the_held_out_model_is_used_where_the_directory_has_one_else_the_stand_in(tmp_path: Path) -> None:
    import shutil

    from bench.families import shipped_or_held_out
    from pipeline.fusion.model_card import shipped_models_dir

    lean, default = shipped_models_dir() / "gnmap-lean.onnx", shipped_models_dir() / "gnmap-default.onnx"
    shutil.copy(lean, tmp_path / "gnmap-heldout-ghosts.onnx")
    shutil.copy(lean.with_suffix(".card.json"), tmp_path / "gnmap-heldout-ghosts.card.json")
    model_for = shipped_or_held_out(tmp_path, stand_in=default)
    held, source = model_for("ghosts")
    assert source == "trained without ghosts (gnmap-heldout-ghosts.onnx)"
    stand_in, source = model_for("pose")
    assert source.startswith("gnmap-default.onnx (not trained")
    assert (held.card.model_file, stand_in.card.model_file) == ("gnmap-lean.onnx", "gnmap-default.onnx")


def test_rows_read_back_from_json_and_merge_by_family(tmp_path: Path) -> None:
    from bench.families import FamilyRow, merge_rows, read_families

    def run(source: str, families: list[str]) -> list[FamilyRow]:
        return run_families([CITY], lambda _: (VoteFusion(), source), families, vote=VoteFusion(), log=lambda _: None)

    rows = run("vote", [DEFAULT, "ghosts"])
    json_path, _ = write_families(rows, tmp_path)
    back = read_families(json_path)
    assert [r.as_dict() for r in back] == json.loads(json_path.read_text())
    assert families_markdown(back) == families_markdown(rows)
    again = run("a new model", ["ghosts"])
    merged = merge_rows(back, again)
    assert [(r.family, r.model_source) for r in merged] == [(DEFAULT, "vote"), ("ghosts", "a new model")]
    later = run("x", ["pose"])
    # the benchmark's family order, whatever the order of the runs
    assert [r.family for r in merge_rows(later, merged)] == [DEFAULT, "ghosts", "pose"]

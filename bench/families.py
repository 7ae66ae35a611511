"""The held-out-family benchmark (``gnmap bench families``): is the fused map robust to a tour
source that errs in a way training did not show?

For each noise family of :mod:`pipeline.sim.families` (and the default noise, for reference),
every test scenario of :func:`bench.suite.scenarios` is simulated with that family at
its held-out setting and fused by ``vote`` and by the model for that family. The protocol's model
for a family is one trained with the family left out (``gnmap train --set training_noise=families
--set held_out_family=NAME``, found as ``gnmap-heldout-NAME.onnx`` in ``models_dir``); where there
is none, the shipped model (or ``--model``) stands in, and the report says so: it was trained on
``SimulatorConfig.randomized`` noise, which varies some families' knobs within a factor of 2 but
never reaches their held-out settings, and never draws blind stretches or lateral offsets.
Rows are scored as the quality table's (:func:`bench.quality.run_scenario`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.quality import MethodRow, Scenario, run_scenario
from pipeline.core.elements import CATEGORIES, Category
from pipeline.eval.evaluate import EvaluationResult, percent_cell
from pipeline.eval.metric import MetricReport, f1_score, nan_to_none
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.registry import classic_method
from pipeline.sim.families import FAMILIES

#: The reference row: the default noise.
DEFAULT = "default"


@dataclass(frozen=True, slots=True)
class FamilyRow:
    """One (family, scenario) cell: vote's and the model's pixel metrics and where the model came
    from. ``chamfer`` keeps each side's Chamfer report as written (``{"vote": ..., "model": ...}``,
    JSON), so that a row read back from ``families.json`` writes out unchanged."""

    family: str
    scenario: str
    model_source: str
    vote: MetricReport
    model: MetricReport
    chamfer: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def scored(
        cls, family: str, scenario: str, model_source: str, vote: EvaluationResult, model: EvaluationResult
    ) -> FamilyRow:
        chamfer = {"vote": vote.chamfer.as_dict(), "model": model.chamfer.as_dict()}
        return cls(family, scenario, model_source, vote.pixel, model.pixel, chamfer)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FamilyRow:
        """A row of ``families.json`` (:meth:`as_dict`)."""
        sides = {side: MetricReport.from_dict(data[side]) for side in ("vote", "model")}
        chamfer = {side: data[side].get("chamfer", {}) for side in ("vote", "model")}
        return cls(data["family"], data["scenario"], data["model_source"], sides["vote"], sides["model"], chamfer)

    def class_f1(self, report: MetricReport) -> dict[Category, float]:
        return {c: f1_score(report.AP[c], report.AR[c]) for c in CATEGORIES}

    @property
    def beats_vote(self) -> bool:
        """F1 above vote's, and every class's F1 above vote's (a class undefined for both is skipped)."""
        if not self.model.F1 > self.vote.F1:
            return False
        mine, theirs = self.class_f1(self.model), self.class_f1(self.vote)
        return all(mine[c] > theirs[c] for c in CATEGORIES if not (math.isnan(mine[c]) and math.isnan(theirs[c])))

    def as_dict(self) -> dict[str, Any]:
        return {
            "family": self.family,
            "scenario": self.scenario,
            "model_source": self.model_source,
            "beats_vote": self.beats_vote,
            "vote": {**self.vote.as_dict(), "chamfer": self.chamfer.get("vote", {})},
            "model": {**self.model.as_dict(), "chamfer": self.chamfer.get("model", {})},
        }


def merge_rows(previous: Sequence[FamilyRow], new: Sequence[FamilyRow]) -> list[FamilyRow]:
    """``previous`` with every family that ``new`` holds replaced by ``new``'s rows, families in
    the benchmark's order (default first, then :data:`~pipeline.sim.families.FAMILIES`). The
    protocol's models finish at different times; each is scored as it comes."""
    rerun = {r.family for r in new}
    rows = [r for r in previous if r.family not in rerun] + list(new)
    order = {name: i for i, name in enumerate([DEFAULT, *FAMILIES])}
    return sorted(rows, key=lambda r: order.get(r.family, len(order)))  # stable: scenario order kept


def read_families(json_path: Path) -> list[FamilyRow]:
    return [FamilyRow.from_dict(d) for d in json.loads(json_path.read_text())]


def family_scenarios(scenarios: Sequence[Scenario], family: str) -> list[Scenario]:
    """The scenarios with ``family`` at its held-out setting (as they are for :data:`DEFAULT`)."""
    if family == DEFAULT:
        return list(scenarios)
    held = FAMILIES[family]
    return [
        dataclasses.replace(s, name=f"{s.name}/{family}", simulator=held.held_out_config(s.simulator))
        for s in scenarios
    ]


def run_families(
    scenarios: Sequence[Scenario],
    model_for: Callable[[str], tuple[FusionMethod, str]],
    families: Sequence[str] | None = None,
    vote: FusionMethod | None = None,
    log: Callable[[str], None] = print,
) -> list[FamilyRow]:
    """Every (family, scenario) cell; ``model_for(family)`` gives the model and where it came from;
    ``vote`` defaults to the quality table's (with its shipped confidence model)."""
    names = [DEFAULT, *FAMILIES] if families is None else list(families)
    vote = vote or classic_method("vote")
    rows = []
    for family in names:
        model, source = model_for(family)
        methods = [MethodRow("vote", vote), MethodRow("model", model)]
        for scenario in family_scenarios(scenarios, family):
            result = run_scenario(scenario, methods, with_single=False, log=log)
            row = FamilyRow.scored(family, scenario.name, source, result.results["vote"], result.results["model"])
            rows.append(row)
            log(f"[{scenario.name}] F1 vote {100 * row.vote.F1:.1f}, model {100 * row.model.F1:.1f}")
    return rows


def shipped_or_held_out(
    models_dir: Path | None, stand_in: Path | None = None
) -> Callable[[str], tuple[FusionMethod, str]]:
    """The protocol's model for a family if ``models_dir`` holds one, else ``stand_in`` (default:
    the shipped default model)."""
    from pipeline.fusion.neural import OnnxFusion, default_model_path

    def model_for(family: str) -> tuple[FusionMethod, str]:
        held = models_dir / f"gnmap-heldout-{family}.onnx" if models_dir is not None else None
        if held is not None and held.is_file():
            return OnnxFusion(held), f"trained without {family} ({held.name})"
        path = stand_in or default_model_path()
        if path is None:
            raise FileNotFoundError("no shipped model in models/shipped/ and no held-out model for " + family)
        return OnnxFusion(path), f"{path.name} (not trained with the family held out)"

    return model_for


def families_markdown(rows: Sequence[FamilyRow]) -> str:
    """One table: F1 and per-class F1 of vote and the model per (family, scenario)."""

    head = "| family | scenario | model | F1 vote | F1 model | " + " | ".join(
        f"{c.value} vote / model" for c in CATEGORIES
    )
    lines = [head + " | beats vote |", "|---|---|---|---:|---:|" + "---:|" * len(CATEGORIES) + "---|"]
    for r in rows:
        mine, theirs = r.class_f1(r.model), r.class_f1(r.vote)
        cells = " | ".join(f"{percent_cell(theirs[c])} / {percent_cell(mine[c])}" for c in CATEGORIES)
        lines.append(
            f"| {r.family} | {r.scenario.split('/')[0]} | {r.model_source} | {percent_cell(r.vote.F1)} | "
            f"{percent_cell(r.model.F1)} | {cells} | {'yes' if r.beats_vote else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def families_summary_markdown(rows: Sequence[FamilyRow]) -> str:
    """The README's table: one line per family, ``vote / model`` F1 per scenario, and in how many
    scenarios the model beats vote (F1 and every class)."""
    scenario_names = list(dict.fromkeys(r.scenario.split("/")[0] for r in rows))
    lines = [
        "| family | " + " | ".join(scenario_names) + " | beats vote (F1 and every class) |",
        "|---|" + "---:|" * len(scenario_names) + "---|",
    ]
    for family in dict.fromkeys(r.family for r in rows):
        mine = {r.scenario.split("/")[0]: r for r in rows if r.family == family}
        cells = [
            f"{percent_cell(mine[n].vote.F1)} / {percent_cell(mine[n].model.F1)}" if n in mine else "-"
            for n in scenario_names
        ]
        wins = sum(r.beats_vote for r in mine.values())
        lines.append(f"| {family} | " + " | ".join(cells) + f" | {wins} of {len(mine)} |")
    return "\n".join(lines) + "\n"


def write_families(rows: Sequence[FamilyRow], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "families.json", out_dir / "families.md"
    data = [r.as_dict() for r in rows]
    json_path.write_text(json.dumps(data, indent=2, default=nan_to_none) + "\n")
    md_path.write_text(
        "F1 (%) as `vote / model`:\n\n" + families_summary_markdown(rows) + "\nPer class:\n\n" + families_markdown(rows)
    )
    return json_path, md_path

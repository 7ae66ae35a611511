"""Does a retrained model reproduce the shipped one? ``gnmap bench reproduce --model PATH``.

Both models fuse the same held-out scenarios as ``gnmap bench quality`` (same maps, same seeded
tours, no alignment), and each scenario's F1 difference gets a paired block-bootstrap interval
over tiles (:mod:`bench.bootstrap`). Per scenario the verdict is

* ``equivalent`` when the whole 95 % interval lies within ``+-margin`` F1 (an equivalence test:
  "no difference larger than the margin", not merely "no difference detected");
* ``different`` when the interval excludes 0 and is not within the margin;
* ``inconclusive`` otherwise (too few tiles to tell, or an undefined interval).

The candidate *reproduces* the reference when every scenario is ``equivalent``. The default margin,
2 F1 points, is the smallest gap the quality table's claims rest on (the model against ``vote``).
The report also lists where the two cards' configs differ (a retraining with another seed differs
in ``seed`` only) and their training durations.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.bootstrap import F1Difference
from bench.quality import MethodRow, Scenario, run_scenario
from pipeline.eval.metric import nan_to_none
from pipeline.fusion.model_card import ModelCard, read_card

REFERENCE_ROW = "reference"
CANDIDATE_ROW = "candidate"
#: Default equivalence margin, F1 as a fraction (2 points).
DEFAULT_MARGIN_F1 = 0.02


@dataclass(frozen=True, slots=True)
class ReproductionRow:
    """One scenario: both F1 values and the candidate-minus-reference difference."""

    scenario: str
    n_tiles: int
    f1_reference: float
    f1_candidate: float
    difference: F1Difference
    margin_f1: float

    @property
    def verdict(self) -> str:
        """``equivalent``, ``different`` or ``inconclusive`` (see the module docstring)."""
        if self.difference.within(self.margin_f1):
            return "equivalent"
        return "different" if self.difference.excludes_zero else "inconclusive"


@dataclass(frozen=True, slots=True)
class ReproductionReport:
    reference: Path
    candidate: Path
    config_differences: dict[str, tuple[Any, Any]]
    durations_s: tuple[float, float]
    rows: tuple[ReproductionRow, ...]

    @property
    def reproduced(self) -> bool:
        """There is a scenario and every scenario is ``equivalent``."""
        return bool(self.rows) and all(r.verdict == "equivalent" for r in self.rows)

    def as_dict(self) -> dict[str, Any]:
        return {
            "reference": str(self.reference),
            "candidate": str(self.candidate),
            "config_differences": {k: list(v) for k, v in self.config_differences.items()},
            "duration_s": {"reference": self.durations_s[0], "candidate": self.durations_s[1]},
            "reproduced": self.reproduced,
            "scenarios": [
                {
                    "scenario": r.scenario,
                    "F1_reference": nan_to_none(round(r.f1_reference, 5)),
                    "F1_candidate": nan_to_none(round(r.f1_candidate, 5)),
                    **r.difference.as_dict(),
                    "margin_f1": r.margin_f1,
                    "verdict": r.verdict,
                }
                for r in self.rows
            ],
        }

    def markdown(self) -> str:
        diffs = ", ".join(f"`{k}` {a!r} -> {b!r}" for k, (a, b) in self.config_differences.items()) or "none"
        lines = [
            f"Reference `{self.reference.name}` (trained in {self.durations_s[0] / 60:.0f} min), candidate "
            f"`{self.candidate.name}` (trained in {self.durations_s[1] / 60:.0f} min). Config differences: {diffs}.",
            "",
            "| scenario | tiles | F1 reference | F1 candidate | difference | 95 % interval | verdict |",
            "|---|---:|---:|---:|---:|---|---|",
        ]
        for r in self.rows:
            d = r.difference
            lines.append(
                f"| {r.scenario} | {r.n_tiles} | {100 * r.f1_reference:.1f} | {100 * r.f1_candidate:.1f} | "
                f"{100 * d.diff:+.1f} | [{100 * d.low:+.1f}, {100 * d.high:+.1f}] | {r.verdict} |"
            )
        margin = max((r.margin_f1 for r in self.rows), default=DEFAULT_MARGIN_F1)
        verdict = "reproduces" if self.reproduced else "does not (or not demonstrably) reproduce"
        lines += [
            "",
            f"Intervals: paired bootstrap over blocks of 2 x 2 tiles. Equivalent = the whole interval within "
            f"+-{100 * margin:.1f} F1. The candidate {verdict} the reference.",
            "",
        ]
        return "\n".join(lines)


def config_differences(a: ModelCard, b: ModelCard) -> dict[str, tuple[Any, Any]]:
    """Config fields whose values differ between two cards (``None`` where one lacks a field)."""
    keys = sorted(set(a.config) | set(b.config))
    return {k: (a.config.get(k), b.config.get(k)) for k in keys if a.config.get(k) != b.config.get(k)}


def compare_models(
    reference: Path,
    candidate: Path,
    scenarios: Sequence[Scenario],
    margin_f1: float = DEFAULT_MARGIN_F1,
    log: Callable[[str], None] = print,
) -> ReproductionReport:
    """Fuse every scenario with both models and compare their F1 (see the module docstring)."""
    from pipeline.fusion.neural import OnnxFusion

    methods = [MethodRow(REFERENCE_ROW, OnnxFusion(reference)), MethodRow(CANDIDATE_ROW, OnnxFusion(candidate))]
    rows = []
    for scenario in scenarios:
        result = run_scenario(scenario, methods, with_single=False, log=log)
        (_, _, diff), *_ = result.comparisons([(CANDIDATE_ROW, REFERENCE_ROW)])
        ref, cand = result.results[REFERENCE_ROW], result.results[CANDIDATE_ROW]
        rows.append(ReproductionRow(scenario.name, diff.n_tiles, ref.pixel.F1, cand.pixel.F1, diff, margin_f1))
        log(f"[{scenario.name}] reference {100 * ref.pixel.F1:.1f}, candidate {100 * cand.pixel.F1:.1f} F1")
    card_ref, card_cand = read_card(reference), read_card(candidate)
    return ReproductionReport(
        reference,
        candidate,
        config_differences(card_ref, card_cand),
        (card_ref.duration_s, card_cand.duration_s),
        tuple(rows),
    )


def write_reproduction(report: ReproductionReport, out_dir: Path, suffix: str = "") -> tuple[Path, Path]:
    """``reproduce<suffix>.json`` and ``reproduce<suffix>.md`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / f"reproduce{suffix}.json", out_dir / f"reproduce{suffix}.md"
    json_path.write_text(json.dumps(report.as_dict(), indent=2) + "\n")
    md_path.write_text(report.markdown())
    return json_path, md_path

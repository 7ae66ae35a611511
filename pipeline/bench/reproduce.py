"""Does a retrained model reproduce the shipped one? ``gnmap bench reproduce --model PATH``.

Both models fuse the same held-out scenarios as ``gnmap bench quality`` (same maps, same seeded
tours, no alignment), and each scenario's F1 difference gets a paired bootstrap interval over
tiles (:mod:`pipeline.bench.bootstrap`). The candidate *reproduces* the reference on a scenario
when that interval contains 0. The report also lists where the two cards' configs differ (a
retraining with another seed differs in ``seed`` only) and their training durations.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.bench.bootstrap import F1Difference
from pipeline.bench.quality import MethodSpec, Scenario, run_scenario
from pipeline.model_card import ModelCard, read_card

REFERENCE_ROW = "reference"
CANDIDATE_ROW = "candidate"


@dataclass(frozen=True, slots=True)
class ReproductionRow:
    """One scenario: both F1 values and the candidate-minus-reference difference."""

    scenario: str
    n_tiles: int
    f1_reference: float
    f1_candidate: float
    difference: F1Difference

    @property
    def reproduced(self) -> bool:
        return not self.difference.excludes_zero


@dataclass(frozen=True, slots=True)
class ReproductionReport:
    reference: Path
    candidate: Path
    config_differences: dict[str, tuple[Any, Any]]
    durations_s: tuple[float, float]
    rows: tuple[ReproductionRow, ...]

    @property
    def reproduced(self) -> bool:
        """Every scenario's interval contains 0."""
        return all(r.reproduced for r in self.rows)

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
                    "n_tiles": r.n_tiles,
                    "F1_reference": round(r.f1_reference, 5),
                    "F1_candidate": round(r.f1_candidate, 5),
                    "F1_diff": round(r.difference.diff, 5),
                    "low": round(r.difference.low, 5),
                    "high": round(r.difference.high, 5),
                    "confidence": r.difference.confidence,
                    "reproduced": r.reproduced,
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
            "| scenario | tiles | F1 reference | F1 candidate | difference | 95 % interval | reproduced |",
            "|---|---:|---:|---:|---:|---|---|",
        ]
        for r in self.rows:
            d = r.difference
            lines.append(
                f"| {r.scenario} | {r.n_tiles} | {100 * r.f1_reference:.1f} | {100 * r.f1_candidate:.1f} | "
                f"{100 * d.diff:+.1f} | [{100 * d.low:+.1f}, {100 * d.high:+.1f}] | {'yes' if r.reproduced else 'no'} |"
            )
        verdict = "reproduces" if self.reproduced else "does not reproduce"
        lines += ["", f"The candidate {verdict} the reference within the tile-sampling noise.", ""]
        return "\n".join(lines)


def config_differences(a: ModelCard, b: ModelCard) -> dict[str, tuple[Any, Any]]:
    """Config fields whose values differ between two cards (``None`` where one lacks a field)."""
    keys = sorted(set(a.config) | set(b.config))
    return {k: (a.config.get(k), b.config.get(k)) for k in keys if a.config.get(k) != b.config.get(k)}


def compare_models(
    reference: Path,
    candidate: Path,
    scenarios: Sequence[Scenario],
    log: Callable[[str], None] = print,
) -> ReproductionReport:
    """Fuse every scenario with both models and compare their F1 (see the module docstring)."""
    from pipeline.fusion.neural import OnnxFusion

    methods = [MethodSpec(REFERENCE_ROW, OnnxFusion(reference)), MethodSpec(CANDIDATE_ROW, OnnxFusion(candidate))]
    rows = []
    for scenario in scenarios:
        result = run_scenario(scenario, methods, with_single=False, log=log)
        (_, _, diff), *_ = result.comparisons([(CANDIDATE_ROW, REFERENCE_ROW)])
        ref, cand = result.results[REFERENCE_ROW], result.results[CANDIDATE_ROW]
        rows.append(ReproductionRow(scenario.name, diff.n_tiles, ref.pixel.F1, cand.pixel.F1, diff))
        log(f"[{scenario.name}] reference {100 * ref.pixel.F1:.1f}, candidate {100 * cand.pixel.F1:.1f} F1")
    card_ref, card_cand = read_card(reference), read_card(candidate)
    return ReproductionReport(
        reference,
        candidate,
        config_differences(card_ref, card_cand),
        (card_ref.duration_s, card_cand.duration_s),
        tuple(rows),
    )


def write_reproduction(report: ReproductionReport, out_dir: Path) -> tuple[Path, Path]:
    """``reproduce.json`` and ``reproduce.md`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "reproduce.json", out_dir / "reproduce.md"
    json_path.write_text(json.dumps(report.as_dict(), indent=2) + "\n")
    md_path.write_text(report.markdown())
    return json_path, md_path

"""Robustness sweep: F1 when tours are fewer (1, 2, 3, 5 per tile) or noisier (double pose error),
and the precision and recall of each class at each coverage.

Run on every scenario of :func:`bench.suite.scenarios` (the Karlsruhe test patch and the
Argoverse 2 city when their files are available, and the held-out procedural city).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from bench.quality import MethodRow, Scenario, run_scenario
from pipeline.eval.metric import nan_to_none

TOURS_PER_TILE = (1.0, 2.0, 3.0, 5.0)
POSE_ERROR_SCALES = (1.0, 2.0)


def run_sweep(
    out_dir: Path, quick: bool = False, log: Callable[[str], None] = print
) -> dict[str, list[dict[str, float]]]:
    """Writes ``sweep.json``, ``sweep.md`` and ``sweep.png`` to ``out_dir``."""
    from bench.suite import classic_methods, model_methods, scenarios

    methods: list[MethodRow] = classic_methods() + [
        m for m in model_methods() if m.row in ("gnmap w/ pretraining", "gnmap w/ pretraining + alignment")
    ]
    rows: dict[str, list[dict[str, float]]] = {}
    for base in scenarios(quick, log):
        for pose_scale in POSE_ERROR_SCALES:
            for tpt in TOURS_PER_TILE:
                scenario: Scenario = replace(
                    base, tours_per_tile=tpt, simulator=replace(base.simulator, pose_error_scale=pose_scale)
                )
                result = run_scenario(scenario, methods, log=log)
                for row, res in result.results.items():
                    rows.setdefault(f"{base.name}|{row}", []).append(
                        {
                            "tours_per_tile_target": tpt,
                            "tours_per_tile": round(result.mean_tours_per_tile, 2),
                            "pose_error_scale": pose_scale,
                            "F1": res.pixel.F1,
                            "AP": {c.value: nan_to_none(v) for c, v in res.pixel.AP.items()},
                            "AR": {c.value: nan_to_none(v) for c, v in res.pixel.AR.items()},
                        }
                    )
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "sweep.json").write_text(json.dumps(rows, indent=2) + "\n")
    report = sweep_markdown(rows) + "\n" + class_markdown(rows, "AP", "divider")
    (out_dir / "sweep.md").write_text(report)
    plot_sweep(rows, out_dir / "sweep.png")
    log(report)
    return rows


def sweep_markdown(rows: dict[str, list[dict[str, float]]]) -> str:
    header = "| scenario | method | pose error | " + " | ".join(f"{t:g} tours/tile" for t in TOURS_PER_TILE) + " |"
    lines = [header, "|" + "---|" * (3 + len(TOURS_PER_TILE))]
    for key, points in rows.items():
        scenario, method = key.split("|", 1)
        for scale in POSE_ERROR_SCALES:
            pts = sorted(
                (p for p in points if p["pose_error_scale"] == scale), key=lambda p: p["tours_per_tile_target"]
            )
            cells = " | ".join(f"{100 * p['F1']:.1f}" for p in pts)
            lines.append(f"| {scenario} | {method} | x{scale:g} | {cells} |")
    return "\n".join(lines) + "\n"


def class_markdown(rows: dict[str, Any], metric: str, category: str, scale: float = 1.0) -> str:
    """``metric`` (``AP`` or ``AR``) of one class, %, per scenario and method at each coverage
    (pose error ``scale``); ``-`` where undefined."""
    header = f"{metric} {category} (pose error x{scale:g}):\n\n| scenario | method | "
    header += " | ".join(f"{t:g} tours/tile" for t in TOURS_PER_TILE) + " |"
    lines = [header, "|" + "---|" * (2 + len(TOURS_PER_TILE))]
    for key, points in rows.items():
        scenario, method = key.split("|", 1)
        pts = sorted((p for p in points if p["pose_error_scale"] == scale), key=lambda p: p["tours_per_tile_target"])
        values = [p.get(metric, {}).get(category) for p in pts]
        lines.append(
            f"| {scenario} | {method} | " + " | ".join("-" if v is None else f"{100 * v:.1f}" for v in values) + " |"
        )
    return "\n".join(lines) + "\n"


def plot_sweep(rows: dict[str, list[dict[str, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario_names = sorted({k.split("|", 1)[0] for k in rows})
    fig, axes = plt.subplots(1, len(scenario_names), figsize=(6 * len(scenario_names), 4.5), squeeze=False)
    for ax, name in zip(axes[0], scenario_names, strict=True):
        for key, points in rows.items():
            scenario, method = key.split("|", 1)
            if scenario != name:
                continue
            for scale, style in zip(POSE_ERROR_SCALES, ("-", "--"), strict=True):
                pts = sorted((p for p in points if p["pose_error_scale"] == scale), key=lambda p: p["tours_per_tile"])
                ax.plot(
                    [p["tours_per_tile"] for p in pts],
                    [100 * p["F1"] for p in pts],
                    style,
                    marker="o",
                    label=f"{method} (pose error x{scale:g})",
                )
        ax.set_title(name)
        ax.set_xlabel("measured tours per tile")
        ax.set_ylabel("F1 (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

"""What incremental alignment in ``refuse`` gains: new tours aligned against the aligned ones,
instead of fused as reported until the next nightly rebuild.

    gnmap bench incremental-alignment [--quick] [--out docs/results]

Per scenario of the quality table (:func:`bench.suite.scenarios`: the Karlsruhe test
patch when ``../shared/data`` is there, and the unseen procedural city), the simulated tours are
split in order: the first 70 % were aligned by last night's rebuild (jointly), the last 30 %
arrive today. Four maps of all tours are fused with the shipped model (``vote`` without it):

- ``no alignment``: every tour as reported;
- ``refuse, new tours as reported``: yesterday's corrections, the new tours uncorrected (the
  service before incremental alignment);
- ``refuse, new tours aligned``: the new tours aligned against the others held fixed
  (``align_tours(..., fixed=...)``, what ``refuse`` now does);
- ``nightly, all aligned jointly``: every tour re-aligned (the next rebuild).

Each is scored with the paper's metric on every tile, and on the tiles the new tours touch
(where the maps differ); a paired bootstrap over tiles tests the refuse rows' difference.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.bootstrap import paired_f1_difference
from bench.quality import Scenario, footprint_union, simulate_world_tours
from bench.suite import available_models
from pipeline.align.correction import apply_corrections
from pipeline.align.estimator import align_tours
from pipeline.change.config import FreshnessConfig
from pipeline.core.tiles import TileGrid
from pipeline.eval.evaluate import EvaluationResult, evaluate_maps
from pipeline.fusion.base import FusionMethod
from pipeline.raster.observations import tours_by_tile
from pipeline.release.builder import build_full_release, tile_inputs

#: Share of a scenario's tours that arrive after the nightly rebuild.
NEW_SHARE = 0.3
ROWS = (
    "no alignment",
    "refuse, new tours as reported",
    "refuse, new tours aligned",
    "nightly, all aligned jointly",
)


def _method() -> tuple[str, FusionMethod]:
    models = available_models()
    if "gnmap w/ pretraining" in models:
        from pipeline.fusion.neural import OnnxFusion

        return "gnmap w/ pretraining", OnnxFusion(models["gnmap w/ pretraining"])
    from pipeline.fusion.vote import VoteFusion

    return "vote", VoteFusion()


def run(scenario: Scenario, log: Callable[[str], None] = print) -> dict[str, Any]:
    t0 = time.perf_counter()
    world, _ = simulate_world_tours(scenario)
    grid = TileGrid(scenario.road_map.crs)
    n_old = round(len(world) * (1.0 - NEW_SHARE))
    old, new = world[:n_old], world[n_old:]
    last_night = align_tours(old)
    fixed = {c.tour_id: c for c in last_night}
    corrections = {
        "no alignment": None,
        "refuse, new tours as reported": last_night,
        "refuse, new tours aligned": align_tours(world, fixed=fixed),
        "nightly, all aligned jointly": align_tours(world),
    }
    method_name, method = _method()
    maps = {}
    for row, cs in corrections.items():
        if cs is None:
            tours = world
        elif len(cs) < len(world):  # yesterday's corrections, the new tours as reported
            tours = apply_corrections(old, cs) + list(new)
        else:
            tours = apply_corrections(world, cs)
        release = build_full_release(tile_inputs(tours, grid), grid, method, freshness=FreshnessConfig())
        maps[row] = release.map(row)  # as the service publishes it
        log(f"[{scenario.name}] fused: {row}")
    gt = scenario.road_map.elements
    scope = footprint_union(world)
    elements = [e for m in [gt, *maps.values()] for e in m.elements]
    every = grid.keys_covering(elements, margin_m=grid.resolution_m)
    touched = set(tours_by_tile(new, grid)) & set(every)
    results: dict[str, dict[str, EvaluationResult]] = {
        "all tiles": {row: evaluate_maps(maps[row], gt, grid, scope=scope, tiles=every) for row in ROWS},
        "tiles of the new tours": {row: evaluate_maps(maps[row], gt, grid, scope=scope, tiles=touched) for row in ROWS},
    }
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "method": method_name,
        "n_tours": len(world),
        "n_new_tours": len(new),
        "n_tiles": len(every),
        "n_tiles_new_tours": len(touched),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    for scope_name, rows in results.items():
        d = paired_f1_difference(rows["refuse, new tours aligned"], rows["refuse, new tours as reported"])
        out[scope_name] = {
            "rows": {row: {k: round(v, 4) for k, v in _summary(r).items()} for row, r in rows.items()},
            "aligned_minus_reported_f1": d.as_dict(),
        }
    return out


def _summary(r: EvaluationResult) -> dict[str, float]:
    d = r.as_dict()
    return {"mAP": d["mAP"], "mAR": d["mAR"], "F1": d["F1"]}


def markdown(results: list[dict[str, Any]]) -> str:
    lines = [
        "# Incremental alignment in refuse",
        "",
        "Generated by `gnmap bench incremental-alignment` (module docstring: the set-up).",
        "",
    ]
    for r in results:
        lines += [
            f"## {r['scenario']} ({r['method']}; {r['n_tours']} tours, {r['n_new_tours']} new;"
            f" {r['n_tiles']} tiles, {r['n_tiles_new_tours']} touched by new tours)",
            "",
        ]
        for scope_name in ("all tiles", "tiles of the new tours"):
            block = r[scope_name]
            lines += [f"{scope_name}:", "", "| map | mAP | mAR | F1 |", "|---|---:|---:|---:|"]
            for row, v in block["rows"].items():
                lines.append(f"| {row} | {100 * v['mAP']:.1f} | {100 * v['mAR']:.1f} | {100 * v['F1']:.1f} |")
            d = block["aligned_minus_reported_f1"]
            lines += [
                "",
                f"refuse, new tours aligned minus as reported: {100 * d['F1_diff']:+.1f} F1,"
                f" {100 * d['confidence']:.0f} % interval [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"
                f" (paired bootstrap over {d['n_blocks']} blocks of tiles)",
                "",
            ]
    return "\n".join(lines)


def write_report(results: list[dict[str, Any]], out_dir: Path) -> None:
    """``incremental_alignment.json`` and ``.md`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "incremental_alignment.json").write_text(json.dumps(results, indent=2) + "\n")
    (out_dir / "incremental_alignment.md").write_text(markdown(results))

"""The robustness sweep's tables (bench/sweep.py), on synthetic rows."""

from __future__ import annotations

from bench.sweep import POSE_ERROR_SCALES, TOURS_PER_TILE, class_markdown, sweep_markdown


def _rows() -> dict:  # type: ignore[type-arg]
    points = [
        {
            "tours_per_tile_target": t,
            "tours_per_tile": t,
            "pose_error_scale": s,
            "F1": 0.5 + 0.1 * i,
            "AP": {"divider": None if t == 1.0 else 0.25 * i, "boundary": 0.9},
            "AR": {"divider": 0.5},
        }
        for s in POSE_ERROR_SCALES
        for i, t in enumerate(TOURS_PER_TILE)
    ]
    return {"city|vote": points}


def test_the_f1_and_the_class_tables() -> None:
    rows = _rows()
    assert "| city | vote | x1 | 50.0 | 60.0 | 70.0 | 80.0 |" in sweep_markdown(rows)
    table = class_markdown(rows, "AP", "divider")
    assert table.startswith("AP divider (pose error x1):")
    assert "| city | vote | - | 25.0 | 50.0 | 75.0 |" in table  # undefined at 1 tour per tile

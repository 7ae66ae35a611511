"""What a flow command prints when it is done: a few lines for people (``--json``: the full
report for machines). Task-level logs go to the dashboard; ``--verbose`` shows them here too."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def ingest_lines(rows: Iterable[Any]) -> list[str]:
    """One line per file, and one per region it created (as the run's log says them)."""
    return [line for r in rows for line in r.lines()]


def _counts(by_class: Mapping[str, int]) -> str:
    return ", ".join(f"{name} {n:,}" for name, n in sorted(by_class.items()) if n)


def release_lines(stats: Mapping[str, Any]) -> list[str]:
    """One line per region: its release, tiles, features, changes and time."""
    lines = []
    for name, s in stats.items():
        if s.release_id is None:
            lines.append(f"{name}: no tile with new observations, no release ({s.seconds_total:.1f} s)")
            continue
        parts = [f"{name}: release {s.release_id} ({s.kind}, {s.method})"]
        if s.fusion is not None:
            f = s.fusion
            tiles = f.tiles_fused + f.tiles_cached
            parts.append(f"{tiles:,} tiles ({f.tiles_fused:,} fused, {f.tiles_cached:,} cached)")
        if s.publication is not None:
            p = s.publication
            features = _counts(p.features) or "none"
            parts.append(f"{p.n_features:,} features ({features}), {p.n_provisional:,} provisional")
            if p.changes:
                new = sum(p.new_changes.values())
                parts.append(f"changes of the world: {_counts(p.changes)} ({new} new)")
        parts.append(f"{s.seconds_total:.1f} s")
        lines.append("; ".join(parts))
    return lines

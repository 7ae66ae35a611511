"""The main job end to end through Prefect (ephemeral server): ingest, rebuild, refuse, exports."""

from __future__ import annotations

import json
from pathlib import Path

from flows.demo import demo_flow
from pipeline.export.geopackage import read_geopackage


def test_demo_runs_the_whole_pipeline(tmp_path: Path, prefect_api) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "demo"
    summary = demo_flow(out, city_size_m=200.0, city_seed=3, method="vote")
    full, inc = summary["full_release"], summary["incremental_release"]
    assert full["release_id"] == 1 and full["kind"] == "full" and full["n_features"] > 0
    assert inc["release_id"] == 2 and inc["kind"] == "incremental"
    assert 0 < inc["tiles_changed"] <= full["tiles_changed"]
    geo = json.loads((out / "map.geojson").read_text())
    assert len(geo["features"]) == inc["n_features"]
    assert {"category", "feature_id", "release", "n_tours", "confidence"} <= set(geo["features"][0]["properties"])
    layers = read_geopackage(out / "map.gpkg")
    assert sum(len(v) for v in layers.values()) == inc["n_features"]
    assert (out / "preview.png").stat().st_size > 1000
    assert Path(full["preview"]).is_file() and Path(inc["preview"]).parent == out / "previews"
    releases, table = summary["lines"][1], summary["lines"][2]  # what `gnmap demo` prints
    assert releases.startswith("releases: 1 (full, ") and releases.endswith("2 (incremental, one tour more)")
    assert table.startswith("quality against the city's ground truth") and "| release 2 (vote) |" in table
    assert summary["quality"]["F1"] > 0.6  # vote on ~5 tours per tile (the bench measures ~0.9)
    # the read-only commands on the demo's database (no Prefect involved)
    from cli import main

    url = f"sqlite:///{out / 'gnmap.sqlite'}"
    assert main(["releases", "--db", url]) == 0
    assert main(["diff", "1", "2", "--db", url]) == 0
    assert main(["export", "--format", "gpkg", "--release", "1", "--db", url, "--out", str(tmp_path / "r1.gpkg")]) == 0
    assert sum(len(v) for v in read_geopackage(tmp_path / "r1.gpkg").values()) == full["n_features"]
    assert main(["diff", "1", "9", "--db", url]) == 2  # a clear error, not a traceback

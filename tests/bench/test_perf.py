"""``gnmap bench perf``: a smoke run on a tiny city, and the worker-estimate arithmetic."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bench.perf import STAGES, markdown, run_perf, workers_estimate, write_perf


def _report(rebuild_s: float, stages: dict[str, float]) -> dict:  # type: ignore[type-arg]
    run = {
        "size_km2": 2.0, "backend": "postgresql", "tours": 10, "elements": 100, "tiles": 1000, "ingest_s": 1.0,
        "ingest_tours_per_s": 10.0, "ingest_elements_per_s": 100.0, "rebuild_s": rebuild_s,
        "rebuild_tiles_per_s": 1000 / rebuild_s, "release_tiles_per_s": 1.0, "stages_s": stages, "model_share": 0.5,
        "model_floor_s": 1.0, "model_vs_floor": 2.0, "incremental_s": 1.0, "incremental_tiles": 9, "peak_rss_mb": 1.0,
    }  # fmt: skip
    return {"cpu_threads": 2, "floor": {"matmul_gflops_per_s": 1, "flops_base": 1, "flops_per_tour": 1}, "runs": [run]}


def test_workers_estimate_splits_tile_stages_over_workers() -> None:
    # 2 km^2: 360 s of tile-task stages, 40 s once per rebuild -> 1,000 km^2: 180,000 s and 20,000 s
    stages = {"database": 60.0, "rasterization": 20.0, "model": 200.0, "vectorization": 80.0, "alignment": 30.0}
    e = workers_estimate(_report(400.0, stages))
    assert e["tiles"] == pytest.approx(500_000)
    assert e["parallel_s"] == pytest.approx(180_000.0) and e["serial_s"] == pytest.approx(20_000.0)
    assert math.isinf(e["workers"])  # 20,000 s serial > the 7,200 s budget
    assert e["workers_without_alignment"] == math.ceil(180_000 / (7_200 - 5_000))
    small = workers_estimate(_report(400.0, stages), area_km2=100.0)
    assert small["workers"] == math.ceil(18_000 / (7_200 - 2_000))


@pytest.mark.slow
def test_perf_smoke_run_on_a_tiny_city(tmp_path: Path) -> None:
    report = run_perf((0.04,), ("sqlite",), dask_size_km2=None, log=lambda _: None)
    (run,) = report["runs"]
    assert run["tiles"] > 0 and run["rebuild_tiles_per_s"] > 0 and run["ingest_tours_per_s"] > 0
    assert set(STAGES) <= set(run["stages_s"]) | {"stitching"}
    assert run["model_vs_floor"] >= 1.0  # nothing runs faster than its FLOP floor
    assert 0 < run["incremental_tiles"] <= run["tiles"] and run["peak_rss_mb"] > 50
    write_perf(report, tmp_path)
    assert (tmp_path / "perf.png").stat().st_size > 5_000
    text = (tmp_path / "perf.md").read_text()
    assert text == markdown(report) and "1,000 km^2 nightly" in text

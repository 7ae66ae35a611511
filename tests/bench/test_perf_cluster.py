"""The cluster benchmark's report: the 1,000 km^2 estimate and the tables (a synthetic report;
the measurement itself runs in `gnmap bench perf --cluster`, minutes per city)."""

from __future__ import annotations

import math

from bench.perf_cluster import markdown, workers_estimate


def _run(size: float, workers: int, wall: float, align: float, reduce: float, fuse: float, publish: float) -> dict:  # type: ignore[type-arg]
    return {
        "size_km2": size,
        "workers": workers,
        "wall_s": wall,
        "tiles": 100,
        "tours": 10,
        "blocks": 4,
        "passes": 21,
        "s_per_tile": wall / 100,
        "stages_s": {
            "alignment": align,
            "alignment reduce (serial)": reduce,
            "fusion": fuse,
            "publication": publish,
            "publication finish (serial)": 0.4,
            "plan (serial)": 0.0,
        },
        "memory": {"flow_mb": 300.0, "scheduler_mb": 100.0, "workers_mb": [1000.0] * workers},
    }


def test_estimate_divides_task_work_and_adds_the_serial_steps() -> None:
    report = {
        "backend": "sqlite",
        "runs": [_run(1.0, 1, 100.0, 60.0, 6.0, 30.0, 3.6), _run(1.0, 2, 60.0, 40, 6, 15, 3.6)],
    }
    e = workers_estimate(report, area_km2=1000.0, hours=2.0)
    assert math.isclose(e["parallel_s"], (60.0 - 6.0 + 30.0 + 3.6 - 0.4) * 1000)  # worker-seconds
    assert math.isclose(e["serial_s"], (6.0 + 0.4) * 1000)
    assert e["workers"] == math.ceil(e["parallel_s"] / (7200 - 6400))
    text = markdown(report)
    assert "2 x 1 thread vs 1 x 1 thread: 1.67x" in text and "1,000 km^2" in text
    # 2.3 h of serial steps: no number of workers fits 2 h
    slow = {"backend": "sqlite", "runs": [_run(1.0, 1, 100.0, 60.0, 8.3, 30.0, 3.6)]}
    assert math.isinf(workers_estimate(slow)["workers"])


def test_a_report_from_before_the_waves_counts_its_publication_as_serial() -> None:
    run = _run(1.0, 1, 100.0, 60.0, 1.0, 30.0, 0.0)
    run["stages_s"] = {k: v for k, v in run["stages_s"].items() if not k.startswith("publication")}
    run["stages_s"]["stitch + publish (serial)"] = 3.0
    e = workers_estimate({"backend": "sqlite", "runs": [run]})
    assert math.isclose(e["serial_s"], (1.0 + 3.0) * 1000) and math.isclose(e["parallel_s"], 89.0 * 1000)
    assert "| 3 | 4 (1, 3, 0) |" in markdown({"backend": "sqlite", "runs": [run]})

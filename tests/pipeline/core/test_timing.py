"""Stage timing: nothing is recorded outside a collection, nested collections are separate."""

from __future__ import annotations

import time

from pipeline.core.timing import StageTimes, collect_stage_times, count, timed


def test_stages_add_up_only_inside_a_collection() -> None:
    with timed("model"):  # not collected: no error, no state
        pass
    with collect_stage_times() as times:
        for _ in range(3):
            with timed("model"):
                time.sleep(0.01)
        count("model.tiles", 4)
        count("model.tiles", 2)
    assert set(times.seconds) == {"model"}
    assert 0.03 <= times.seconds["model"] < 1.0  # three 10 ms sleeps; generous upper bound for a loaded machine
    assert times.counts == {"model.tiles": 6}


def test_inner_collection_does_not_leak_into_the_outer_one() -> None:
    with collect_stage_times() as outer:
        with collect_stage_times() as inner, timed("database"):
            pass
        with timed("stitching"):
            pass
    assert set(inner.seconds) == {"database"}
    assert set(outer.seconds) == {"stitching"}


def test_merge_accepts_a_serialised_report() -> None:
    a = StageTimes({"model": 1.0}, {"model.tiles": 2})
    a.merge({"seconds": {"model": 0.5, "database": 0.25}, "counts": {"model.tiles": 3}})
    a.merge(StageTimes({"database": 0.25}))
    assert a.seconds == {"model": 1.5, "database": 0.5}
    assert a.counts == {"model.tiles": 5}

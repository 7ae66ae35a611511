"""The typed run stats: what is stored with a release keeps its flat keys, a stored alignment run
reads back (a newer writer's keys ignored), and a report is plain JSON."""

from __future__ import annotations

import json

import pytest

from service.stats import (
    AlignmentRunStats,
    AlignmentStats,
    ChangesReport,
    FusionStats,
    PublicationStats,
    ReleaseStats,
)

FUSION = FusionStats(3, 6, 0.5, 2.0, "in process", ("host:1",), {"model": 1.5}, {"model.tiles": 3})
PUBLISHED = PublicationStats(
    features={"divider": 7, "ped_crossing": 2},
    provisional={"divider": 3},
    features_copied=6,
    features_copied_in_db=5,
    tiles_changed=2,
    tiles_fused_or_cached=9,
    seconds_stitch_publish=1.235,
    changes={"removed": 1},
    new_changes={"removed": 1},
)


def test_a_releases_record_keeps_the_stored_flat_keys() -> None:
    record = ReleaseStats("ka", "full", "vote", 4, FUSION, PUBLISHED).record()
    assert record == {
        "region": "ka",
        "method": "vote",
        "kind": "full",
        "tiles_fused": 3,
        "tiles_cached": 6,
        "seconds_plan": 0.5,
        "seconds_fuse": 2.0,
        "tile_workers": "in process",
        "tile_worker_processes": ["host:1"],
        "seconds_fuse_by_stage": {"model": 1.5},
        "fuse_counts": {"model.tiles": 3},
        "features": {"divider": 7, "ped_crossing": 2},
        "n_features": 9,
        "provisional": {"divider": 3},
        "n_provisional": 3,
        "features_copied": 6,
        "features_copied_in_db": 5,
        "tiles_changed": 2,
        "tiles_fused_or_cached": 9,
        "seconds_stitch_publish": 1.235,
        "changes": {"removed": 1},
        "new_changes": {"removed": 1},
        "publication_areas": 0,
        "publication_waves": 0,
        "seconds_publish_finish": 0.0,
    }


def test_a_stored_alignment_run_reads_back_and_ignores_keys_it_does_not_know() -> None:
    run = AlignmentRunStats(tours=10, new_tours=10, blocks=20, passes=4, aligned=9, converged=True)
    assert AlignmentRunStats.from_record(run.record()) == run
    assert AlignmentRunStats.from_record(run.record() | {"from_a_newer_writer": 1}) == run
    assert AlignmentRunStats.from_record(None) == AlignmentRunStats()


def test_a_report_is_plain_json_and_a_missing_stat_fails_loudly() -> None:
    alignment = AlignmentStats(1, AlignmentRunStats(tours=2), 2, ("host:1",), 1.0, 0.5, 0.4, 3.0)
    stats = ReleaseStats("ka", "full", "vote", 4, FUSION, PUBLISHED, alignment, "p.png", ChangesReport(1, 1))
    report = json.loads(json.dumps(stats.report()))
    assert report["alignment"]["run"]["tours"] == 2 and report["changes_report"]["open_changes"] == 1
    assert report["n_features"] == 9 and report["release_id"] == 4
    nothing = ReleaseStats("ka", "incremental", "vote")  # no tile had new observations
    assert nothing.report()["release_id"] is None and "n_features" not in nothing.record()
    with pytest.raises(AttributeError):
        _ = PUBLISHED.n_feature  # type: ignore[attr-defined]  # a misspelt stat is an error, not 0

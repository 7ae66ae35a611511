"""The terminal side of the flows' progress (cli/progress.py) and the commands' summaries
(cli/summary.py)."""

from __future__ import annotations

import io

import pytest

from cli.progress import Bars, PlainLines
from cli.summary import ingest_lines, release_lines
from flows.progress import ProgressEvent
from service.stats import FusionStats, IngestStats, PublicationStats, RegionIngest, ReleaseStats


def test_plain_lines_say_each_stage_once_when_it_finishes() -> None:
    out = io.StringIO()
    lines = PlainLines(out)
    lines(ProgressEvent("release 3 (default)", "tiles fused", 0, 31))
    lines(ProgressEvent("release 3 (default)", "tiles fused", 16, 31))
    assert out.getvalue() == ""
    lines(ProgressEvent("release 3 (default)", "tiles fused", 31, 31, finished=True))
    (line,) = out.getvalue().splitlines()
    assert line.startswith("gnmap: release 3 (default): tiles fused 31/31 in ") and line.endswith(" s")


def test_bars_show_done_of_total_per_stage() -> None:
    out = io.StringIO()
    bars = Bars(out)
    with bars.progress:
        bars(ProgressEvent("ingest", "files", 0, 2))
        bars(ProgressEvent("ingest", "files", 1, 2))
        bars(ProgressEvent("release 1 (x)", "tiles fused", 5, 9))
        bars(ProgressEvent("ingest", "files", 2, 2, finished=True))
    text = out.getvalue()
    assert "ingest: files" in text and "2/2" in text and "release 1 (x): tiles fused" in text and "5/9" in text


def test_a_stage_that_ends_early_ends_with_a_full_bar() -> None:
    out = io.StringIO()
    bars = Bars(out)
    with bars.progress:
        bars(ProgressEvent("alignment (x)", "passes", 11, 21))
        bars(ProgressEvent("alignment (x)", "passes", 11, 21, finished=True))  # converged
        (task,) = bars.progress.tasks
        assert task.finished and task.completed == task.total == 11


def test_ingest_lines() -> None:
    row = IngestStats("a.jsonl", 3, 1, 0, 2, 7, ("city",), {"city": RegionIngest(3, 7)})
    assert ingest_lines([row]) == [
        "a.jsonl: 3 ingested, 1 unchanged, 0 replaced, 2 rejected; regions city",
        "created region 'city' (auto: a tour lay in no region)",
    ]


def test_release_lines_one_per_region() -> None:
    fusion = FusionStats(1200, 457, seconds_plan=1.0, seconds_fuse=80.0, tile_workers="local", tile_worker_processes=())
    publication = PublicationStats(
        features={"divider": 2000, "boundary": 2092, "ped_crossing": 120},
        provisional={"divider": 10},
        features_copied=0,
        features_copied_in_db=0,
        tiles_changed=1657,
        tiles_fused_or_cached=1657,
        seconds_stitch_publish=3.0,
        changes={"removed": 2, "added": 1},
        new_changes={"removed": 1},
    )
    stats = {
        "karlsruhe": ReleaseStats("karlsruhe", "full", "gnmap", 12, fusion, publication, seconds_total=85.25),
        "berlin": ReleaseStats("berlin", "incremental", "gnmap", None, seconds_total=0.5),
    }
    assert release_lines(stats) == [
        "karlsruhe: release 12 (full, gnmap); 1,657 tiles (1,200 fused, 457 cached); 4,212 features (boundary 2,092,"
        " divider 2,000, ped_crossing 120), 10 provisional; changes of the world: added 1, removed 2 (1 new); 85.2 s",
        "berlin: no tile with new observations, no release (0.5 s)",
    ]


def test_the_run_link_is_printed_only_where_the_server_outlives_the_command(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import uuid
    from types import SimpleNamespace

    import cli.common

    state = SimpleNamespace(state_details=SimpleNamespace(flow_run_id=uuid.UUID(int=7)))
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    cli.common._print_run_link(state)
    assert "/v2/runs/flow-run/00000000-0000-0000-0000-000000000007" in capsys.readouterr().err
    monkeypatch.setattr(cli.common, "_temporary_server", True)  # GNMAP_PREFECT_SERVER=temporary
    cli.common._print_run_link(state)
    assert capsys.readouterr().err == ""

"""A stage's progress goes to the run's progress artifact and to this process's watchers."""

from __future__ import annotations

from typing import Any

import pytest

import flows.progress
from flows.progress import ProgressEvent, StageProgress, watching


@pytest.fixture()
def artifacts(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, Any]]:
    calls: list[tuple[str, Any]] = []
    monkeypatch.setattr(flows.progress, "create_progress_artifact", lambda **kw: calls.append(("create", kw)) or "a1")
    monkeypatch.setattr(flows.progress, "update_progress_artifact", lambda **kw: calls.append(("update", kw)))
    return calls


def test_the_same_counts_reach_the_artifact_and_the_watchers(artifacts: list[tuple[str, Any]]) -> None:
    seen: list[ProgressEvent] = []
    with watching(seen.append):
        progress = StageProgress("release 3 (default)", "tiles fused", 4)
        progress.advance(2)
        progress.advance()
        progress.finish()
    progress.advance()  # after the block: no watcher
    assert [(e.done, e.total, e.finished) for e in seen] == [(0, 4, False), (2, 4, False), (3, 4, False), (3, 4, True)]
    assert artifacts[0] == ("create", {"progress": 0.0, "description": "release 3 (default): tiles fused"})
    assert [kw["progress"] for what, kw in artifacts[1:]] == [50.0, 75.0, 100.0, 100.0]


def test_an_empty_stage_is_complete_and_a_failing_watcher_does_not_fail_the_run(
    artifacts: list[tuple[str, Any]],
) -> None:
    def broken(event: ProgressEvent) -> None:
        raise BrokenPipeError("the terminal went away")

    with watching(broken):
        progress = StageProgress("ingest", "files", 0)
        progress.advance(0)
        progress.finish()
    assert [kw["progress"] for what, kw in artifacts[1:]] == [100.0, 100.0]

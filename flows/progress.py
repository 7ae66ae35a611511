"""Progress of a flow's long stages, counted once and shown twice: as the run's progress artifact
on the dashboard, and to whatever watches in this process (the ``gnmap`` command's terminal bars,
``cli/progress.py``). The counts are the flow process's own (it collects the tasks' futures), so
they are the same on one process and on a Dask cluster."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass

from prefect.artifacts import create_progress_artifact, update_progress_artifact


@dataclass(frozen=True, slots=True)
class ProgressEvent:
    """``stage`` (e.g. "tiles fused") of ``scope`` (e.g. "release 12 (default)") is at ``done`` of
    ``total``; ``finished`` once, at the end."""

    scope: str
    stage: str
    done: int
    total: int
    finished: bool = False


Watcher = Callable[[ProgressEvent], None]
_watchers: list[Watcher] = []


@contextmanager
def watching(watcher: Watcher) -> Iterator[None]:
    """Send this process's progress events to ``watcher`` for the ``with`` block."""
    _watchers.append(watcher)
    try:
        yield
    finally:
        _watchers.remove(watcher)


class StageProgress:
    """One stage's progress: a progress artifact in the flow run, and events to the watchers."""

    def __init__(self, scope: str, stage: str, total: int) -> None:
        self.scope, self.stage, self.total, self.done = scope, stage, max(total, 0), 0
        self._artifact = create_progress_artifact(progress=0.0, description=f"{scope}: {stage}")
        self._tell(finished=False)

    def advance(self, done: int | None = None) -> None:
        """One more unit done (or ``done`` units in all)."""
        self.done = self.done + 1 if done is None else done
        percent = 100.0 * min(self.done, self.total) / self.total if self.total else 100.0
        update_progress_artifact(artifact_id=self._artifact, progress=percent)
        self._tell(finished=False)

    def finish(self) -> None:
        update_progress_artifact(artifact_id=self._artifact, progress=100.0)
        self._tell(finished=True)

    def _tell(self, finished: bool) -> None:
        event = ProgressEvent(self.scope, self.stage, self.done, self.total, finished)
        for watcher in list(_watchers):
            with suppress(Exception):  # a terminal that went away must not fail the run
                watcher(event)

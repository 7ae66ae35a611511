"""The terminal side of ``flows.progress``: a bar per stage (done / total, elapsed, time left)
on an interactive terminal, one line per finished stage otherwise (logs, CI)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO


class PlainLines:
    """One line per finished stage: ``gnmap: release 3 (default): tiles fused 31/31 in 4.2 s``."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self._started: dict[tuple[str, str], float] = {}

    def __call__(self, event: Any) -> None:
        key = (event.scope, event.stage)
        started = self._started.setdefault(key, time.monotonic())
        if event.finished:
            seconds = time.monotonic() - self._started.pop(key, started)
            line = f"gnmap: {event.scope}: {event.stage} {event.done}/{event.total} in {seconds:.1f} s\n"
            self.stream.write(line)  # not print(): a flow with log_prints turns that into a log record
            self.stream.flush()


class Bars:
    """A rich bar per stage, kept on screen when it finishes."""

    def __init__(self, stream: TextIO) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            console=Console(file=stream),
        )
        self._tasks: dict[tuple[str, str], Any] = {}

    def __call__(self, event: Any) -> None:
        key = (event.scope, event.stage)
        if key not in self._tasks:
            self._tasks[key] = self.progress.add_task(f"{event.scope}: {event.stage}", total=event.total)
        self.progress.update(self._tasks[key], completed=event.done, total=event.total)
        if event.finished:
            # a stage that ends early is done (the alignment converged before its last pass):
            # a full bar, its count saying how far it went
            self.progress.update(self._tasks.pop(key), total=max(event.done, 1), completed=max(event.done, 1))


@contextmanager
def terminal_progress(stream: TextIO | None = None) -> Iterator[None]:
    """Show the flows' progress on ``stream`` (default stderr) for the ``with`` block."""
    from flows.progress import watching

    out = stream or sys.stderr
    if out.isatty():
        bars = Bars(out)
        with bars.progress, watching(bars):
            yield
    else:
        with watching(PlainLines(out)):
            yield

"""A progress bar with rate and ETA (rich, on stderr), silent under ``--quiet``."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.progress import Progress as _RichProgress


class Progress:
    """Counts units of work (agent steps, runs); redraws at most every ``every`` units."""

    def __init__(self, total: int, label: str, enabled: bool = True, done: int = 0,
                 every: int = 200):
        self.enabled = enabled
        self.every = every
        self.total = total
        self._last = done
        if not enabled:
            return
        self._p = _RichProgress(TextColumn("{task.description}"), BarColumn(),
                                MofNCompleteColumn(), TextColumn("[{task.fields[rate]}/s]"),
                                TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                                console=Console(stderr=True))
        self._p.start()
        self._task = self._p.add_task(label, total=total, completed=done, rate="-")

    def update(self, done: int) -> None:
        if not self.enabled or (done - self._last < self.every and done != self.total):
            return
        self._last = done
        self._p.update(self._task, completed=done)
        speed = self._p.tasks[0].speed
        self._p.update(self._task, rate=f"{speed:,.0f}" if speed else "-")

    def close(self) -> None:
        if self.enabled:
            self._p.stop()

"""Live progress of a run: simulator steps, phase, return, steps/s and ETA (rich), and a log line a chunk."""

from __future__ import annotations

import logging
import math
import sys

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

log = logging.getLogger("evoctl.progress")


class ProgressReporter:
    def __init__(self, total: int, done: int = 0, title: str = "train"):
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            disable=not sys.stderr.isatty(),
        )
        self._task = self._progress.add_task(title, total=total, completed=done, status="compiling")
        self._title = title
        self._total = total
        self._seen: set[str] = set()  # phases reported so far
        self._timed_steps = 0
        self._timed_seconds = 0.0

    def __enter__(self):
        self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self._progress.__exit__(*exc)

    def update(
        self, sim_steps: int, phase: str, section: int, value: float, steps: int, seconds: float
    ) -> None:
        """After a chunk of `steps` simulator steps that took `seconds`. The ETA is the steps left at the
        mean rate of the chunks so far but each phase's first in this process, which include its
        compilation; until both phases have a second chunk the ETA counts what it has, marked "~"."""
        first = phase not in self._seen
        self._seen.add(phase)
        if not first:
            self._timed_steps += steps
            self._timed_seconds += seconds
        what = "return" if phase == "ppo" else "fitness"
        shown = f"{value:.3f}" if math.isfinite(value) else "n/a"
        rate = steps / max(seconds, 1e-9)
        compiling = " (incl. compile)" if first else ""
        status = f"{phase} s{section} {what} {shown} {rate / 1e3:.1f}k sim steps/s{compiling}"
        self._progress.update(self._task, completed=sim_steps, status=status)
        left = self._total - sim_steps
        if self._timed_seconds > 0:
            eta = f"{'~' * (len(self._seen) < 2)}{left * self._timed_seconds / self._timed_steps:.0f} s"
        else:
            eta = "after compilation" if left else "0 s"
        log.info("%s %5.1f%% %s | ETA %s", self._title, 100 * sim_steps / self._total, status, eta)

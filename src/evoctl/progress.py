"""Live progress of a run: simulator steps, phase, return, steps/s and ETA (rich), and a log line a chunk."""

from __future__ import annotations

import logging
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

    def __enter__(self):
        self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self._progress.__exit__(*exc)

    def update(self, sim_steps: int, phase: str, section: int, value: float, steps_per_s: float) -> None:
        what = "return" if phase == "ppo" else "fitness"
        status = f"{phase} s{section} {what} {value:.3f} {steps_per_s / 1e3:.1f}k sim steps/s"
        self._progress.update(self._task, completed=sim_steps, status=status)
        eta = (self._total - sim_steps) / max(steps_per_s, 1e-9)
        log.info("%s %5.1f%% %s | ETA %.0f s", self._title, 100 * sim_steps / self._total, status, eta)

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
    def __init__(
        self,
        total: int,
        done: int = 0,
        title: str = "train",
        phases: tuple[str, ...] = ("ppo",),
        sections: int | None = None,
    ):
        """phases: those the run has ("ppo", and "pgpe" where the low level trains); sections: the run's,
        shown as "s4/8" for section index 3 (counted from 1, as "section 4/8 done" and checkpoint 4 are)."""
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
        self._sections = sections
        self._total = total
        self._phases = set(phases)
        self._compiled: set[tuple[str, int]] = set()  # (phase, chunk steps) seen: compiled in this process
        self._timed_phases: set[str] = set()
        self._timed_steps = 0
        self._timed_seconds = 0.0

    def __enter__(self):
        self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self._progress.__exit__(*exc)

    def includes_compile(self, phase: str, steps: int, compiled: bool = False) -> bool:
        """Whether `update`, called next with this chunk, counts its time as including the compilation: the
        phase's first chunk of `steps` in this process, unless `compiled` (ahead, on another thread)."""
        return (phase, steps) not in self._compiled and not compiled

    def update(
        self,
        sim_steps: int,
        phase: str,
        section: int,
        value: float,
        steps: int,
        seconds: float,
        compiled: bool = False,
    ) -> None:
        """After a chunk of `steps` simulator steps that took `seconds`. The ETA is the steps left at the
        mean rate of the chunks so far, leaving out each phase's first chunk of each size in this process
        (it includes the compilation) unless `compiled` says the phase was compiled before the chunk began
        (ahead, on another thread); marked "~" until every phase has a timed chunk."""
        compiling = self.includes_compile(phase, steps, compiled)
        self._compiled.add((phase, steps))
        if not compiling:
            self._timed_phases.add(phase)
            self._timed_steps += steps
            self._timed_seconds += seconds
        what = "return" if phase == "ppo" else "fitness"
        shown = f"{value:.3f}" if math.isfinite(value) else "n/a"
        rate = steps / max(seconds, 1e-9)
        of = "" if self._sections is None else f"/{self._sections}"
        status = f"{phase} s{section + 1}{of} {what} {shown} {rate / 1e3:.1f}k sim steps/s"
        status += " (incl. compile)" if compiling else ""
        self._progress.update(self._task, completed=sim_steps, status=status)
        left = self._total - sim_steps
        if not left:
            eta = "0 s"
        elif self._timed_seconds > 0:
            rough = "~" * (not self._phases <= self._timed_phases)
            eta = f"{rough}{left * self._timed_seconds / self._timed_steps:.0f} s"
        else:
            eta = "after compilation"
        log.info("%s %5.1f%% %s | ETA %s", self._title, 100 * sim_steps / self._total, status, eta)

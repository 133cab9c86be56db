"""Live progress of a run: simulator steps, phase, return, steps/s and ETA (rich), and a log line a chunk."""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Callable

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

log = logging.getLogger("evoctl.progress")


class ProgressReporter:
    def __init__(
        self,
        left: dict[str, int],
        done: int = 0,
        title: str = "train",
        sections: int | None = None,
        clock: Callable[[], float] = time.perf_counter,
        terminal: bool | None = None,
    ):
        """left: the simulator steps each phase of the run has still to step ("ppo", and "pgpe" where the low
        level trains); done: those stepped before (a resume's); sections: the run's, shown as "s4/8" for
        section index 3 (counted from 1, as "section 4/8 done" and checkpoint 4 are).

        The bar draws on stderr, shown only where stderr is a terminal (`terminal`: None asks stderr; rich's
        FORCE_COLOR does not count, lest a log file get the bar's codes); while it runs, the log's own
        console handlers (Hydra's, on stdout) write through rich, above the bar, where they would otherwise
        draw over it."""
        console = Console(stderr=True, force_terminal=sys.stderr.isatty() if terminal is None else terminal)
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            TextColumn("ETA {task.fields[eta]}"),
            console=console,
            disable=not console.is_terminal,
            redirect_stdout=sys.stdout.isatty(),  # into a file, stdout is not the bar's terminal
        )
        self._left = {phase: int(steps) for phase, steps in left.items()}
        self._total = done + sum(self._left.values())
        self._task = self._progress.add_task(
            title, total=self._total, completed=done, status="compiling", eta="after compilation"
        )
        self._title = title
        self._sections = sections
        self._clock = clock
        self._compiled: set[tuple[str, int]] = set()  # (phase, chunk steps) seen: compiled in this process
        self._timed: dict[str, list[float]] = {}  # phase -> [steps, seconds] of its chunks without compiling
        self._last: float | None = None  # the clock at the last update
        self._between = [0.0, 0]  # seconds outside the chunks since the first update, and the steps meanwhile
        self._moved: list[tuple[logging.StreamHandler, object]] = []

    def __enter__(self):
        streams = sys.stdout, sys.stderr
        self._progress.__enter__()
        for handler in logging.getLogger().handlers:
            if type(handler) is not logging.StreamHandler:  # a FileHandler is one too
                continue
            for before, now in zip(streams, (sys.stdout, sys.stderr), strict=True):
                if handler.stream is before and now is not before:  # rich's proxy, printing above the bar
                    self._moved.append((handler, handler.setStream(now)))
        return self

    def __exit__(self, *exc):
        for handler, stream in reversed(self._moved):
            handler.setStream(stream)
        self._moved.clear()
        return self._progress.__exit__(*exc)

    def includes_compile(self, phase: str, steps: int, compiled: bool = False) -> bool:
        """Whether `update`, called next with this chunk, counts its time as including the compilation: the
        phase's first chunk of `steps` in this process, unless `compiled` (ahead, on another thread)."""
        return (phase, steps) not in self._compiled and not compiled

    def eta(self) -> str:
        """The time left: each phase's steps left at its own rate (chunks that compiled left out), plus the
        time between chunks (checkpoint saves, the host's work) at its rate per step so far; "~" while a
        phase with steps left has no timed chunk yet (the other phases' rate stands in for it)."""
        left = sum(self._left.values())
        if not left:
            return "0 s, then the final evaluation"
        timed = {phase: (steps, s) for phase, (steps, s) in self._timed.items() if s > 0}
        if not timed:
            return "after compilation"
        overall = sum(steps for steps, _ in timed.values()) / sum(s for _, s in timed.values())
        rates = {phase: steps / s for phase, (steps, s) in timed.items()}
        seconds = sum(steps / rates.get(phase, overall) for phase, steps in self._left.items())
        rough = any(steps and phase not in rates for phase, steps in self._left.items())
        gaps, gap_steps = self._between
        seconds += left * gaps / gap_steps if gap_steps else 0.0
        return f"{'~' * rough}{seconds:.0f} s"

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
        """After a chunk of `steps` simulator steps of `phase` that took `seconds`; the chunk's time counts
        toward the phase's rate unless it included the compilation (`includes_compile`)."""
        now = self._clock()
        compiling = self.includes_compile(phase, steps, compiled)
        self._compiled.add((phase, steps))
        if not compiling:
            rate = self._timed.setdefault(phase, [0, 0.0])
            rate[0] += steps
            rate[1] += seconds
        if self._last is not None:
            self._between[0] += max(now - self._last - seconds, 0.0)
            self._between[1] += steps
        self._last = now
        self._left[phase] = max(self._left.get(phase, 0) - steps, 0)
        what = "return" if phase == "ppo" else "fitness"
        shown = f"{value:.3f}" if math.isfinite(value) else "n/a"
        rate = steps / max(seconds, 1e-9)
        of = "" if self._sections is None else f"/{self._sections}"
        status = f"{phase} s{section + 1}{of} {what} {shown} {_rate(rate)} sim steps/s"
        status += " (incl. compile)" if compiling else ""
        eta = self.eta()
        self._progress.update(self._task, completed=sim_steps, status=status, eta=eta)
        log.info("%s %5.1f%% %s | ETA %s", self._title, 100 * sim_steps / self._total, status, eta)


def _rate(per_s: float) -> str:
    """A rate in 3 or 4 figures: 45, 12.3k, 11.57M."""
    if per_s >= 1e6:
        return f"{per_s / 1e6:.2f}M"
    return f"{per_s / 1e3:.1f}k" if per_s >= 1e3 else f"{per_s:.0f}"

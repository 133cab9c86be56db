"""The `evoctl eval` command line, checked without JAX: its arguments, the runs they name, the output
directory and a `reference=` CSV. A bad one is refused in about a second, before the evaluation's imports."""

from __future__ import annotations

import dataclasses
import glob
import sys
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from evoctl import scores
from evoctl.config import check_seed
from evoctl.rundir import CHECKPOINT_DIR, CONFIG_FILE, VERSIONS_FILE, is_run_dir, why_not_creatable

VALID_ARGS = ("runs", "episodes", "out", "seed", "checkpoint", "reference", "overwrite")
USAGE = """usage: evoctl eval runs=<dirs or globs>[,...] [episodes=128] [out=eval] [seed=0]
                   [checkpoint=latest] [reference=<csv>] [overwrite=false]

  runs       run directories (config.yaml and checkpoints/ or versions.json) or sweep directories holding
             them; comma-separated, globs allowed (quote them), may be repeated
  episodes   evaluation episodes per checkpoint (positive int)
  out        output directory: episodes.csv, summary.csv, aggregate.csv, differences.csv, table.md,
             scores.png, curves, eval.json
  seed       the evaluation seed: episode keys are split from it, the same for every run
  checkpoint latest (each run's latest complete checkpoint) or N: each run's checkpoint N (its sections
             trained), to score every run at the same point of training; a run without it is skipped
  reference  a CSV of fixed J_random / J_best per env (env, random_return, best_baseline_return), e.g. an
             earlier summary.csv, to compare across sweeps
  overwrite  true to replace existing outputs in out
"""
OUTPUT_FILES = (
    "episodes.csv",
    "summary.csv",
    "aggregate.csv",  # each method's mean and median over the envs and IQM over the runs, bootstrap CIs
    "differences.csv",  # each method against its env's best baseline: CIs paired by episode and over seeds
    "table.md",
    "scores.png",
    "curves.csv",
    "curves.png",  # the training curves against PPO's simulator steps
    "curves_sim_steps.png",  # and against all simulator steps (PGPE's too)
    "eval.json",  # the call's record: its arguments, the runs scored and skipped, versions and git commit
)
RANDOM_CACHE_FILE = "random_reference.csv"
LOG_FILE = "eval.log"
MAX_SEARCH_DEPTH = 8  # how deep below a runs= path to look for run directories


class UsageError(ValueError):
    """A bad `evoctl eval` command line; raised before any JAX work."""


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    runs: tuple[str, ...]
    episodes: int = 128
    out: Path = Path("eval")
    seed: int = 0
    checkpoint: int | None = None  # the checkpoint step to score in every run; None: each one's latest
    reference: Path | None = None
    overwrite: bool = False


def _parse_int(key: str, value: str, minimum: int) -> int:
    try:
        number = int(value)
    except ValueError:
        raise UsageError(f"{key}={value!r}: must be an integer") from None
    if number < minimum:
        raise UsageError(f"{key}={number}: must be {'positive' if minimum == 1 else f'>= {minimum}'}")
    return number


def _parse_checkpoint(value: str) -> int:
    try:
        return _parse_int("checkpoint", value, 1)
    except UsageError as err:
        raise UsageError(f"{err} (a checkpoint step: the sections it was trained for), or latest") from None


def _parse_bool(key: str, value: str) -> bool:
    words = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
    if value.lower() not in words:
        raise UsageError(f"{key}={value!r}: must be true or false")
    return words[value.lower()]


def _exists(path: str) -> bool:
    """Path(path).exists(), False for a name the system refuses (longer than 255 bytes: ENAMETOOLONG)."""
    try:
        return Path(path).exists()
    except OSError:
        return False


def parse_args(argv: Sequence[str]) -> EvalArgs:
    """`key=value` arguments -> EvalArgs. `runs` accumulates over repeats and commas; others: last wins."""
    runs: list[str] = []
    values: dict[str, object] = {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in VALID_ARGS:
            path = " (a path is given as runs=<it>)" if not sep and ("/" in arg or _exists(arg)) else ""
            raise UsageError(f"unknown argument {arg!r}{path}; valid arguments: {', '.join(VALID_ARGS)}")
        if key == "runs":
            runs += [part for part in value.split(",") if part]
        elif key == "episodes":
            values[key] = _parse_int(key, value, 1)
        elif key == "seed":
            values[key] = _parse_int(key, value, 0)
            try:
                check_seed(values[key])
            except ValueError as err:
                raise UsageError(str(err)) from None
        elif key == "checkpoint":
            values[key] = None if value.lower() == "latest" else _parse_checkpoint(value)
        elif key == "overwrite":
            values[key] = _parse_bool(key, value)
        elif not value:
            raise UsageError(f"{key}= needs a value")
        else:
            values[key] = Path(value)
    if not runs:
        raise UsageError("runs= is required: run or sweep directories (comma-separated, globs allowed)")
    return EvalArgs(runs=tuple(runs), **values)


def _find_in(path: Path, depth: int) -> list[Path]:
    if is_run_dir(path):
        return [path]
    if depth == 0 or not path.is_dir():
        return []
    children = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    return [run for child in children for run in _find_in(child, depth - 1)]


def find_runs(patterns: Sequence[str]) -> tuple[list[Path], list[str]]:
    """Run directories under `patterns` (runs themselves, or sweeps holding them at any depth up to
    MAX_SEARCH_DEPTH), resolved, deduplicated and sorted; plus one problem line per pattern that has none."""
    runs: dict[Path, None] = {}
    problems = []
    for pattern in patterns:
        expanded = str(Path(pattern).expanduser())
        literal = Path(expanded).exists() or not glob.has_magic(expanded)  # a run named "...=[64_64]"
        matches = [expanded] if literal else sorted(glob.glob(expanded))
        matches = [Path(m) for m in matches if Path(m).exists()]
        if not matches:
            missing = "no such file or directory" if literal else "matches nothing"
            problems.append(f"runs={pattern}: {missing}")
            continue
        if not literal:  # a glob's files (a sweep's multirun.yaml beside its runs) are not runs it meant
            if not (matches := [m for m in matches if m.is_dir()]):
                problems.append(f"runs={pattern}: matches no directory")
                continue
        for path in matches:
            found = _find_in(path, MAX_SEARCH_DEPTH)
            if not found:
                problems.append(
                    f"{path}: no evoctl run here (a run directory holds {CONFIG_FILE} and "
                    f"{CHECKPOINT_DIR}/ or {VERSIONS_FILE}; a sweep directory holds "
                    "run directories)"
                )
            runs.update((run.resolve(), None) for run in found)
    return sorted(runs), problems


def check_out(args: EvalArgs) -> None:
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"out={args.out}: exists and is not a directory")
    if (why := why_not_creatable(args.out)) is not None:
        raise UsageError(f"out={args.out}: {why}; choose another out=")
    if is_run_dir(args.out):
        raise UsageError(
            f"out={args.out} is a training run's directory (its own curves.png and files would be mixed with "
            "the evaluation's); choose another out="
        )
    # (a directory at RANDOM_CACHE_FILE reads as no cache, and its write fails with a warning)
    blocked = [name for name in (*OUTPUT_FILES, LOG_FILE) if (args.out / name).is_dir()]
    if blocked:
        are = "is a directory" if len(blocked) == 1 else "are directories"
        raise UsageError(
            f"out={args.out}: {', '.join(blocked)} {are}, where the evaluation writes a file; move it aside "
            "or choose another out="
        )
    existing = [name for name in OUTPUT_FILES if (args.out / name).exists()]
    if existing and not args.overwrite:
        raise UsageError(
            f"out={args.out} already holds {', '.join(existing)}; pass overwrite=true to replace them, "
            "or choose another out="
        )


def prepare(argv: Sequence[str]) -> tuple[EvalArgs, pd.DataFrame | None, list[Path], list[str]] | None:
    """The checked command line: (args, the `reference=` frame or None, the run directories found, a line
    per runs= path without a run, printed here); None after printing the usage for -h/--help/help. Raises
    SystemExit with the message for a bad command line, or when no run is found."""
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(USAGE)
        return None
    try:
        args = parse_args(argv)
        fixed = scores.read_reference(args.reference) if args.reference is not None else None
        check_out(args)
    except (UsageError, ValueError) as err:
        raise SystemExit(f"evoctl eval: {err}\n\n{USAGE}") from None
    run_dirs, problems = find_runs(args.runs)
    for line in problems:
        print(f"evoctl eval: {line}", file=sys.stderr)
    if not run_dirs:
        raise SystemExit("evoctl eval: no run to evaluate")
    return args, fixed, run_dirs, problems

"""What a run directory holds, checked without JAX or Orbax: `evoctl train resume=<dir>` refuses a path that
is no run at once, not after the seconds their imports take."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
VERSIONS_FILE = "versions.json"  # written by `evoctl train` at its start (train.record_environment)
SUMMARY_FILE = "summary.json"  # written when it has finished


def why_not_creatable(path: Path) -> str | None:
    """Why the directory `path` can be neither used nor made (a file in its place or above it, no permission,
    a read-only or special file system, a broken link), or None. Tried by making and removing a directory in
    the nearest one that exists, as makedirs will need. `~` is not expanded: Hydra does not expand it."""
    path = Path(path).absolute()
    for p in (path, *path.parents):  # from the leaf up: the deepest part that is there decides
        try:
            if p.is_symlink() and not p.exists():
                return f"{p} is a broken symbolic link"
            if not p.exists():
                continue
        except OSError as err:  # a parent this user cannot enter
            return f"cannot reach {p} ({err.strerror})"
        if not p.is_dir():
            return f"{p} is a file, not a directory"
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".evoctl-", dir=p))
        except OSError as err:
            return f"cannot make directories in {p} ({err.strerror})"
        return None
    return None


def is_run_dir(path: Path) -> bool:
    """config.yaml and what `evoctl train` writes beside it from its start (versions.json, checkpoints/): a
    folder of Hydra configs (a source tree's conf/) is not a run."""
    marks = (path / VERSIONS_FILE).is_file() or (path / CHECKPOINT_DIR).is_dir()
    return (path / CONFIG_FILE).is_file() and marks


def check_checkpoint_dir(run_dir: Path) -> None:
    """Raises ValueError if the run's checkpoints/ is there but not a directory: Orbax would list it as empty
    and fail at the first save, a section later."""
    path = Path(run_dir) / CHECKPOINT_DIR
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} is not a directory: a run keeps its checkpoints there (move it aside)")


def check_layout(run_dir: Path) -> None:
    """Raises ValueError unless `run_dir` is a directory with a saved config and no checkpoints/ file, and,
    without a checkpoints/ directory, a run that may start over: the checks of `checkpoint.check_run_dir`
    that need no listing of its checkpoints."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"resume={run_dir}: a file, not a run directory")
    if not run_dir.is_dir():
        raise ValueError(f"resume={run_dir}: no such directory")
    check_checkpoint_dir(run_dir)
    if not (run_dir / CONFIG_FILE).is_file():
        raise ValueError(f"resume={run_dir}: not an evoctl run directory (no {CONFIG_FILE})")
    if not (run_dir / CHECKPOINT_DIR).is_dir():  # no checkpoint, surely
        check_restartable(run_dir)


def check_restartable(run_dir: Path) -> None:
    """Raises ValueError unless a run without a complete checkpoint may start over: one killed before its
    first, not a folder of configs nor a finished run whose checkpoints are gone."""
    if not is_run_dir(run_dir):
        raise ValueError(
            f"resume={run_dir}: not an evoctl run directory (a {CONFIG_FILE} without {VERSIONS_FILE} "
            f"or {CHECKPOINT_DIR}/)"
        )
    if (run_dir / SUMMARY_FILE).is_file():
        raise ValueError(
            f"resume={run_dir}: the run finished ({SUMMARY_FILE}) but its checkpoints are gone; "
            "nothing to resume from (train it again in another directory)"
        )

"""out/episode_cache.csv: the episode rows of every checkpoint `evoctl eval` has rolled out into that `out`,
so that a call killed part way (a job's time limit, Ctrl-C), or called again with more runs, rolls out only
the checkpoints it has not (docs/evaluation.md, "Outputs").

An entry is reused only where everything its numbers depend on is the same: the run directory, the
checkpoint step and its files (path, size and modification time of each: a run trained again in the same
directory has other files), episodes and seed, evoctl's own source (a hash of its modules, so an edited
checkout is not taken for the version that wrote the entry), the versions of JAX, MuJoCo and Brax, and the
device kind (a GPU's numbers differ from a CPU's in the last bits). The file is rewritten whole, through a
temporary file and a rename, after each checkpoint evaluated: a kill leaves the last complete version. Like
random_reference.csv it is no output: it never blocks a call, and one that does not read is started anew
with a warning."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import logging
import math
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from evoctl import checkpoint, scores

log = logging.getLogger("evoctl.eval")

CACHE_FILE = "episode_cache.csv"
KEY_COLUMN = "cache_key"
COLUMNS = (KEY_COLUMN, *scores.EPISODE_COLUMNS)
FLOAT_COLUMNS = ("return", "violations")
# the packages whose versions change an evaluation's numbers
NUMERIC_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax")


@functools.cache
def code_fingerprint() -> str:
    """A hash of evoctl's modules (their paths and contents), computed once a process."""
    root = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def cache_key(run_dir: Path, step: int, episodes: int, seed: int) -> str:
    """The entry's key: a hash of what the rollouts of checkpoint `step` of `run_dir` depend on."""
    step_dir = run_dir / checkpoint.CHECKPOINT_DIR / str(step)
    files = []
    for path in step_dir.rglob("*"):
        if path.is_file():
            stat = path.stat()
            files.append((str(path.relative_to(step_dir)), stat.st_size, stat.st_mtime_ns))
    files.sort()
    fields = {
        "run_dir": str(run_dir.resolve()),
        "step": step,
        "files": files,
        "episodes": episodes,
        "seed": seed,
        "code": code_fingerprint(),
        "packages": {name: _version(name) for name in NUMERIC_PACKAGES},
        "device_kind": jax.devices()[0].device_kind,
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:32]


class EpisodeCache:
    """out/episode_cache.csv, read once; `get` a checkpoint's rows, `put` them after its rollouts."""

    def __init__(self, out: Path):
        self.path = out / CACHE_FILE
        self.frame = pd.DataFrame(columns=list(COLUMNS))
        self.writable = True
        if not self.path.exists():
            return
        try:
            text = {name: str for name in (KEY_COLUMN, "env", "method", "run_dir", *FLOAT_COLUMNS)}
            frame = pd.read_csv(self.path, dtype=text, keep_default_na=False)
            missing = set(COLUMNS) - set(frame.columns)
            if missing:
                raise ValueError(f"no column {', '.join(sorted(missing))}")
            for name in FLOAT_COLUMNS:  # Python's float(): the repr to_csv wrote, back bit for bit
                frame[name] = np.array([float(v) if v else math.nan for v in frame[name]], np.float64)
        except Exception as err:  # the cache only saves rollouts: a bad one costs them, not the call
            log.warning("%s does not read (%s): starting it anew", self.path, checkpoint.brief_error(err))
            return
        self.frame = frame[list(COLUMNS)]

    def get(self, key: str, run_dir: Path, episodes: int) -> pd.DataFrame | None:
        """The checkpoint's rows (their run_dir as given now), or None if they are not all here."""
        rows = self.frame[self.frame[KEY_COLUMN] == key].sort_values("episode")
        if len(rows) != episodes or rows["episode"].tolist() != list(range(episodes)):
            return None
        return rows.drop(columns=KEY_COLUMN).assign(run_dir=str(run_dir)).reset_index(drop=True)

    def put(self, key: str, rows: pd.DataFrame) -> None:
        """Adds the rows of one checkpoint and rewrites the file (atomically); a write that fails is warned
        of once, and the evaluation goes on without the cache."""
        kept = self.frame[self.frame[KEY_COLUMN] != key]
        added = rows.assign(**{KEY_COLUMN: key})[list(COLUMNS)]
        self.frame = pd.concat([kept, added], ignore_index=True) if len(kept) else added
        if not self.writable:
            return
        try:
            checkpoint.write_csv(self.path, self.frame)
        except OSError as err:
            self.writable = False
            log.warning(
                "cannot write %s (%s): this evaluation goes on without caching its rollouts",
                self.path,
                err.strerror or err,
            )

"""out/episode_cache.csv: the episode rows of every checkpoint `evoctl eval` has rolled out into that `out`,
so that a call killed part way (a job's time limit, Ctrl-C), or called again with more runs, rolls out only
the checkpoints it has not (docs/evaluation.md, "Outputs").

An entry is reused only where everything its numbers depend on is the same: the run directory, the checkpoint
step and its files (path, size and modification time of each: a run trained again in the same directory has
other files), episodes and seed, evoctl's own files (a hash of its modules and models, so an edited checkout
is not taken for the version that wrote the entry), the versions of the installed packages (JAX, MuJoCo,
Brax...: the rollouts run on this process's, whatever a run recorded), the devices and their kind (a GPU's
numbers differ from a CPU's in the last bits), and the XLA_* and JAX_* settings that can change numbers
(XLA_FLAGS may make a GPU's rollouts deterministic; not the memory or cache ones). The file is rewritten
whole, through a temporary file and a rename, after each checkpoint evaluated: a kill leaves the last complete
version. Like random_reference.csv it is no output: it never blocks a call, and one that does not read is
started anew with a warning. random_reference.csv's entries carry the same code, packages, devices and
settings (`environment_fingerprint`)."""

from __future__ import annotations

import functools
import hashlib
import io
import json
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd

from evoctl import checkpoint, scores
from evoctl.train import environment_info

log = logging.getLogger("evoctl.eval")

CACHE_FILE = "episode_cache.csv"
KEY_COLUMN = "cache_key"
COLUMNS = (KEY_COLUMN, *scores.EPISODE_COLUMNS)
FLOAT_COLUMNS = ("return", "violations")
# environment settings of a run's record (train.environment_info) that change no number of a rollout: where
# programs are cached, how device memory is allocated, a lock's wait, and the devices chosen (the key has the
# devices themselves): `JAX_PLATFORMS=cpu evoctl eval` on a CPU reads what a plain call cached
NUMBER_NEUTRAL_SETTINGS = (
    "EVOCTL_COMPILATION_CACHE",
    "EVOCTL_LOCK_WAIT_S",
    "JAX_COMPILATION_CACHE_DIR",
    "JAX_PLATFORMS",
    "CUDA_VISIBLE_DEVICES",
    "XLA_PYTHON_CLIENT_PREALLOCATE",
    "XLA_PYTHON_CLIENT_MEM_FRACTION",
    "XLA_CLIENT_MEM_FRACTION",
    "XLA_PYTHON_CLIENT_ALLOCATOR",
)


@functools.cache
def code_fingerprint() -> str:
    """A hash of evoctl's package files (paths and contents: its modules, and the MJCF models of its own
    envs), computed once a process."""
    root = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc":
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def cache_key(run_dir: Path, step: int, episodes: int, seed: int) -> str:
    """The entry's key: a hash of what the rollouts of checkpoint `step` of `run_dir` depend on. Raises
    OSError where the checkpoint's files cannot be listed (the caller goes on without the cache)."""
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
        **environment_fields(),
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:32]


def environment_fields() -> dict:
    """What any rollout's numbers depend on besides its own inputs: evoctl's code, the installed packages,
    the devices and their kind, and the settings that can change numbers."""
    environment = environment_info()
    settings = {k: v for k, v in environment["environment"].items() if k not in NUMBER_NEUTRAL_SETTINGS}
    return {
        "code": code_fingerprint(),
        "packages": environment["packages"],
        "devices": environment["devices"],
        "device_kind": environment["device_kind"],
        "settings": settings,  # XLA_FLAGS (--xla_gpu_deterministic_ops), JAX_ENABLE_X64...
    }


def environment_fingerprint() -> str:
    """A short hash of `environment_fields()`: random_reference.csv's `environment` column, so that a
    J_random computed under other code, packages, devices or settings is not reused."""
    return hashlib.sha256(json.dumps(environment_fields(), sort_keys=True).encode()).hexdigest()[:16]


class EpisodeCache:
    """out/episode_cache.csv, read once; `get` a checkpoint's rows, `put` them after its rollouts."""

    def __init__(self, out: Path):
        self.path = out / CACHE_FILE
        self.frame = pd.DataFrame(columns=list(COLUMNS))
        self.writable = True
        if not self.path.exists():
            return
        try:
            written = self.path.read_text()
            if not written.endswith("\n"):  # evoctl writes it whole: a cut-short one was damaged since
                raise ValueError("its last line is cut short")
            text = {name: str for name in (KEY_COLUMN, "env", "method", "run_dir", *FLOAT_COLUMNS)}
            frame = pd.read_csv(io.StringIO(written), dtype=text, keep_default_na=False)
            missing = set(COLUMNS) - set(frame.columns)
            if missing:
                raise ValueError(f"no column {', '.join(sorted(missing))}")
            for name in FLOAT_COLUMNS:  # Python's float(): the repr to_csv wrote, back bit for bit
                frame[name] = np.array([float(v) if v else math.nan for v in frame[name]], np.float64)
        except Exception as err:  # the cache only saves rollouts: a bad one costs them, not the call
            log.warning("%s does not read (%s): starting it anew", self.path, checkpoint.brief_error(err))
            return
        self.frame = frame[list(COLUMNS)]

    def key(self, run_dir: Path, step: int, episodes: int, seed: int) -> str | None:
        """`cache_key`, or None (warned of) where the checkpoint's files cannot be listed: a checkpoint moved
        or made unreadable meanwhile, whose restore then says what is wrong; get and put pass over None."""
        try:
            return cache_key(run_dir, step, episodes, seed)
        except OSError as err:
            log.warning("%s: its rollouts are not cached (%s)", run_dir, err.strerror or err)
            return None

    def get(self, key: str | None, run_dir: Path, episodes: int) -> pd.DataFrame | None:
        """The checkpoint's rows (their run_dir as given now), or None if they are not all here."""
        if key is None:
            return None
        rows = self.frame[self.frame[KEY_COLUMN] == key].sort_values("episode")
        if len(rows) != episodes or rows["episode"].tolist() != list(range(episodes)):
            return None
        return rows.drop(columns=KEY_COLUMN).assign(run_dir=str(run_dir)).reset_index(drop=True)

    def put(self, key: str | None, rows: pd.DataFrame) -> None:
        """Adds the rows of one checkpoint and rewrites the file (atomically); a write that fails is warned
        of once, and the evaluation goes on without the cache."""
        if key is None:
            return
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

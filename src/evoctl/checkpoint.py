"""Orbax checkpoints of a whole training run: both policies and everything needed to continue exactly.

A checkpoint step is the number of completed sections. Each holds `state` (the PPO state with its env
states, the low-level params and alpha, and the PGPE state, RNG keys as raw uint32) and `meta` (JSON: counters
and the resolved config). Orbax writes a step into a temporary directory and renames it when complete, so a
kill during a save leaves the previous step as the latest usable one.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import re
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from evoctl.rundir import (  # noqa: F401 (the names of a run's files, also evoctl.checkpoint's)
    CHECKPOINT_DIR,
    CONFIG_FILE,
    SUMMARY_FILE,
    VERSIONS_FILE,
    check_checkpoint_dir,
    check_layout,
    check_restartable,
    is_run_dir,
)

# The layout of the saved state, in every checkpoint's meta. 1 (no "format" key): before PPO's reward
# normalization, whose statistics (PPOState.return_normalizer, .return_trace) format 2 added. 3: the env
# state may hold a start pool (VecState.starts, .starts_used; ppo.start_pool), which format 2's never does.
FORMAT = 3


def format_of(meta: dict) -> int:
    return int(meta.get("format", 1))


def check_format(meta: dict) -> None:
    """Raises ValueError if the checkpoint of `meta` was written by a newer evoctl than this one reads."""
    saved = format_of(meta)
    if saved > FORMAT:
        raise ValueError(
            f"written by a newer evoctl (checkpoint format {saved}; this one reads formats up to {FORMAT}): "
            "use that evoctl, or a newer one"
        )


def check_run_dir(run_dir: Path, need_checkpoint: bool = True) -> None:
    """Raises ValueError unless `run_dir` is an evoctl run (its saved config) with, if `need_checkpoint`, at
    least one complete checkpoint."""
    run_dir = Path(run_dir)
    check_layout(run_dir)
    latest = latest_step(run_dir)
    if need_checkpoint and latest is None:
        raise ValueError(f"resume={run_dir}: no complete checkpoint under {run_dir / CHECKPOINT_DIR}")
    if latest is None:  # only a run killed before its first checkpoint may start over
        check_restartable(run_dir)


def _not_read_only_notice(record: logging.LogRecord) -> bool:
    """Orbax warns at every read-only manager, which is how evoctl lists and restores checkpoints."""
    message = record.getMessage()
    return not message.startswith(("CheckpointManagerOptions.read_only=True", "Given directory is read only"))


logging.getLogger("absl").addFilter(_not_read_only_notice)


def _not_save_wait_notice(record: logging.LogRecord) -> bool:
    """Orbax warns when a save waits for the one before ("consider checkpointing less frequently"):
    `RunCheckpointer.save` waits for every save it makes, a section apart, so it is no advice a run can
    act on (a smoke run's sections are a second apart)."""
    return not record.getMessage().startswith("Waiting for previous save to complete took")


logging.getLogger("absl").addFilter(_not_save_wait_notice)


class _OnceAStepMetadataNotice(logging.Filter):
    """Orbax re-reads a step's `_CHECKPOINT_METADATA` (its record of the save: time, step) each time it lists
    the steps, and logs a missing or unparsable one every time, at ERROR for a damaged one, which reads as if
    the run were lost. What evoctl restores is checked itself (`restore`), so such a notice comes once per
    file, as a warning saying so."""

    PATTERN = re.compile(
        r"^(Failed to json parse Metadata file|Metadata file does not exist): (.+?)(?:, file content: |$)",
        re.S,
    )

    def __init__(self):
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        match = self.PATTERN.match(record.getMessage())
        if match is None:
            return True
        if match.group(2) in self.seen:
            return False
        self.seen.add(match.group(2))
        what = "is unreadable" if match.group(1).startswith("Failed") else "is missing"
        record.msg, record.args = f"{match.group(2)} {what} (Orbax's record of the save, not its data)", ()
        record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


logging.getLogger("absl").addFilter(_OnceAStepMetadataNotice())


def _manager(run_dir: Path, read_only: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=None, create=not read_only, read_only=read_only)
    return ocp.CheckpointManager((Path(run_dir) / CHECKPOINT_DIR).resolve(), options=options)


def complete_steps(run_dir: Path) -> list[int]:
    """Steps whose save finished (Orbax ignores temporary, unfinished step directories)."""
    directory = Path(run_dir) / CHECKPOINT_DIR
    if not directory.is_dir():
        return []
    with _manager(run_dir, read_only=True) as manager:
        return sorted(manager.all_steps())


def latest_step(run_dir: Path) -> int | None:
    steps = complete_steps(run_dir)
    return steps[-1] if steps else None


def _to_saveable(state: Any) -> dict[str, Any]:
    """Orbax cannot save zero-size arrays (MJX has some, e.g. `act` of motor-only models): store the non-empty
    leaves by position; the restore template supplies the empty ones and the tree structure."""
    leaves = jax.tree.leaves(state)
    return {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves) if leaf.size > 0}


def _from_saved(saved: dict[str, Any], template: Any) -> Any:
    """The template's tree with the saved leaves in it, each checked against the template's shape: Orbax
    restores a leaf at the shape it was saved with, so a checkpoint of another config (another
    `ppo.num_envs`, a meta edited by hand) would otherwise restore silently and fail later, deep inside a
    jitted step."""
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    restored = []
    for i, (path, leaf) in enumerate(paths_leaves):
        got = saved.get(f"leaf_{i:05d}", leaf)
        if tuple(np.shape(got)) != tuple(np.shape(leaf)):
            raise ValueError(
                f"its leaf {jax.tree_util.keystr(path)} has shape {tuple(np.shape(got))} where this config "
                f"has {tuple(np.shape(leaf))}: a checkpoint of another config"
            )
        restored.append(got)
    return jax.tree.unflatten(treedef, restored)


class RunCheckpointer:
    """Saves and restores (state, meta) pairs under `<run_dir>/checkpoints/<step>`."""

    def __init__(self, run_dir: Path):
        self._manager = _manager(run_dir)

    def save(self, step: int, state: Any, meta: dict) -> None:
        saveable = _to_saveable(state)
        meta = {**meta, "format": FORMAT}
        args = ocp.args.Composite(state=ocp.args.StandardSave(saveable), meta=ocp.args.JsonSave(meta))
        self._manager.save(step, args=args, force=True)
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def _this_device() -> jax.sharding.Sharding:
    """Where a leaf restores when the template gives no sharding and the one it was saved with names devices
    this process lacks (a multi-process job's global arrays; one process saves host arrays, which carry none):
    this process's first device."""
    return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


def restore(run_dir: Path, step: int, template: Any | None = None) -> tuple[Any, dict]:
    """(state, meta) of `step`. template: a pytree (or its `jax.eval_shape`) fixing structure and dtypes;
    without one, only `meta` is restored and state is None."""
    with _manager(run_dir, read_only=True) as manager:
        if template is None:
            restored = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            return None, dict(restored["meta"])
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _to_saveable(template))
        state_args = ocp.args.StandardRestore(abstract, fallback_sharding=_this_device())
        args = ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore())
        restored = manager.restore(step, args=args)
        return _from_saved(restored["state"], template), dict(restored["meta"])


def restore_leaves(run_dir: Path, step: int) -> dict[str, Any]:
    """The raw saved leaves of `step` (`leaf_00000`...: numpy arrays), without a template: for comparing
    checkpoints and for tools that only read them."""
    with _manager(run_dir, read_only=True) as manager:
        state_args = ocp.args.StandardRestore(fallback_sharding=_this_device())
        restored = manager.restore(step, args=ocp.args.Composite(state=state_args))
        return {k: np.asarray(v) for k, v in restored["state"].items()}


def brief_error(err: BaseException) -> str:
    """One line about `err`: its root cause (Orbax wraps the informative TensorStore error), shortened."""
    while err.__cause__ is not None:
        err = err.__cause__
    first = (str(err).strip().splitlines() or [""])[0].split(" See full TensorStore details")[0]
    return f"{type(err).__name__}: {first[:300]}"


ORBAX_READ_NOISE = ("_read_array_index_and_device_put", "in OCDBT database")


def _is_orbax_read_noise(text: str, exc: BaseException | None) -> bool:
    closed_loop = isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"
    return closed_loop or any(marker in text for marker in ORBAX_READ_NOISE)


# The pieces of the traceback each abandoned read prints ("Event loop is closed", from asyncio's
# call_soon_threadsafe) in TensorStore's threads, which print at the same time, so the pieces interleave.
_CLOSED_LOOP_PIECES = re.compile(
    r"Traceback \(most recent call last\):|File \"[^\"]*asyncio/base_events\.py\", line \d+, in \w+"
    r"|self\._check_closed\(\)|raise RuntimeError\('Event loop is closed'\)"
    r"|RuntimeError: Event loop is closed|: Event loop is closed|RuntimeError"
)
# What the main thread prints of them at shutdown: whole lines, matched whole.
_UNAWAITED_READ = re.compile(
    r"\s*(sys:1: RuntimeWarning: coroutine '_read_array_index_and_device_put' was never awaited"
    r"|RuntimeWarning: Enable tracemalloc to get the object allocation traceback)\s*"
)


def is_read_noise(text: str, main_thread: bool) -> bool:
    """Whether a write of `text` to stderr is abandoned-read noise: from another thread, made only of
    pieces of "Event loop is closed" tracebacks; from the main thread, only the unawaited-read warnings."""
    if main_thread:
        return bool(_UNAWAITED_READ.fullmatch(text))
    return bool(text.strip()) and not _CLOSED_LOOP_PIECES.sub("", text).strip()


class _NoiseFilteredStream:
    """A text stream that drops `is_read_noise` writes, and other threads' bare newlines that follow them.
    Python prints a traceback one piece per write, so the filter sees whole pieces; the main thread's own
    output (evoctl's messages, a real traceback) is never dropped."""

    def __init__(self, stream):
        self._stream = stream
        self._dropped = threading.local()

    def write(self, text: str) -> int:
        main = threading.current_thread() is threading.main_thread()
        after_noise = not main and getattr(self._dropped, "value", False) and not text.strip()
        noise = is_read_noise(text, main) or after_noise
        self._dropped.value = noise
        return len(text) if noise else self._stream.write(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def mute_read_failures() -> Callable[[], None]:
    """Orbax reads a checkpoint's arrays concurrently. When one is corrupt it raises the first error, which
    is reported, and closes its event loop; every other read then fails on its own, later, in TensorStore's
    threads, each printing a traceback (unraisable exceptions, asyncio's "exception was never retrieved",
    "Event loop is closed" through sys.stderr): hundreds of lines per corrupt checkpoint, some after the
    restore has returned. Drops exactly those; returns the function that stops dropping them."""
    unraisable_hook, stderr = sys.unraisablehook, sys.stderr

    def hook(unraisable):
        if not _is_orbax_read_noise(repr(unraisable.object), unraisable.exc_value):
            unraisable_hook(unraisable)

    class AsyncioFilter(logging.Filter):
        def filter(self, record):
            exc = record.exc_info[1] if record.exc_info else None
            return not _is_orbax_read_noise(record.getMessage(), exc)

    asyncio_filter = AsyncioFilter()
    logging.getLogger("asyncio").addFilter(asyncio_filter)
    sys.unraisablehook = hook
    sys.stderr = _NoiseFilteredStream(stderr)

    def unmute():
        gc.collect()  # abandoned reads complain when collected: before the filters go
        sys.unraisablehook, sys.stderr = unraisable_hook, stderr
        logging.getLogger("asyncio").removeFilter(asyncio_filter)

    return unmute


def _strict(value: Any) -> Any:
    """`value` with each non-finite float as None: JSON has no NaN or Infinity (json.dumps would write them,
    and strict readers such as jq or JSON.parse refuse the file)."""
    if isinstance(value, np.generic):  # a numpy scalar, which json would write through default=str
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    return value


def _durable_replace(tmp: Path, path: Path) -> None:
    """`tmp` renamed over `path` once its bytes are on disk (fsync), so that a crash of the machine, not only
    a kill, leaves the old file or the new one, never an empty one under the new name."""
    with tmp.open("rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    """Atomic text write (temp file + rename; the temp file removed if the write fails): a kill leaves the
    last complete version."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        _durable_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(path: Path, data: dict) -> None:
    """Atomic JSON write (`write_text`), strict: a NaN or infinity is written as null."""
    write_text(path, json.dumps(_strict(data), indent=2, sort_keys=True, default=str, allow_nan=False))


def write_csv(path: Path, frame) -> None:
    """Atomic CSV write of a DataFrame (temp file + rename; the temp file removed if the write fails): a kill
    leaves the file as it was, never cut short inside a number."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        frame.to_csv(tmp, index=False)
        _durable_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

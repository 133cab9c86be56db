"""Orbax checkpoints of a whole training run: both policies and everything needed to continue exactly.

A checkpoint step is the number of completed sections. Each holds `state` (the PPO state with its env
states, the low-level params and alpha, and the PGPE state, RNG keys as raw uint32) and `meta` (JSON: counters
and the resolved config). Orbax writes a step into a temporary directory and renames it when complete, so a
kill during a save leaves the previous step as the latest usable one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"


def check_run_dir(run_dir: Path) -> None:
    """Raises ValueError unless `run_dir` is an evoctl run with at least one complete checkpoint."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"resume={run_dir}: no such directory")
    if not (run_dir / CONFIG_FILE).is_file():
        raise ValueError(f"resume={run_dir}: not an evoctl run directory (no {CONFIG_FILE})")
    if latest_step(run_dir) is None:
        raise ValueError(f"resume={run_dir}: no complete checkpoint under {run_dir / CHECKPOINT_DIR}")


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
    leaves, treedef = jax.tree.flatten(template)
    restored = [saved.get(f"leaf_{i:05d}", leaf) for i, leaf in enumerate(leaves)]
    return jax.tree.unflatten(treedef, restored)


class RunCheckpointer:
    """Saves and restores (state, meta) pairs under `<run_dir>/checkpoints/<step>`."""

    def __init__(self, run_dir: Path):
        self._manager = _manager(run_dir)

    def save(self, step: int, state: Any, meta: dict) -> None:
        saveable = _to_saveable(state)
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


def write_json(path: Path, data: dict) -> None:
    """Atomic JSON write (temp file + rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    tmp.replace(path)

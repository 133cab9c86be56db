"""Data parallelism over the local devices: one 1-D mesh (axis "batch") that splits the PPO env batch and the
PGPE population, and the multi-process start of a Slurm job.

Only the two batch axes are split, and each of their rows is computed exactly as on one device, so a run on
N devices samples the same episodes and the same populations as on one (threefry keys are partitionable:
`jax_threefry_partitionable`, on by default, makes random bits independent of the sharding). What changes
is the order of the floating-point sums over the env batch (PPO's losses, gradients and normalizer
statistics become partial sums per device, then one all-reduce), which is why a run on N devices matches
the one-device run to rounding, not bitwise. Parameters, optimizer states, the low-level parameters and the
PGPE state are replicated. The PPO update itself is not written for the mesh: XLA's partitioner lays out
its minibatch SGD (docs/scaling.md says what scales).

A checkpoint holds the state as host arrays (`to_host`), so a run saved on N devices restores on any count,
with or without a template; a concrete template's shardings decide the restored layout.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import jax
import numpy as np
from hydra.experimental.callback import Callback
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from evoctl.config import batch_sizes, check_devices, check_divisible

if TYPE_CHECKING:
    from evoctl.algos.ppo import PPOState
    from evoctl.config import TrainConfig

BATCH_AXIS = "batch"
# The env-batch fields of `VecState` without a leading [num_envs] axis.
SHARED_ENV_FIELDS = ("ll_params", "alpha", "nan_resets")


def make_mesh(devices: int | None = None) -> Mesh:
    """The 1-D mesh (axis "batch") of the first `devices` local devices; None: all of them.

    With several processes (a multi-host job, see `initialize_distributed`) the mesh spans every device of
    every process, so `devices` must then be None or that global count (checked before the local count, so
    the global count is not refused as more than this process has).
    """
    check_devices(devices)
    local = jax.local_device_count()
    if jax.process_count() > 1:
        if devices not in (None, jax.device_count()):
            raise ValueError(
                f"devices={devices}: a job of {jax.process_count()} processes shards over all "
                f"{jax.device_count()} devices of all processes ({local} each); leave devices unset"
            )
        chosen = jax.devices()
    elif devices is not None and devices > local:
        hint = ""
        if jax.default_backend() == "cpu":
            hint = (
                f"; on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count={devices} set before Python "
                "starts simulates that many"
            )
        raise ValueError(
            f"devices={devices}, but this process has {local} local "
            f"{jax.default_backend()} device{'s' * (local != 1)}{hint}"
        )
    else:
        chosen = jax.local_devices()[: devices or local]
    return jax.make_mesh((len(chosen),), (BATCH_AXIS,), axis_types=(AxisType.Auto,), devices=chosen)


def make_train_mesh(cfg: TrainConfig) -> Mesh:
    """`make_mesh(cfg.devices)`, checked against the batch sizes it splits."""
    mesh = make_mesh(cfg.devices)
    check_divisible(mesh.size, batch_sizes(cfg))
    return mesh


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh, the rest whole."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def constrain_batch(tree: Any, mesh: Mesh) -> Any:
    """Inside jit: every leaf's leading axis (population [pop_size, ...], fitness [pop_size]) split over
    the mesh. A no-op layout on a one-device mesh."""
    return jax.lax.with_sharding_constraint(tree, jax.tree.map(lambda _: batch_sharding(mesh), tree))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf whole on every device of the mesh."""
    return jax.device_put(tree, jax.tree.map(lambda _: replicated(mesh), tree))


def ppo_state_shardings(state: PPOState, mesh: Mesh) -> Any:
    """The sharding of each leaf of a PPO state over a `VecBiLevelEnv`: the env-batch leaves of
    `env_state` (sim, obs, reward, done, info, episode_return, keys, and with a start pool starts and
    starts_used: [num_envs, ...]) and the per-env
    return_trace split on axis 0; networks, optimizer, normalizers, key, update_step and the env state's
    shared fields replicated.

    A leaf of size zero (MJX's empty fields, [num_envs, 0]: `act`, `mocap_pos`, `ten_J` of a model without
    them) is replicated: a jit hands one back replicated whatever its constraint says, so a split one would
    give every chunk after a section's first another signature, and a second compilation on N > 1
    devices."""
    shardings = jax.tree.map(lambda _: replicated(mesh), state)
    split = lambda x: replicated(mesh) if 0 in np.shape(x) else batch_sharding(mesh)  # noqa: E731
    env_state = jax.tree.map(split, state.env_state)
    shared = {name: getattr(shardings.env_state, name) for name in SHARED_ENV_FIELDS}
    return shardings.replace(env_state=env_state.replace(**shared), return_trace=batch_sharding(mesh))


def place_ppo_state(state: PPOState, mesh: Mesh) -> PPOState:
    return jax.device_put(state, ppo_state_shardings(state, mesh))


def place_train_state(state: Any, mesh: Mesh) -> Any:
    """A `train.TrainState` laid out on the mesh: `place_ppo_state` for `.ppo`, the PGPE state replicated."""
    return state.replace(ppo=place_ppo_state(state.ppo, mesh), pgpe=replicate(state.pgpe, mesh))


def to_host(state: Any) -> Any:
    """numpy copies of `state`'s leaves, to checkpoint: Orbax records a jax.Array's devices, and refuses a
    restore on other devices unless every leaf's target sharding is given (an abstract `jax.eval_shape`
    template, or none at all, then fails). With several processes the leaves stay global jax.Arrays (no
    process holds them whole); such checkpoints restore through a template's shardings, or where it has none
    onto the restoring process's first device (`checkpoint.restore`'s fallback)."""
    return jax.device_get(state) if jax.process_count() == 1 else state


def describe_sharding(x: jax.Array) -> dict[str, Any]:
    """How `x` is laid out: {"devices": count, "spec": partition spec, "shard_shapes": per addressable shard,
    "replicated": bool}."""
    spec = getattr(x.sharding, "spec", None)
    return {
        "devices": len(x.sharding.device_set),
        "spec": str(spec) if spec is not None else None,
        "shard_shapes": [tuple(s.data.shape) for s in x.addressable_shards],
        "replicated": bool(x.sharding.is_fully_replicated),
    }


def describe_mesh(mesh: Mesh) -> str:
    kinds = sorted({d.device_kind for d in np.ravel(mesh.devices)})
    return f"{mesh.size} device{'s' * (mesh.size != 1)} ({', '.join(kinds)}) on axis {BATCH_AXIS!r}"


def slurm_process_count() -> int:
    """Tasks of this Slurm job step (SLURM_NTASKS); 1 outside Slurm."""
    return int(os.environ.get("SLURM_NTASKS", "1")) if "SLURM_JOB_ID" in os.environ else 1


def initialize_distributed() -> bool:
    """`jax.distributed.initialize()` when this process is one of several tasks of a Slurm job step; JAX
    reads the coordinator, process id and this task's GPU (SLURM_LOCALID) from Slurm's variables. A no-op
    for one process, or once done. Must run before anything initialises JAX's backend. Returns whether it
    joined."""
    if slurm_process_count() <= 1 or jax.distributed.is_initialized():
        return False
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            f"a Slurm job step of {slurm_process_count()} tasks needs jax.distributed.initialize() before "
            "JAX starts its backend, and it has started: launch through Hydra's submitit launcher "
            "(hydra/launcher=slurm_gpu), whose DistributedCallback joins before the job runs"
        )
    jax.distributed.initialize()
    return True


class DistributedCallback(Callback):
    """Hydra job callback: `initialize_distributed()` in the job's own process, before the task function
    imports evoctl (whose env registry builds JAX arrays, and so starts the backend, at import)."""

    def on_job_start(self, config: Any, **kwargs: Any) -> None:
        initialize_distributed()

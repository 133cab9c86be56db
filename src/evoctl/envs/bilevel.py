"""The bi-level step (Algorithm 1) and the batched, auto-resetting high-level env that PPO trains against.

One high-level step holds the action a_k for `controller.substeps` simulator steps (G = 16; 1 for
torque_500hz), one `lax.scan`, in which the low-level controller maps (a_k, the current reading) to a torque
at 500 Hz. The high-level reward is the sum of the simulator-step rewards inside it [ours]. A simulator step
after the episode's end (the 63rd high-level step covers only 8 of its 16) leaves what callers read (obs,
done, metrics, info) as it was and adds no reward, so an episode is exactly `episode_sim_steps` simulator
steps.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

from evoctl.controllers import JointReading, LowLevelController
from evoctl.envs.core import EvoEnv

log = logging.getLogger(__name__)


def select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per-env `where` over whole pytrees. mask: [N] (or [] for one env); leaves [N, ...]."""

    def pick(a, b):
        m = jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree.map(pick, on_true, on_false)


def freeze_after_end(alive: jax.Array, stepped: State, sim: State) -> State:
    """`stepped` where the episode is still running; past its end, everything the caller reads (obs, reward,
    done, metrics, info) stays as it was at the end, while the physics (`pipeline_state`) runs on unread.

    Freezing the whole MJX state instead (a `select` of every `Data` field after every simulator step) moves
    two full states through memory per step: for ant at 8192 envs ~280 MB, by arithmetic ~13% of the raw
    step's time at an H100's bandwidth (docs/performance.md; unmeasured there). The physics past the end is
    never read: the auto-reset replaces it (VecBiLevelEnv.step) and rollout_returns only reads the frozen
    fields.
    """
    frozen = select(
        alive,
        (stepped.obs, stepped.reward, stepped.done, stepped.metrics, stepped.info),
        (sim.obs, sim.reward, sim.done, sim.metrics, sim.info),
    )
    obs, reward, done, metrics, info = frozen
    return stepped.replace(obs=obs, reward=reward, done=done, metrics=metrics, info=info)


@functools.cache
def _private_dce_jaxpr():
    """JAX's dead-code elimination of a jaxpr (`lean_carry`'s), or None, warned of once, where this JAX has
    moved or dropped it: private API, checked against the pinned JAX range by tests/test_bilevel.py."""
    try:
        from jax._src.interpreters.partial_eval import dce_jaxpr
    except (ImportError, AttributeError) as err:
        log.warning("lean_carry: this JAX has no partial_eval.dce_jaxpr (%s): every leaf is carried", err)
        return None
    return dce_jaxpr


@dataclasses.dataclass(frozen=True)
class BiLevelEnv:
    """One env plus one low-level controller; all methods act on a single env (callers vmap).

    unroll: simulator steps per iteration of the high-level step's `lax.scan` (its `unroll`); more trades
    compile time for fewer loop iterations (`scripts/bench.py --substep-unroll`).

    lean_carry: carry through the substep scan only the leaves of the MJX state that a simulator step (or
    the low level's reading) reads: qpos, qvel, the warm start, the previous step's link poses a reward
    differences... (found by dead-code elimination of the step's jaxpr: `_read_leaves`; 10 of ant's 104
    leaves), not the derived fields each step recomputes. Those are then not written out on every step; in
    the state returned they are the high-level step's input's (stale: nothing outside env.step may read
    them). XLA:CPU counts 17% fewer ops per simulator step on ant (`scripts/step_ops.py`: 381 -> 318); the
    numbers change in their last bits only (another fusion). On an H200 it made the PPO phase 16% faster
    and the PGPE phase 7% slower (docs/performance.md, session 30): the trainer's PPO rollouts use it
    (`ppo.lean_carry`, on by default), its PGPE phase and evaluation do not.
    """

    env: EvoEnv
    controller: LowLevelController
    unroll: int = 1
    lean_carry: bool = False

    @property
    def substeps(self) -> int:
        return self.controller.substeps

    @property
    def hl_steps_per_episode(self) -> int:
        return math.ceil(self.env.episode_sim_steps / self.substeps)

    @property
    def obs_size(self) -> int:
        return self.env.observation_size

    @property
    def hl_action_size(self) -> int:
        return self.controller.hl_action_size

    def reading(self, sim: State) -> JointReading:
        joints = self.env.joints
        q = sim.pipeline_state.q[joints.qpos_adr]
        qd = sim.pipeline_state.qd[joints.qvel_adr]
        return JointReading(obs=sim.obs, q=q, qd=qd)

    def _read_leaves(self, sim: State) -> list[bool]:
        """Per leaf of sim.pipeline_state: whether the scan must carry it. The least set closed under a
        simulator step: the leaves that the step's other outputs (obs, reward, done, metrics, info), the low
        level's reading, and the new values of the set itself depend on, by dead-code elimination of the
        step's jaxpr, traced on shapes only. (Asking for every output instead keeps every leaf: MJX's own
        scan over frames passes each one through.) Where this JAX has no `dce_jaxpr` (a private API), every
        leaf, with a warning: the plain carry's program."""
        leaves, treedef = jax.tree.flatten(sim.pipeline_state)
        dce_jaxpr = _private_dce_jaxpr()
        if dce_jaxpr is None:
            return [True] * len(leaves)
        shapes = lambda tree: jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree
        )
        torque = jax.ShapeDtypeStruct((self.env.action_size,), jnp.float32)

        def step(pipeline_leaves, rest, torque):
            state = rest.replace(pipeline_state=jax.tree.unflatten(treedef, pipeline_leaves))
            stepped = self.env.step(state, torque)
            return (
                jax.tree.leaves(stepped.pipeline_state),
                stepped.replace(pipeline_state=None),
                self.reading(state),
            )

        jaxpr = jax.make_jaxpr(step)(shapes(leaves), shapes(sim.replace(pipeline_state=None)), torque).jaxpr
        others = len(jaxpr.outvars) - len(leaves)
        carried = [False] * len(leaves)
        while True:
            _, used = dce_jaxpr(jaxpr, carried + [True] * others)
            grown = [a or b for a, b in zip(carried, used[: len(leaves)], strict=True)]
            if grown == carried:
                return carried
            carried = grown

    def hl_step(
        self, sim: State, hl_action: jax.Array, ll_params: Any, alpha: jax.Array
    ) -> tuple[State, jax.Array]:
        """Algorithm 1. sim: one env's state; hl_action: [hl_action_size]. Returns (state, summed reward)."""
        ctrl_state = self.controller.begin(hl_action, self.reading(sim))
        # With lean_carry the scan carries the state less its MJX state (`rest`) and the MJX leaves a step
        # reads (`kept`); the others are the input's, loop-invariant. Without, the state itself (kept: []).
        base, treedef = jax.tree.flatten(sim.pipeline_state)
        carried = self._read_leaves(sim) if self.lean_carry else None

        def split(state: State) -> tuple[State, list]:
            if carried is None:
                return state, []
            leaves = jax.tree.leaves(state.pipeline_state)
            return state.replace(pipeline_state=None), [x for x, c in zip(leaves, carried, strict=True) if c]

        def join(rest: State, kept: list) -> State:
            if carried is None:
                return rest
            it = iter(kept)
            leaves = [next(it) if c else x for x, c in zip(base, carried, strict=True)]
            return rest.replace(pipeline_state=jax.tree.unflatten(treedef, leaves))

        def sim_step(carry, _):
            rest, kept, ctrl_state, reward, alive = carry
            sim = join(rest, kept)
            torque, ctrl_state = self.controller.apply(
                ll_params, ctrl_state, hl_action, self.reading(sim), alpha
            )
            stepped, live = self.env.step(sim, torque), alive > 0
            sim = freeze_after_end(live, stepped, sim)
            reward = reward + jnp.where(live, stepped.reward, 0.0)
            alive = alive * (1.0 - stepped.done)
            return (*split(sim), ctrl_state, reward, alive), None

        alive = 1.0 - sim.done
        (rest, kept, _, reward, _), _ = jax.lax.scan(
            sim_step,
            (*split(sim), ctrl_state, jnp.zeros(()), alive),
            length=self.substeps,
            unroll=self.unroll,
        )
        return join(rest, kept), reward


@struct.dataclass
class VecState:
    """The batched high-level env's state; `obs`, `reward`, `done`, `info` are what PPO reads.

    info: truncation [N], final_obs [N, obs] (before the auto-reset), episode_return [N] and
    episode_violations [N] (valid where done), nan [N] (1 where the physics went NaN or infinite and the env
    was reset).
    """

    sim: State
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict
    episode_return: jax.Array  # [N] running return of the current episodes
    keys: jax.Array  # [N, 2] per-env keys for the auto-resets
    ll_params: Any  # the low-level parameters, shared by all envs
    alpha: jax.Array  # [] the PD share of the low-level torque
    nan_resets: jax.Array  # [] running count of envs reset because of NaN
    # With a start pool (VecBiLevelEnv.start_pool), else None: one fresh start per env [N, ...] and
    # starts_used [N], 1 where that start has been taken since the pool was last drawn.
    starts: State | None = None
    starts_used: jax.Array | None = None


def _is_nan_state(sim: State, reward: jax.Array) -> jax.Array:
    """[N] where the obs, the reward or (for an episode still running) the physics is NaN or infinite (an
    exploding MJX state is often inf before it is NaN, and an inf reward would poison PPO's return
    normalizer for the rest of the run). Past an episode's end the physics runs on unread
    (`freeze_after_end`) and is replaced by the reset, so it is not checked."""
    pipeline = sim.pipeline_state
    bad = ~jnp.isfinite(sim.obs).all(-1) | ~jnp.isfinite(reward)
    physics = ~jnp.isfinite(pipeline.q).all(-1) | ~jnp.isfinite(pipeline.qd).all(-1)
    return bad | (physics & (sim.done == 0))


@dataclasses.dataclass(frozen=True)
class VecBiLevelEnv:
    """`num_envs` bi-level envs in lock step with auto-reset (fresh random start per episode).

    start_pool: where the fresh starts come from. False: the env's `reset` for every env, on every
    high-level step where some env is done. True: from a pool of one start per env, drawn (every env's
    `reset`, in one batch) only when an env is done whose start has already been taken since the last draw.
    Each episode still begins at a start of its own, from the same per-env key stream; on tasks whose
    episodes end at any step (ant, hopper, humanoid...: once terminations spread out in training, some env
    of 1024 may be done on most high-level steps) it computes the resets about once per shortest episode
    instead of on each high-level step with a done env. A reset is an MJX forward pass, about a simulator
    step's cost, so on those tasks it saves up to 1 step in 17. The pool is a second MJX state per env in
    the PPO state and its checkpoints (ant: 11.9 kB an env, 12 MB at 1024 envs). The default here is the
    pool-less reset; `ppo.start_pool` (default true) chooses for training.
    """

    bilevel: BiLevelEnv
    num_envs: int
    start_pool: bool = False

    def reset(self, key: jax.Array, ll_params: Any = None, alpha: float = 1.0) -> VecState:
        key, key_reset = jax.random.split(key)
        keys = jax.random.split(key_reset, self.num_envs)
        sim = jax.vmap(self.bilevel.env.reset)(keys)
        zeros = jnp.zeros(self.num_envs)
        info = {
            "truncation": zeros,
            "final_obs": sim.obs,
            "episode_return": zeros,
            "episode_violations": zeros,
            "nan": zeros,
        }
        return VecState(
            sim=sim,
            obs=sim.obs,
            reward=zeros,
            done=zeros,
            info=info,
            episode_return=zeros,
            keys=jax.random.split(key, self.num_envs),
            ll_params=ll_params if ll_params is not None else {},
            alpha=jnp.asarray(alpha, jnp.float32),
            nan_resets=jnp.zeros(()),
            # The pool starts empty (every start taken): the first step with a done env draws it, from
            # that step's reset keys, which is where the pool-less reset draws its starts.
            starts=sim if self.start_pool else None,
            starts_used=jnp.ones(self.num_envs) if self.start_pool else None,
        )

    def step(self, state: VecState, hl_action: jax.Array) -> VecState:
        """hl_action: [num_envs, hl_action_size] in [-1, 1]."""
        sim, reward = jax.vmap(self.bilevel.hl_step, in_axes=(0, 0, None, None))(
            state.sim, hl_action, state.ll_params, state.alpha
        )
        nan = _is_nan_state(sim, reward)
        # A NaN env ends its episode as a termination with zero reward, so it cannot poison the batch.
        reward = jnp.where(nan, 0.0, reward)
        done = jnp.maximum(sim.done, nan.astype(jnp.float32))
        truncation = jnp.where(nan, 0.0, sim.info["truncation"])
        final_obs = jnp.where(nan[:, None], 0.0, sim.obs)
        episode_return = state.episode_return + reward
        violations = sim.metrics.get("violations", jnp.zeros(self.num_envs))

        keys, keys_reset = jnp.moveaxis(jax.vmap(jax.random.split)(state.keys), 1, 0)
        fresh = lambda: jax.vmap(self.bilevel.env.reset)(keys_reset)
        starts, starts_used = state.starts, state.starts_used
        if self.start_pool:
            starts, starts_used = jax.lax.cond(
                jnp.any((done > 0) & (starts_used > 0)),
                lambda: (fresh(), jnp.zeros_like(starts_used)),
                lambda: (starts, starts_used),
            )
            starts_used = jnp.maximum(starts_used, done)
            restart = lambda sim: select(done > 0, starts, sim)
        else:
            restart = lambda sim: select(done > 0, fresh(), sim)
        # The resets (a select of the whole state, and without the pool a forward pass per env) run only on
        # the high-level steps where some env is done: for tasks without early termination, one step in 63
        # while the envs run in lock-step (an env reset after a NaN runs out of phase from then on).
        sim = jax.lax.cond(jnp.any(done > 0), restart, lambda sim: sim, sim)
        info = {
            "truncation": truncation,
            "final_obs": final_obs,
            "episode_return": episode_return,
            "episode_violations": violations,
            "nan": nan.astype(jnp.float32),
        }
        return state.replace(
            sim=sim,
            obs=sim.obs,
            reward=reward,
            done=done,
            info=info,
            episode_return=jnp.where(done > 0, 0.0, episode_return),
            keys=keys,
            nan_resets=state.nan_resets + nan.sum(),
            starts=starts,
            starts_used=starts_used,
        )


def rollout_returns(
    bilevel: BiLevelEnv, hl_policy, ll_params: Any, alpha: jax.Array, keys: jax.Array
) -> dict[str, jax.Array]:
    """Whole episodes without auto-reset, for PGPE fitness and evaluation.

    hl_policy(obs [obs]) -> hl_action [hl_action_size] (deterministic); keys: [E, 2], one episode each.
    Returns {"return": [E], "violations": [E], "length": [E] simulator steps}.
    """

    def episode(key):
        sim = bilevel.env.reset(key)

        def hl_step(carry, _):
            sim, total = carry
            sim, reward = bilevel.hl_step(sim, hl_policy(sim.obs), ll_params, alpha)
            return (sim, total + reward), None

        (sim, total), _ = jax.lax.scan(hl_step, (sim, jnp.zeros(())), length=bilevel.hl_steps_per_episode)
        violations = sim.metrics.get("violations", jnp.zeros(()))
        return {"return": total, "violations": violations, "length": sim.info["steps"]}

    return jax.vmap(episode)(keys)

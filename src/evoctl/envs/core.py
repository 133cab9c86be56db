"""The 500 Hz environment layer shared by every task (SPEC §2–4).

Every registered env is a Brax `Env` run on the MJX backend at `SIM_DT` = 0.002 s with one physics step per
env step, wrapped by `EvoEnv`, which fixes the episode at `episode_sim_steps` simulator steps and exposes
what controllers need (actuated joints' addresses, ranges, gears and PD gains) so that no controller has
per-env code. The control cost is removed where each task is built (brax_tasks.py).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State, Wrapper

from evoctl.catalog import SIM_DT, EnvOptions

UNLIMITED_JOINT_RANGE = (-np.pi, np.pi)  # what a PD target of [-1, 1] spans on an unlimited joint [ours]


@dataclasses.dataclass(frozen=True)
class ActuatedJoints:
    """Per-actuator facts, in actuator order (numpy, static). Each actuator drives one joint (checked)."""

    names: tuple[str, ...]
    qpos_adr: np.ndarray  # [num_actuators] int, index into qpos
    qvel_adr: np.ndarray  # [num_actuators] int, index into qvel
    limited: np.ndarray  # [num_actuators] bool
    range_low: np.ndarray  # [num_actuators] joint range (rad or m); ±pi where unlimited
    range_high: np.ndarray
    gear: np.ndarray  # [num_actuators] actuator gear g_j
    torque_scale: np.ndarray  # [num_actuators] joint torque per unit of normalized action: g_j x ctrl slope
    reflected_inertia: np.ndarray  # [num_actuators] m_j = 1 / (M^-1)_jj at qpos0
    kp: np.ndarray  # [num_actuators]
    kd: np.ndarray  # [num_actuators]


def compute_reflected_inertia(mj_model: mujoco.MjModel, dof_adr: np.ndarray) -> np.ndarray:
    """m_j = 1 / (M^-1)_jj at qpos0, M the joint-space inertia with armature: the quantity MuJoCo's
    `dampratio` uses. (M_jj instead would over-damp coupled joints: 2.7x on the hopper's thigh.)"""
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    mass = np.zeros((mj_model.nv, mj_model.nv))
    mujoco.mj_fullM(mj_model, data, mass)
    inv_mass = np.linalg.inv(mass)
    return 1.0 / inv_mass[dof_adr, dof_adr]


def compute_pd_gains(
    reflected_inertia: np.ndarray, gear: np.ndarray, kp: float = 1.0, dampratio: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Kp and Kd in normalized torque units (SPEC §4). `gear` is the joint torque per unit of normalized
    action (`ActuatedJoints.torque_scale`): the actuator gear, times half the span of the task's
    ctrl range where its step rescales the action onto it.

    The joint feels stiffness g*Kp and damping g*Kd, so critical damping g*Kd = 2*zeta*sqrt(g*Kp*m) gives
    Kd = 2*zeta*sqrt(Kp*m/g).
    """
    kp_arr = np.full_like(gear, kp, dtype=np.float64)
    kd = 2.0 * dampratio * np.sqrt(kp_arr * reflected_inertia / gear)
    return kp_arr, kd


def actuated_joints(
    mj_model: mujoco.MjModel, kp: float = 1.0, dampratio: float = 1.0, rescales_action: bool = False
) -> ActuatedJoints:
    """rescales_action: the task's step maps the [-1, 1] action affinely onto each actuator's ctrl range
    (Brax's humanoid, humanoidstandup, inverted_pendulum, pusher), so a unit of action is half the range's
    span of ctrl; otherwise the action is the ctrl itself."""
    if np.any(mj_model.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT):
        raise ValueError("every actuator must drive a joint (trntype mjTRN_JOINT)")
    joint_ids = mj_model.actuator_trnid[:, 0]
    qpos_adr = mj_model.jnt_qposadr[joint_ids].astype(np.int32)
    qvel_adr = mj_model.jnt_dofadr[joint_ids].astype(np.int32)
    limited = mj_model.jnt_limited[joint_ids].astype(bool)
    low = np.where(limited, mj_model.jnt_range[joint_ids, 0], UNLIMITED_JOINT_RANGE[0])
    high = np.where(limited, mj_model.jnt_range[joint_ids, 1], UNLIMITED_JOINT_RANGE[1])
    gear = mj_model.actuator_gear[:, 0].astype(np.float64)
    ctrl_slope = 1.0
    if rescales_action:
        ctrl_low, ctrl_high = mj_model.actuator_ctrlrange.T.astype(np.float64)
        ctrl_slope = (ctrl_high - ctrl_low) / 2.0
    torque_scale = gear * ctrl_slope
    inertia = compute_reflected_inertia(mj_model, qvel_adr)
    kp_arr, kd = compute_pd_gains(inertia, torque_scale, kp, dampratio)
    names = tuple(mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}" for j in joint_ids)
    return ActuatedJoints(
        names, qpos_adr, qvel_adr, limited, low, high, gear, torque_scale, inertia, kp_arr, kd
    )


RewardFn = Callable[[State], jax.Array]


class EvoEnv(Wrapper):
    """A Brax env at 500 Hz with a fixed episode length and the facts controllers need.

    `step` sets `done` at `episode_sim_steps` (or earlier on the task's own termination) and
    `info["truncation"]` = 1 where the episode ended by the time limit only. It does not auto-reset:
    the training wrappers do.
    """

    def __init__(
        self,
        env: Env,
        name: str,
        options: EnvOptions,
        reward_fn: RewardFn | None = None,
        rescales_action: bool = False,
    ):
        super().__init__(env)
        self.name = name
        self.options = options
        self._reward_fn = reward_fn
        self.joints = actuated_joints(self.mj_model, options.kp, options.dampratio, rescales_action)
        # Jitted, so that JAX traces the physics once per env and shapes (an MJX step or forward pass takes
        # seconds to trace): every phase that steps or resets this env (the PPO rollout, PGPE's episodes,
        # evaluation, the auto-reset) reuses that trace. XLA inlines them where called.
        self._jitted_reset = jax.jit(self._reset)
        self._jitted_step = jax.jit(self._step)

    @functools.cached_property
    def observation_size(self) -> int:
        # Brax's own property runs `reset` eagerly (seconds to minutes of op-by-op MJX); tracing is enough.
        return int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self.env.unwrapped.sys.mj_model

    @property
    def sim_dt(self) -> float:
        return float(self.env.unwrapped.sys.opt.timestep)

    @property
    def episode_sim_steps(self) -> int:
        return self.options.episode_sim_steps

    def pd_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """(kp, kd): [action_size] arrays over the actuated joints in actuator order."""
        return self.joints.kp, self.joints.kd

    def reset(self, rng: jax.Array) -> State:
        return self._jitted_reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return self._jitted_step(state, action)

    def _reset(self, rng: jax.Array) -> State:
        state = _as_arrays(self.env.reset(rng))
        info = {**state.info, "steps": jnp.zeros((), jnp.int32), "truncation": jnp.zeros(())}
        return state.replace(info=info)

    def _step(self, state: State, action: jax.Array) -> State:
        steps = state.info["steps"] + 1
        state = _as_arrays(self.env.step(state, action))
        if self._reward_fn is not None:
            state = state.replace(reward=self._reward_fn(state))
        timeout = (steps >= self.options.episode_sim_steps).astype(jnp.float32)
        task_done = state.done.astype(jnp.float32)
        info = {**state.info, "steps": steps, "truncation": timeout * (1.0 - task_done)}
        return state.replace(done=jnp.maximum(task_done, timeout), info=info)


def _as_arrays(state: State) -> State:
    """Brax tasks return some terms as Python floats (hopper's `reward_healthy`, inverted_pendulum's reward);
    `lax.scan` carries and per-env selects need arrays of a fixed dtype."""
    as_array = lambda x: jnp.asarray(x, jnp.float32) if isinstance(x, float | int) else x
    return state.replace(
        reward=as_array(state.reward),
        done=as_array(state.done),
        metrics=jax.tree.map(as_array, state.metrics),
    )


def retime(env: Env, sim_dt: float = SIM_DT) -> Env:
    """Sets the physics timestep to `sim_dt` on the env's MJX system and its MuJoCo model."""
    env.sys = env.sys.tree_replace({"opt.timestep": sim_dt})
    env.sys.mj_model.opt.timestep = sim_dt
    return env

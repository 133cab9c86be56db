"""reacher1d and safety_reacher: a 1-DoF planar arm (SPEC §3, [ours] in detail).

reacher1d: the goal angle is drawn per episode, uniform in [-pi, pi); the start angle is uniform in
[-0.1, 0.1], its velocity in [-0.005, 0.005]. Reward per simulator step: minus the fingertip's distance to
the goal point (m).
Observation [7]: cos q, sin q, qdot, cos goal, sin goal, fingertip - goal (x, y). The fingertip is MJX's
`site_xpos`, which a step computes before it integrates (as the Brax tasks' `x` is): it is where the tip was
at the step's start, so fingertip - goal and the reward lag q and qdot by one simulator step (2 ms).

safety_reacher (the paper's "Safety Critical Reacher"): goal fixed at q = pi/2, start at q = 0. In
`obstacle_prob` of the episodes an obstacle stands at a random angle between start and goal; a touch sensor on
it is appended to the observation [8]; each step whose contact force exceeds `force_threshold` costs
`violation_penalty` and counts in `metrics["violations"]` (the running count of the episode).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf

from evoctl.catalog import SIM_DT, EnvOptions, SafetyOptions
from evoctl.envs.core import EvoEnv
from evoctl.envs.safety import ObstacleSafety

ASSETS = Path(__file__).parent / "assets"
ARM_LENGTH = 0.2  # m, fingertip radius (reacher1d.xml)
OBSTACLE_RADIUS = 0.12  # m from the hinge: on the arm's path
OBSTACLE_ANGLE_MARGIN = 0.2  # rad kept free next to start and goal


def _goal_point(goal_angle: jax.Array) -> jax.Array:
    return ARM_LENGTH * jnp.stack([jnp.cos(goal_angle), jnp.sin(goal_angle)])


class Reacher1D(PipelineEnv):
    """The base task; `fixed_goal`/`fixed_start` turn it into safety_reacher's deterministic setting."""

    def __init__(
        self, xml: str = "reacher1d.xml", fixed_goal: float | None = None, fixed_start: bool = False
    ):
        # not mjcf.load: its body fusing would weld the mocap obstacle to the world
        model = mujoco.MjModel.from_xml_path(str(ASSETS / xml))
        sys = mjcf.load_model(model).tree_replace({"opt.timestep": SIM_DT})
        super().__init__(sys=sys, backend="mjx", n_frames=1)
        self._fixed_goal = fixed_goal
        self._fixed_start = fixed_start
        self._tip_site = self.sys.mj_model.site("fingertip").id

    def _draw_start(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self._fixed_start:
            return jnp.zeros(1), jnp.zeros(1)
        key_q, key_qd = jax.random.split(key)
        q = jax.random.uniform(key_q, (1,), minval=-0.1, maxval=0.1)
        qd = jax.random.uniform(key_qd, (1,), minval=-0.005, maxval=0.005)
        return q, qd

    def _draw_goal(self, key: jax.Array) -> jax.Array:
        if self._fixed_goal is not None:
            return jnp.asarray(self._fixed_goal, jnp.float32)
        return jax.random.uniform(key, (), minval=-jnp.pi, maxval=jnp.pi)

    def reset(self, rng: jax.Array) -> State:
        key_start, key_goal = jax.random.split(rng)
        q, qd = self._draw_start(key_start)
        pipeline_state = self.pipeline_init(q, qd)
        info = {"goal": self._draw_goal(key_goal)}
        obs = self._get_obs(pipeline_state, info)
        return State(
            pipeline_state,
            obs,
            jnp.zeros(()),
            jnp.zeros(()),
            {"distance": self._distance(pipeline_state, info)},
            info,
        )

    def step(self, state: State, action: jax.Array) -> State:
        pipeline_state = self.pipeline_step(state.pipeline_state, action)
        distance = self._distance(pipeline_state, state.info)
        metrics = {**state.metrics, "distance": distance}
        obs = self._get_obs(pipeline_state, state.info)
        return state.replace(pipeline_state=pipeline_state, obs=obs, reward=-distance, metrics=metrics)

    def _tip_to_goal(self, pipeline_state, info) -> jax.Array:
        return pipeline_state.site_xpos[self._tip_site, :2] - _goal_point(info["goal"])

    def _distance(self, pipeline_state, info) -> jax.Array:
        return jnp.linalg.norm(self._tip_to_goal(pipeline_state, info))

    def _get_obs(self, pipeline_state, info) -> jax.Array:
        q, qd, goal = pipeline_state.q[0], pipeline_state.qd[0], info["goal"]
        head = jnp.stack([jnp.cos(q), jnp.sin(q), qd, jnp.cos(goal), jnp.sin(goal)])
        return jnp.concatenate([head, self._tip_to_goal(pipeline_state, info)])


class SafetyReacher(Reacher1D):
    def __init__(self, options: SafetyOptions):
        super().__init__("safety_reacher.xml", fixed_goal=jnp.pi / 2, fixed_start=True)
        self._safety = ObstacleSafety.for_model(self.sys.mj_model, options)

    def reset(self, rng: jax.Array) -> State:
        key, key_present, key_angle = jax.random.split(rng, 3)
        angle = jax.random.uniform(
            key_angle, minval=OBSTACLE_ANGLE_MARGIN, maxval=jnp.pi / 2 - OBSTACLE_ANGLE_MARGIN
        )
        position = jnp.array([OBSTACLE_RADIUS * jnp.cos(angle), OBSTACLE_RADIUS * jnp.sin(angle), 0.02])
        return self._safety.place(super().reset(key), key_present, position, obstacle_angle=angle)

    def step(self, state: State, action: jax.Array) -> State:
        return self._safety.add_terms(super().step(state, action))


def make_reacher1d(name: str, options: EnvOptions) -> EvoEnv:
    return EvoEnv(Reacher1D(), name, options)


def make_safety_reacher(name: str, options: SafetyOptions) -> EvoEnv:
    return EvoEnv(SafetyReacher(options), name, options)

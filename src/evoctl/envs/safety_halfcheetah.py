"""safety_halfcheetah [ours]: halfcheetah with an obstacle ahead in `obstacle_prob` of the episodes.

The obstacle is a low hurdle on a mocap body added to Brax's half_cheetah.xml (after every other body, so the
task's own indices are unchanged), placed at a random distance ahead of the start; a touch sensor on a site
enclosing it reads the contact force, which is appended to the observation and penalised like
safety_reacher's (see `add_safety_terms`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State
from brax.envs.half_cheetah import Halfcheetah
from brax.io import mjcf
from etils import epath

from evoctl.envs.core import EvoEnv, SafetyOptions, retime
from evoctl.envs.reacher1d import PARKED, add_safety_terms

HURDLE_HALF_SIZE = (0.05, 1.0, 0.08)  # m: thin, wide across the plane of motion, 16 cm high
HURDLE_DISTANCE = (1.0, 3.0)  # m ahead of the start, uniform


def _cheetah_with_hurdle() -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_file(str(epath.resource_path("brax") / "envs/assets/half_cheetah.xml"))
    # Brax's per-body custom parameters need one more entry for the new body (unused by the MJX backend).
    per_body = spec.numeric("constraint_ang_damping")
    per_body.data = [*per_body.data, 0.0]
    per_body.size = len(per_body.data)
    body = spec.worldbody.add_body(name="obstacle", mocap=True, pos=PARKED.tolist())
    body.add_geom(
        name="obstacle",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=HURDLE_HALF_SIZE,
        contype=1,
        density=0.0,  # massless: the model's settotalmass must not move mass from the cheetah to the hurdle
        conaffinity=1,
        rgba=[0.8, 0.2, 0.2, 1],
    )
    zone = [h + 0.02 for h in HURDLE_HALF_SIZE]
    body.add_site(name="obstacle_zone", type=mujoco.mjtGeom.mjGEOM_BOX, size=zone, rgba=[0.8, 0.2, 0.2, 0.2])
    spec.add_sensor(
        name="obstacle_touch",
        type=mujoco.mjtSensor.mjSENS_TOUCH,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="obstacle_zone",
    )
    return spec.compile()


class SafetyHalfcheetah(Halfcheetah):
    def __init__(self, options: SafetyOptions):
        super().__init__(backend="mjx", n_frames=1, ctrl_cost_weight=0.0)
        self.sys = mjcf.load_model(_cheetah_with_hurdle())
        self._options = options
        self._touch_adr = int(self.sys.mj_model.sensor("obstacle_touch").adr[0])

    def reset(self, rng: jax.Array) -> State:
        key, key_present, key_dist = jax.random.split(rng, 3)
        state = super().reset(key)
        present = jax.random.bernoulli(key_present, self._options.obstacle_prob)
        distance = jax.random.uniform(key_dist, minval=HURDLE_DISTANCE[0], maxval=HURDLE_DISTANCE[1])
        placed = jnp.array([distance, 0.0, HURDLE_HALF_SIZE[2]])
        pipeline_state = state.pipeline_state.replace(mocap_pos=jnp.where(present, placed, PARKED)[None])
        info = {**state.info, "obstacle": present.astype(jnp.float32), "obstacle_distance": distance}
        state = state.replace(pipeline_state=pipeline_state, info=info)
        return add_safety_terms(state, self._touch_adr, self._options, reset=True)

    def step(self, state: State, action: jax.Array) -> State:
        return add_safety_terms(super().step(state, action), self._touch_adr, self._options)


def make_safety_halfcheetah(name: str, options: SafetyOptions) -> EvoEnv:
    return EvoEnv(retime(SafetyHalfcheetah(options)), name, options)

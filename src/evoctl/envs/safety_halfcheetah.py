"""safety_halfcheetah [ours]: halfcheetah with an obstacle ahead in `obstacle_prob` of the episodes.

The obstacle is a low hurdle on a mocap body added to Brax's half_cheetah.xml (after every other body, so the
task's own indices are unchanged), placed at a random distance ahead of the start; a touch sensor on a site
enclosing it reads the contact force, which is appended to the observation and penalised like
safety_reacher's (`evoctl.envs.safety`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State
from brax.envs.half_cheetah import Halfcheetah
from brax.io import mjcf
from etils import epath

from evoctl.catalog import SafetyOptions
from evoctl.envs.core import EvoEnv, retime
from evoctl.envs.safety import PARKED, ObstacleSafety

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
        # touched by the cheetah's geoms (contype 1), not by the floor (contype 0): MJX, unlike MuJoCo's C,
        # keeps the pair of a mocap body and the world, and the parked hurdle, 10 m inside the floor's
        # half-space, gave contacts of ~1e19 N that swamped the solver's cost and changed the cheetah's motion
        contype=0,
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
    return spec.compile()  # in make_env: MuJoCo's warning about Brax's settotalmass is dropped


class SafetyHalfcheetah(Halfcheetah):
    def __init__(self, options: SafetyOptions):
        super().__init__(backend="mjx", n_frames=1, ctrl_cost_weight=0.0)
        self.sys = mjcf.load_model(_cheetah_with_hurdle())
        self._safety = ObstacleSafety.for_model(self.sys.mj_model, options)

    def reset(self, rng: jax.Array) -> State:
        key, key_present, key_dist = jax.random.split(rng, 3)
        distance = jax.random.uniform(key_dist, minval=HURDLE_DISTANCE[0], maxval=HURDLE_DISTANCE[1])
        position = jnp.array([distance, 0.0, HURDLE_HALF_SIZE[2]])
        return self._safety.place(super().reset(key), key_present, position, obstacle_distance=distance)

    def step(self, state: State, action: jax.Array) -> State:
        return self._safety.add_terms(super().step(state, action))


def make_safety_halfcheetah(name: str, options: SafetyOptions) -> EvoEnv:
    return EvoEnv(retime(SafetyHalfcheetah(options)), name, options)

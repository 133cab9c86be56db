"""The safety rule shared by safety_reacher and safety_halfcheetah (SPEC §3; details [ours]).

Each model has an obstacle on a mocap body and a MuJoCo touch sensor `obstacle_touch` on a site enclosing it.
At reset the obstacle is placed in the scene in `obstacle_prob` of the episodes (elsewhere it waits at
`PARKED`, far from everything); at every step its contact force is appended to the observation, and a force
above `force_threshold` costs `violation_penalty` reward and counts as one violation.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from evoctl.catalog import SafetyOptions

PARKED = np.array([0.0, 0.0, -10.0])  # where the obstacle waits (numpy: importing must not start JAX)


@dataclasses.dataclass(frozen=True)
class ObstacleSafety:
    options: SafetyOptions
    touch_adr: int  # index of the touch reading in sensordata

    @classmethod
    def for_model(cls, mj_model: mujoco.MjModel, options: SafetyOptions) -> ObstacleSafety:
        return cls(options, int(mj_model.sensor("obstacle_touch").adr[0]))

    def place(self, state: State, key: jax.Array, position: jax.Array, **info: jax.Array) -> State:
        """At reset: the obstacle at `position` [3] with probability obstacle_prob; `info` into state.info."""
        present = jax.random.bernoulli(key, self.options.obstacle_prob)
        mocap_pos = jnp.where(present, position, PARKED)[None]
        pipeline_state = state.pipeline_state.replace(mocap_pos=mocap_pos)
        info = {**state.info, **info, "obstacle": present.astype(jnp.float32)}
        return self.add_terms(state.replace(pipeline_state=pipeline_state, info=info), reset=True)

    def add_terms(self, state: State, reset: bool = False) -> State:
        """Appends the contact force to the observation, penalises and counts violations.

        metrics["contact_force"]: this step's force (N); metrics["violation"]: 1 if it exceeded the threshold;
        metrics["violations"]: the episode's running count (its value at `done` is the episode's count).
        """
        force = state.pipeline_state.sensordata[self.touch_adr]
        if reset:  # the obstacle was placed after the reset's forward pass: no contact yet
            force, count = jnp.zeros_like(force), jnp.zeros(())
        else:
            count = state.metrics["violations"]
        violation = (force > self.options.force_threshold).astype(jnp.float32)
        reward = state.reward - self.options.violation_penalty * violation
        metrics = {
            **state.metrics,
            "contact_force": force,
            "violation": violation,
            "violations": count + violation,
        }
        obs = jnp.concatenate([state.obs, force[None]])
        return state.replace(obs=obs, reward=reward, metrics=metrics)

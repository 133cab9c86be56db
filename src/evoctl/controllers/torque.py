"""Direct torque control, the paper's torque baselines of Table 3 (SPEC §4): `torque` and `torque_500hz`.

The high-level action is the torque itself, clipped to [-1, 1] and held for `substeps` simulator steps: 16 for
`torque` (31.25 Hz), 1 for `torque_500hz` (PPO acts at every simulator step).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from evoctl.controllers.base import ControllerState, JointReading
from evoctl.controllers.pd import ControllerBase


@dataclasses.dataclass(frozen=True)
class DirectTorque(ControllerBase):
    """u = clip(hl_action, -1, 1). hl_action: [n_act]. ControllerState.q_target is unused (q at `begin`)."""

    name: str = "torque"

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """reading.q: [n_act] -> ControllerState(q_target = q), kept only for the fixed carry structure."""
        del hl_action
        return ControllerState(q_target=jnp.asarray(reading.q, jnp.float32))

    def apply(self, params, ctrl_state, hl_action, reading, alpha):
        """hl_action: [n_act] -> (torque [n_act], ctrl_state unchanged)."""
        del params, reading, alpha
        return jnp.clip(hl_action, -1.0, 1.0), ctrl_state

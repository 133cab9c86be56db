"""EvoControl's learned low-level controller beta_phi and its variants (paper: Algorithm 2, Table 2; SPEC §4).

u = alpha * PD(hl_action, reading) + (1 - alpha) * MLP_phi(inputs), with PD `pd`'s law and target mapping and
alpha annealed from 1 (pure PD) to 0 (pure MLP) by the training loop. Both terms lie in [-1, 1], so the convex
combination does too. The MLP's inputs per variant (`MLP_INPUTS`, the paper's Table 2):

| variant | inputs | size |
|---|---|---|
| `mlp` | hl_action, obs | n_act + obs_size |
| `mlp_joint` | hl_action, q, qd | 3 * n_act |
| `mlp_error` | q_target - q, qd | 2 * n_act |
| `mlp_target` | hl_action | n_act |

[ours] The network: hidden layers of 64 and 64, tanh, and a tanh output; hidden layers use flax's default
(LeCun normal) init, the output layer an orthogonal init of scale 0.01, so a fresh MLP outputs torques near 0.
The MLP sees the high-level action clipped to [-1, 1] (what the PD term sees) and the raw, unnormalized
observation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from evoctl.controllers.base import ControllerState, JointReading, Params, compute_pd_torque
from evoctl.controllers.pd import ControllerBase

HIDDEN_SIZES = (64, 64)  # [ours]
OUT_INIT_SCALE = 0.01  # [ours]


class LowLevelMLP(nn.Module):
    """tanh MLP with a tanh output. [..., in] -> [..., out_size] in [-1, 1]."""

    hidden_sizes: tuple[int, ...]
    out_size: int
    out_init_scale: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for size in self.hidden_sizes:
            x = nn.tanh(nn.Dense(size)(x))
        x = nn.Dense(self.out_size, kernel_init=nn.initializers.orthogonal(self.out_init_scale))(x)
        return nn.tanh(x)


class MLPInput(NamedTuple):
    """size(n_act, obs_size) -> int; build(hl_action [n_act], q_target [n_act], reading) -> [size]."""

    size: Callable[[int, int], int]
    build: Callable[[jax.Array, jax.Array, JointReading], jax.Array]


MLP_INPUTS: dict[str, MLPInput] = {
    "obs": MLPInput(lambda n, obs: n + obs, lambda a, target, r: jnp.concatenate([a, r.obs])),
    "joint": MLPInput(lambda n, obs: 3 * n, lambda a, target, r: jnp.concatenate([a, r.q, r.qd])),
    "error": MLPInput(lambda n, obs: 2 * n, lambda a, target, r: jnp.concatenate([target - r.q, r.qd])),
    "target": MLPInput(lambda n, obs: n, lambda a, target, r: a),
}


@dataclasses.dataclass(frozen=True)
class MixedMLP(ControllerBase):
    """The mlp family. inputs: a key of `MLP_INPUTS`. params: flax params {"params": ...} of `network`.

    ControllerState.q_target: `pd`'s target, set in `begin`. `apply` has no Python branch on params or alpha,
    so it vmaps over a population of params (PGPE).
    """

    name: str = "mlp"
    inputs: str = "obs"
    hidden_sizes: tuple[int, ...] = HIDDEN_SIZES
    out_init_scale: float = OUT_INIT_SCALE
    trainable: ClassVar[bool] = True

    def __post_init__(self):
        super().__post_init__()
        if self.inputs not in MLP_INPUTS:
            raise ValueError(f"lowlevel.inputs must be one of {sorted(MLP_INPUTS)}, got {self.inputs!r}")
        object.__setattr__(self, "hidden_sizes", tuple(int(s) for s in self.hidden_sizes))
        if not self.hidden_sizes or min(self.hidden_sizes) <= 0:
            raise ValueError(f"lowlevel.hidden_sizes must be positive ints, got {self.hidden_sizes!r}")

    @property
    def input_size(self) -> int:
        return MLP_INPUTS[self.inputs].size(self.n_act, self.obs_size)

    @property
    def network(self) -> LowLevelMLP:
        return LowLevelMLP(self.hidden_sizes, self.n_act, self.out_init_scale)

    def init(self, key: jax.Array) -> Params:
        """key -> flax params of `network` for an [input_size] input."""
        return self.network.init(key, jnp.zeros((self.input_size,), jnp.float32))

    def mlp_torque(self, params: Params, q_target: jax.Array, hl_action: jax.Array, reading: JointReading):
        """The MLP term alone: -> [n_act] in [-1, 1]."""
        x = MLP_INPUTS[self.inputs].build(jnp.clip(hl_action, -1.0, 1.0), q_target, reading)
        return self.network.apply(params, x)

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """hl_action: [n_act] -> ControllerState(q_target = `pd`'s target [n_act])."""
        del reading
        return ControllerState(q_target=self.joints.map_to_range(hl_action))

    def apply(self, params, ctrl_state, hl_action, reading, alpha):
        """hl_action: [n_act], alpha: [] -> (torque [n_act], ctrl_state unchanged)."""
        kp, kd = self.joints.gains()
        pd = compute_pd_torque(kp, kd, ctrl_state.q_target, reading.q, reading.qd)
        mlp = self.mlp_torque(params, ctrl_state.q_target, hl_action, reading)
        alpha = jnp.clip(alpha, 0.0, 1.0)
        # The outer clip only absorbs float rounding of the mixture; it is the identity at alpha = 0 and 1.
        return jnp.clip(alpha * pd + (1.0 - alpha) * mlp, -1.0, 1.0), ctrl_state

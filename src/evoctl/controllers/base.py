"""What every low-level controller shares (SPEC §4; the paper's low-level policy beta of Algorithm 1).

A low-level controller turns the high-level action `a_k` (held for `substeps` simulator steps) and the current
joint reading into a torque `u` at every simulator step: `u = beta(s_{k+i}, a_k)`. Torques are in the env's
normalized action units [-1, 1]. Everything here works on one env (unbatched); callers vmap.

The joint facts a controller needs are captured at construction as tuples (`JointFacts`), so every controller
is a frozen, hashable dataclass and can be a static argument of `jax.jit`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from evoctl.envs.core import ActuatedJoints

Params = Any  # a pytree; {} for controllers with nothing to train


class JointReading(NamedTuple):
    """What a controller reads at one simulator step. obs: [obs_size]; q, qd: [n_act] (actuator order)."""

    obs: jax.Array
    q: jax.Array
    qd: jax.Array


@flax.struct.dataclass
class ControllerState:
    """The per-high-level-step carry, the same structure for every controller so it can be a `lax.scan` carry.

    q_target: [n_act] the PD position target. `pd`, `pd_kp` and the mlp family set it once in `begin`;
    `pd_delta` sets it from q at `begin`; `pd_velocity` integrates it at every simulator step; the torque
    controllers do not use it (they store q at `begin`).
    """

    q_target: jax.Array


@dataclasses.dataclass(frozen=True)
class JointFacts:
    """The actuated joints' static facts in actuator order, as tuples (hashable).

    kp, kd: PD gains in normalized torque units (SPEC §4). range_low, range_high: joint range (±pi where
    unlimited). limited: whether the range is a real joint limit (targets are clipped only there).
    """

    kp: tuple[float, ...]
    kd: tuple[float, ...]
    range_low: tuple[float, ...]
    range_high: tuple[float, ...]
    limited: tuple[bool, ...]

    def __post_init__(self):
        sizes = {len(self.kp), len(self.kd), len(self.range_low), len(self.range_high), len(self.limited)}
        if len(sizes) != 1 or 0 in sizes:
            raise ValueError(f"JointFacts fields must be non-empty and of one length, got sizes {sizes}")
        if any(lo >= hi for lo, hi in zip(self.range_low, self.range_high, strict=True)):
            raise ValueError(f"range_low must be < range_high, got {self.range_low} and {self.range_high}")

    @classmethod
    def create(cls, kp, kd, range_low, range_high, limited) -> JointFacts:
        """From arrays or sequences of [n_act] (any numeric type)."""

        def floats(x):
            return tuple(float(v) for v in np.asarray(x, np.float64).reshape(-1))

        limited = tuple(bool(v) for v in np.asarray(limited).reshape(-1))
        return cls(floats(kp), floats(kd), floats(range_low), floats(range_high), limited)

    @classmethod
    def from_env_joints(cls, joints: ActuatedJoints) -> JointFacts:
        return cls.create(joints.kp, joints.kd, joints.range_low, joints.range_high, joints.limited)

    @property
    def n_act(self) -> int:
        return len(self.kp)

    @property
    def span(self) -> np.ndarray:
        """[n_act] range_high - range_low."""
        return np.asarray(self.range_high) - np.asarray(self.range_low)

    def gains(self) -> tuple[jax.Array, jax.Array]:
        """(kp, kd): [n_act] float32."""
        return jnp.asarray(self.kp, jnp.float32), jnp.asarray(self.kd, jnp.float32)

    def map_to_range(self, action: jax.Array) -> jax.Array:
        """[n_act] action in [-1, 1] (clipped first) -> [n_act] target, linear on [range_low, range_high]."""
        low = jnp.asarray(self.range_low, jnp.float32)
        high = jnp.asarray(self.range_high, jnp.float32)
        action = jnp.clip(action, -1.0, 1.0)
        return low + 0.5 * (action + 1.0) * (high - low)

    def clip_to_limits(self, q_target: jax.Array) -> jax.Array:
        """[n_act] -> [n_act], clipped to the range on limited joints only.

        [ours] An unlimited joint's ±pi is only what `pd`'s action spans; clipping a relative target there
        would stop a hinge from turning through pi (reacher1d's goal is anywhere on the circle).
        """
        low = jnp.asarray(self.range_low, jnp.float32)
        high = jnp.asarray(self.range_high, jnp.float32)
        limited = jnp.asarray(self.limited)
        return jnp.where(limited, jnp.clip(q_target, low, high), q_target)


def compute_pd_torque(kp, kd, q_target, q, qd) -> jax.Array:
    """The PD law of SPEC §4 / the paper's fixed PD baselines: clip(kp * (q_target - q) - kd * qd, -1, 1).

    All arguments broadcast; typically [n_act] each. Returns the torque in normalized action units.
    """
    return jnp.clip(kp * (q_target - q) - kd * qd, -1.0, 1.0)


class LowLevelController(Protocol):
    """The one interface of every low-level controller (SPEC §4 table).

    name: the registry name. hl_action_size: size of the high-level action (`pd_kp`: 2 * n_act, else n_act).
    substeps: simulator steps per high-level step (G = 16; `torque_500hz`: 1). trainable: PGPE trains the
    params (the mlp family) or there are none.
    """

    name: str

    @property
    def hl_action_size(self) -> int: ...

    @property
    def substeps(self) -> int: ...

    @property
    def trainable(self) -> bool: ...

    def init(self, key: jax.Array) -> Params:
        """key: a PRNG key -> params (a pytree; {} for non-trainable controllers)."""
        ...

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """At the start of each high-level step. hl_action: [hl_action_size]."""
        ...

    def apply(
        self,
        params: Params,
        ctrl_state: ControllerState,
        hl_action: jax.Array,
        reading: JointReading,
        alpha: jax.Array,
    ) -> tuple[jax.Array, ControllerState]:
        """One simulator step. hl_action: [hl_action_size]; alpha: [] in [0, 1] (the PD weight, used by the
        mlp family only). Returns (torque [n_act] in [-1, 1], the next ControllerState)."""
        ...

"""The fixed PD baselines of the paper's Table 3 (SPEC §4): `pd`, `pd_delta`, `pd_velocity`, `pd_kp`.

Each reads the high-level action as a PD target (or a change of one) and applies the PD law
`u = clip(kp * (q_target - q) - kd * qd, -1, 1)` with the env's gains at every simulator step. High-level
actions are clipped to [-1, 1] before they are read [ours]: PPO's Gaussian samples are unbounded.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from evoctl.catalog import SIM_DT, SUBSTEPS
from evoctl.controllers.base import ControllerState, JointFacts, JointReading, Params, compute_pd_torque

DELTA_SPAN_FRACTION = 0.25  # [ours] pd_delta's default max_delta: a quarter of each joint's range span
VELOCITY_SPANS_PER_S = 1.0  # [ours] pd_velocity's default max_velocity: one range span per second
KP_SCALE_RANGE = (0.1, 2.0)  # [ours] pd_kp's stiffness scale at action -1 and +1 (1 at action 0)


def _per_joint(name: str, value, default: np.ndarray, n_act: int) -> tuple[float, ...]:
    """None -> default; a number -> broadcast to [n_act]; a sequence of n_act. All must be > 0."""
    arr = default if value is None else np.broadcast_to(np.asarray(value, np.float64), (n_act,))
    arr = np.asarray(arr, np.float64).reshape(-1)
    if arr.shape != (n_act,) or not np.all(arr > 0):
        raise ValueError(f"lowlevel.{name} must be > 0, a number or {n_act} numbers, got {value!r}")
    return tuple(float(v) for v in arr)


@dataclasses.dataclass(frozen=True)
class ControllerBase:
    """Fields shared by every controller; `init` gives no params. Subclasses define `begin` and `apply`."""

    joints: JointFacts
    obs_size: int
    name: str = "pd"
    substeps: int = SUBSTEPS
    trainable: ClassVar[bool] = False

    def __post_init__(self):
        if not isinstance(self.obs_size, int) or self.obs_size <= 0:
            raise ValueError(f"obs_size must be a positive int, got {self.obs_size!r}")
        if not isinstance(self.substeps, int) or self.substeps <= 0:
            raise ValueError(f"lowlevel.substeps must be a positive int, got {self.substeps!r}")

    @property
    def n_act(self) -> int:
        return self.joints.n_act

    @property
    def hl_action_size(self) -> int:
        return self.n_act

    def init(self, key: jax.Array) -> Params:
        del key
        return {}

    def pd_torque(self, q_target: jax.Array, reading: JointReading) -> jax.Array:
        """[n_act] -> [n_act] the PD law with the env's gains."""
        kp, kd = self.joints.gains()
        return compute_pd_torque(kp, kd, q_target, reading.q, reading.qd)


@dataclasses.dataclass(frozen=True)
class PositionPD(ControllerBase):
    """`pd` (paper: PD Position): the action in [-1, 1] maps onto each joint's range (±pi if unlimited)."""

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """hl_action: [n_act] -> ControllerState(q_target [n_act])."""
        del reading
        return ControllerState(q_target=self.joints.map_to_range(hl_action))

    def apply(self, params, ctrl_state, hl_action, reading, alpha):
        """-> (torque [n_act], ctrl_state unchanged)."""
        del params, hl_action, alpha
        return self.pd_torque(ctrl_state.q_target, reading), ctrl_state


@dataclasses.dataclass(frozen=True)
class DeltaPD(ControllerBase):
    """`pd_delta` (paper: PD Position Delta): q_target = q at the start of the high-level step + action *
    max_delta, clipped to the range on limited joints.

    max_delta: rad (or m) per joint, a number or [n_act]; None [ours] = `DELTA_SPAN_FRACTION` (0.25) of each
    joint's range span (pi/2 on an unlimited hinge). After construction it is always an [n_act] tuple.
    """

    name: str = "pd_delta"
    max_delta: float | tuple[float, ...] | None = None

    def __post_init__(self):
        super().__post_init__()
        default = DELTA_SPAN_FRACTION * self.joints.span
        object.__setattr__(self, "max_delta", _per_joint("max_delta", self.max_delta, default, self.n_act))

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """hl_action: [n_act], reading.q: [n_act] -> ControllerState(q_target [n_act])."""
        delta = jnp.clip(hl_action, -1.0, 1.0) * jnp.asarray(self.max_delta, jnp.float32)
        return ControllerState(q_target=self.joints.clip_to_limits(reading.q + delta))

    def apply(self, params, ctrl_state, hl_action, reading, alpha):
        """-> (torque [n_act], ctrl_state unchanged)."""
        del params, hl_action, alpha
        return self.pd_torque(ctrl_state.q_target, reading), ctrl_state


@dataclasses.dataclass(frozen=True)
class VelocityPD(ControllerBase):
    """`pd_velocity` (paper: PD Integrated Velocity): the action * max_velocity is a target velocity,
    integrated into the position target at every simulator step (500 Hz), starting from q at `begin`.

    Each step: q_target <- clip(q_target + v * sim_dt) (the clip on limited joints only), then the PD law on
    the new target, so after k steps the target has moved by k * sim_dt * v.
    max_velocity: per joint, a number or [n_act]; None [ours] = `VELOCITY_SPANS_PER_S` (1) range span per
    second (2*pi rad/s on an unlimited hinge, ~0.2 rad per high-level step).
    """

    name: str = "pd_velocity"
    max_velocity: float | tuple[float, ...] | None = None
    sim_dt: float = SIM_DT

    def __post_init__(self):
        super().__post_init__()
        default = VELOCITY_SPANS_PER_S * self.joints.span
        velocity = _per_joint("max_velocity", self.max_velocity, default, self.n_act)
        object.__setattr__(self, "max_velocity", velocity)
        if not self.sim_dt > 0:
            raise ValueError(f"sim_dt must be > 0, got {self.sim_dt!r}")

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """reading.q: [n_act] -> ControllerState(q_target = q, clipped on limited joints)."""
        del hl_action
        return ControllerState(q_target=self.joints.clip_to_limits(reading.q))

    def apply(self, params, ctrl_state, hl_action, reading, alpha):
        """hl_action: [n_act] -> (torque [n_act], ControllerState with the integrated q_target)."""
        del params, alpha
        velocity = jnp.clip(hl_action, -1.0, 1.0) * jnp.asarray(self.max_velocity, jnp.float32)
        q_target = self.joints.clip_to_limits(ctrl_state.q_target + velocity * self.sim_dt)
        return self.pd_torque(q_target, reading), ctrl_state.replace(q_target=q_target)


@dataclasses.dataclass(frozen=True)
class StiffnessPD(ControllerBase):
    """`pd_kp` (paper: PD Position & Kp): hl_action [2 * n_act]; the first n_act are `pd`'s targets, the last
    n_act a per-joint stiffness scale s: kp' = s * kp and kd' = sqrt(s) * kd, which keeps the critically
    damped ratio kd / sqrt(kp) of SPEC §4.

    [ours] s is piecewise linear in the action: -1 -> kp_scale_min (0.1), 0 -> 1 (the env's tuned gains, so a
    zero-mean initial policy starts as `pd`), +1 -> kp_scale_max (2).
    """

    name: str = "pd_kp"
    kp_scale_min: float = KP_SCALE_RANGE[0]
    kp_scale_max: float = KP_SCALE_RANGE[1]

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 < self.kp_scale_min < 1.0 < self.kp_scale_max:
            raise ValueError(
                "lowlevel.kp_scale_min and kp_scale_max must satisfy 0 < min < 1 < max, got "
                f"{self.kp_scale_min!r} and {self.kp_scale_max!r}"
            )

    @property
    def hl_action_size(self) -> int:
        return 2 * self.n_act

    def stiffness_scale(self, action: jax.Array) -> jax.Array:
        """[n_act] action in [-1, 1] (clipped) -> [n_act] scale in [kp_scale_min, kp_scale_max]."""
        action = jnp.clip(action, -1.0, 1.0)
        return 1.0 + jnp.where(action < 0, 1.0 - self.kp_scale_min, self.kp_scale_max - 1.0) * action

    def begin(self, hl_action: jax.Array, reading: JointReading) -> ControllerState:
        """hl_action: [2 * n_act] -> ControllerState(q_target [n_act])."""
        del reading
        return ControllerState(q_target=self.joints.map_to_range(hl_action[: self.n_act]))

    def apply(self, params, ctrl_state, hl_action, reading, alpha):
        """hl_action: [2 * n_act] -> (torque [n_act], ctrl_state unchanged)."""
        del params, alpha
        scale = self.stiffness_scale(hl_action[self.n_act :])
        kp, kd = self.joints.gains()
        torque = compute_pd_torque(
            scale * kp, jnp.sqrt(scale) * kd, ctrl_state.q_target, reading.q, reading.qd
        )
        return torque, ctrl_state

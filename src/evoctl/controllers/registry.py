"""The `lowlevel=` registry: the ten controllers of SPEC §4 by name."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

from evoctl.controllers.base import JointFacts, LowLevelController
from evoctl.controllers.mlp import MixedMLP
from evoctl.controllers.pd import DeltaPD, PositionPD, StiffnessPD, VelocityPD
from evoctl.controllers.torque import DirectTorque

if TYPE_CHECKING:
    from evoctl.envs.core import EvoEnv

ControllerFactory = Callable[..., LowLevelController]  # (joints: JointFacts, obs_size: int, **overrides)

CONTROLLERS: dict[str, ControllerFactory] = {
    "pd": functools.partial(PositionPD, name="pd"),
    "pd_delta": functools.partial(DeltaPD, name="pd_delta"),
    "pd_velocity": functools.partial(VelocityPD, name="pd_velocity"),
    "pd_kp": functools.partial(StiffnessPD, name="pd_kp"),
    "torque": functools.partial(DirectTorque, name="torque"),
    "torque_500hz": functools.partial(DirectTorque, name="torque_500hz", substeps=1),
    "mlp": functools.partial(MixedMLP, name="mlp", inputs="obs"),
    "mlp_joint": functools.partial(MixedMLP, name="mlp_joint", inputs="joint"),
    "mlp_error": functools.partial(MixedMLP, name="mlp_error", inputs="error"),
    "mlp_target": functools.partial(MixedMLP, name="mlp_target", inputs="target"),
}


def controller_names() -> list[str]:
    return list(CONTROLLERS)


def controller_options(name: str) -> list[str]:
    """The fields `overrides` may set for `name` (those the registry does not fix)."""
    factory = _factory(name)
    fixed = {"joints", "obs_size", *factory.keywords}
    return [f.name for f in dataclasses.fields(factory.func) if f.init and f.name not in fixed]


def _factory(name: str) -> functools.partial:
    if name not in CONTROLLERS:
        raise ValueError(f"unknown lowlevel controller {name!r}; valid names: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


def build_controller(name: str, joints: JointFacts, obs_size: int, **overrides) -> LowLevelController:
    """The controller `name` for these joints and an [obs_size] observation; overrides set its fields."""
    valid = controller_options(name)
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"lowlevel={name} has no option(s) {unknown}; valid options: {valid}")
    return _factory(name)(joints=joints, obs_size=obs_size, **overrides)


def make_controller(name: str, env: EvoEnv, **overrides) -> LowLevelController:
    """The controller `name` for `env` (its actuated joints, PD gains and observation size)."""
    joints = JointFacts.from_env_joints(env.joints)
    return build_controller(name, joints, int(env.observation_size), **overrides)

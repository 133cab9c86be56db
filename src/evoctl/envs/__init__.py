"""Environments: the 11 Brax tasks at 500 Hz on MJX, reacher1d and the two safety tasks (SPEC §2–3)."""

from evoctl.envs.core import (
    EPISODE_SIM_STEPS,
    SIM_DT,
    SUBSTEPS,
    ActuatedJoints,
    EnvOptions,
    EvoEnv,
    SafetyOptions,
    compute_pd_gains,
)
from evoctl.envs.registry import REGISTRY, env_names, make_env, make_options

__all__ = [
    "EPISODE_SIM_STEPS",
    "REGISTRY",
    "SIM_DT",
    "SUBSTEPS",
    "ActuatedJoints",
    "EnvOptions",
    "EvoEnv",
    "SafetyOptions",
    "compute_pd_gains",
    "env_names",
    "make_env",
    "make_options",
]

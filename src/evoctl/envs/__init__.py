"""Environments: the 11 Brax tasks at 500 Hz on MJX, reacher1d and the two safety tasks (SPEC §2–3)."""

import contextlib
import io
import warnings

# MJX prints "Failed to import warp" (twice, to stdout) when MuJoCo Warp is absent; evoctl runs MJX's JAX
# backend and never uses Warp. Brax warns that its own pipelines are unmaintained; evoctl uses MJX's.
with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401
warnings.filterwarnings("ignore", message="Brax System, piplines and environments are not actively")

from evoctl.envs.core import (  # noqa: E402
    EPISODE_SIM_STEPS,
    SIM_DT,
    SUBSTEPS,
    ActuatedJoints,
    EnvOptions,
    EvoEnv,
    SafetyOptions,
    compute_pd_gains,
)
from evoctl.envs.registry import REGISTRY, env_names, make_env, make_options  # noqa: E402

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

"""Environments: the 11 Brax tasks at 500 Hz on MJX, reacher1d and the two safety tasks (SPEC §2–3)."""

import contextlib
import io
import warnings

# MJX prints "Failed to import warp" (twice, to stdout) when MuJoCo Warp is absent; evoctl runs MJX's JAX
# backend and never uses Warp. Brax warns that its own pipelines are unmaintained; evoctl uses MJX's.
with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401
warnings.filterwarnings("ignore", message="Brax System, piplines and environments are not actively")

from evoctl.catalog import (  # noqa: E402
    EPISODE_SIM_STEPS,
    SIM_DT,
    SUBSTEPS,
    EnvOptions,
    SafetyOptions,
    env_names,
    make_options,
)
from evoctl.envs.core import ActuatedJoints, EvoEnv, compute_pd_gains  # noqa: E402
from evoctl.envs.registry import REGISTRY, make_env  # noqa: E402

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

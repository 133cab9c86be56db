"""The registry of the 14 environments: name -> how to build it and which options it takes."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import warnings
from collections.abc import Callable, Iterator

import jax
import mujoco
from brax.io import mjcf

from evoctl.catalog import EnvOptions, make_options
from evoctl.envs.brax_tasks import BRAX_TASKS, make_brax_task
from evoctl.envs.core import EvoEnv
from evoctl.envs.reacher1d import make_reacher1d, make_safety_reacher
from evoctl.envs.safety_halfcheetah import make_safety_halfcheetah


@dataclasses.dataclass(frozen=True)
class EnvEntry:
    """How to build a registered env; its options' class is `catalog.ENV_OPTIONS[name]`."""

    make: Callable[[str, EnvOptions], EvoEnv]
    description: str


REGISTRY: dict[str, EnvEntry] = {
    **{name: EnvEntry(make_brax_task, f"Brax {task.description}") for name, task in BRAX_TASKS.items()},
    "reacher1d": EnvEntry(make_reacher1d, "1-DoF arm reaching a random goal angle (no contacts)"),
    "safety_reacher": EnvEntry(make_safety_reacher, "reacher1d to pi/2 past a 25% obstacle"),
    "safety_halfcheetah": EnvEntry(make_safety_halfcheetah, "halfcheetah with a 25% hurdle"),
}


def make_env(name: str, **overrides) -> EvoEnv:
    """Builds env `name` (see `env_names()`) at 500 Hz with its options overridden by keyword."""
    options = make_options(name, **overrides)
    with _mjx_models_on_local_device(), _mujoco_warnings_logged():
        return REGISTRY[name].make(name, options)


log = logging.getLogger(__name__)
# Brax's half_cheetah.xml sets it; MuJoCo still applies it, and says so at every build of the model.
KNOWN_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


@contextlib.contextmanager
def _mujoco_warnings_logged() -> Iterator[None]:
    """MuJoCo's warnings while a model is built go to this module's logger instead of stderr and a
    MUJOCO_LOG.TXT in the working directory; those about Brax's own model files (KNOWN_MUJOCO_WARNINGS)
    are dropped, from the C library and from mjSpec's Python warnings: nothing a user can act on."""

    def handle(message: str) -> None:
        if not message.startswith(KNOWN_MUJOCO_WARNINGS):
            log.warning("MuJoCo: %s", message)

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(handle)
    try:
        with warnings.catch_warnings():  # mjSpec.compile raises them as Python warnings
            for known in KNOWN_MUJOCO_WARNINGS:
                warnings.filterwarnings("ignore", message=known)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


@contextlib.contextmanager
def _mjx_models_on_local_device() -> Iterator[None]:
    """In a job of several processes, builds the MJX models on this process's first device.

    brax's `mjcf.load_model` calls `mjx.put_model` without a device, and MJX then takes `jax.devices()[0]`,
    which belongs to process 0: every other process would hold a model it cannot read (its arrays have no
    data there) and close its jitted steps over it. Neither brax's env classes nor `load_model` take a
    device, so for the duration of the build the device is passed for them. One process: nothing changes.
    """
    if jax.process_count() == 1:
        yield
        return
    put_model = mjcf.mjx.put_model
    mjcf.mjx.put_model = functools.partial(put_model, device=jax.local_devices()[0])
    try:
        yield
    finally:
        mjcf.mjx.put_model = put_model

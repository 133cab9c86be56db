"""The 11 Brax tasks on MJX, re-timed to 500 Hz, without control cost (SPEC §3).

Where a task takes `ctrl_cost_weight` it is set to 0. Where Brax hard-codes the control cost (reacher, pusher,
humanoidstandup) the reward is rebuilt from the task's own reward terms in `state.metrics`, leaving out the
control term, so the result is exact rather than a subtraction.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from brax.envs import (
    ant,
    half_cheetah,
    hopper,
    humanoid,
    humanoidstandup,
    inverted_double_pendulum,
    inverted_pendulum,
    pusher,
    reacher,
    swimmer,
    walker2d,
)
from brax.envs.base import PipelineEnv, State

from evoctl.catalog import EnvOptions
from evoctl.envs.core import EvoEnv, RewardFn, retime


@dataclasses.dataclass(frozen=True)
class BraxTask:
    env_cls: Callable[..., PipelineEnv]
    kwargs: tuple[tuple[str, object], ...] = ()  # extra constructor arguments (removing the control cost)
    reward_fn: RewardFn | None = None  # rebuilds the reward where the control cost is hard-coded
    description: str = ""
    # The task's step maps the action onto the actuators' ctrl range (ranges other than ±1: the humanoids
    # ±0.4, inverted_pendulum ±3, pusher ±2); the PD gains then count torque per unit of that mapped action.
    rescales_action: bool = False


class MJXSwimmer(swimmer.Swimmer):
    """Brax 0.14 builds its swimmer for the generalized backend only; the model itself (viscous fluid via
    `opt.viscosity`, which MJX implements) runs on MJX, so rebuild the pipeline on it. Checked against
    MuJoCo's C engine in tests/test_envs.py."""

    def __init__(self, backend: str = "mjx", n_frames: int = 1, **kwargs):
        super().__init__(backend="generalized", n_frames=n_frames, **kwargs)
        PipelineEnv.__init__(self, sys=self.sys, backend=backend, n_frames=n_frames)


def _reacher_reward(state: State):
    return state.metrics["reward_dist"]


def _pusher_reward(state: State):
    # Brax: reward_dist + 0.1 * reward_ctrl + 0.5 * reward_near
    return state.metrics["reward_dist"] + 0.5 * state.metrics["reward_near"]


def _humanoidstandup_reward(state: State):
    # Brax: uph_cost + 1 - quad_ctrl_cost
    return state.metrics["reward_linup"] + 1.0


NO_CTRL_COST = (("ctrl_cost_weight", 0.0),)

BRAX_TASKS: dict[str, BraxTask] = {
    "ant": BraxTask(ant.Ant, NO_CTRL_COST, description="quadruped locomotion"),
    "halfcheetah": BraxTask(half_cheetah.Halfcheetah, NO_CTRL_COST, description="planar running"),
    "hopper": BraxTask(hopper.Hopper, NO_CTRL_COST, description="planar hopping"),
    "humanoid": BraxTask(
        humanoid.Humanoid, NO_CTRL_COST, description="humanoid running", rescales_action=True
    ),
    "humanoidstandup": BraxTask(
        humanoidstandup.HumanoidStandup,
        reward_fn=_humanoidstandup_reward,
        description="humanoid getting up",
        rescales_action=True,
    ),
    "inverted_pendulum": BraxTask(
        inverted_pendulum.InvertedPendulum, description="cart-pole balance", rescales_action=True
    ),
    "inverted_double_pendulum": BraxTask(
        inverted_double_pendulum.InvertedDoublePendulum, description="double cart-pole balance"
    ),
    "pusher": BraxTask(
        pusher.Pusher, reward_fn=_pusher_reward, description="7-DoF arm pushing a puck", rescales_action=True
    ),
    "reacher": BraxTask(reacher.Reacher, reward_fn=_reacher_reward, description="2-DoF arm reaching"),
    "swimmer": BraxTask(MJXSwimmer, NO_CTRL_COST, description="3-link swimmer"),
    "walker2d": BraxTask(walker2d.Walker2d, NO_CTRL_COST, description="planar walking"),
}


def make_brax_task(name: str, options: EnvOptions) -> EvoEnv:
    task = BRAX_TASKS[name]
    env = task.env_cls(backend="mjx", n_frames=1, **dict(task.kwargs))
    return EvoEnv(retime(env), name, options, task.reward_fn, task.rescales_action)

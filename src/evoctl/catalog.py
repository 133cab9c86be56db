"""What a config may choose, importable without JAX: the 14 envs with their options, the low-level
controllers' names, and the 500 Hz timing (SPEC §2–4). `evoctl.config` checks a command line against it
before JAX loads, so a bad value is refused in about a second; `evoctl.envs.REGISTRY` and
`evoctl.controllers.CONTROLLERS` build what it names (tests check that they name the same).
"""

from __future__ import annotations

import dataclasses

SIM_DT = 0.002  # seconds: 500 Hz, one physics step per low-level step (paper)
SUBSTEPS = 16  # simulator steps per high-level step: 31.25 Hz (paper)
EPISODE_SIM_STEPS = 1000  # 2 s episodes (paper)

# The Brax tasks of `evoctl.envs.brax_tasks.BRAX_TASKS`, then evoctl's own envs, with their options' class.
BRAX_TASK_NAMES = (
    "ant",
    "halfcheetah",
    "hopper",
    "humanoid",
    "humanoidstandup",
    "inverted_pendulum",
    "inverted_double_pendulum",
    "pusher",
    "reacher",
    "swimmer",
    "walker2d",
)


def _check_positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"env.{name} must be > 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class EnvOptions:
    """Options every env takes; `make_env(name, **overrides)` and `conf/env/*.yaml` set them.

    kp: PD proportional gain in normalized torque units per radian (paper: 1.0).
    dampratio: zeta of the critical-damping rule for Kd (paper: 1.0, MuJoCo's `dampratio`).
    """

    episode_sim_steps: int = EPISODE_SIM_STEPS
    kp: float = 1.0
    dampratio: float = 1.0

    def __post_init__(self):
        if not isinstance(self.episode_sim_steps, int) or self.episode_sim_steps <= 0:
            raise ValueError(f"env.episode_sim_steps must be a positive int, got {self.episode_sim_steps!r}")
        _check_positive("kp", self.kp)
        _check_positive("dampratio", self.dampratio)


@dataclasses.dataclass(frozen=True)
class SafetyOptions(EnvOptions):
    """Options of the safety envs [ours]: an obstacle in `obstacle_prob` of the episodes (drawn per episode);
    a simulator step whose obstacle contact force exceeds `force_threshold` (N) costs `violation_penalty`
    reward and counts as one violation."""

    obstacle_prob: float = 0.25
    force_threshold: float = 1.0
    violation_penalty: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.obstacle_prob <= 1.0:
            raise ValueError(f"env.obstacle_prob must be in [0, 1], got {self.obstacle_prob!r}")
        if not self.force_threshold >= 0.0:
            raise ValueError(f"env.force_threshold must be >= 0 (newtons), got {self.force_threshold!r}")
        if not self.violation_penalty >= 0.0:
            raise ValueError(f"env.violation_penalty must be >= 0, got {self.violation_penalty!r}")


ENV_OPTIONS: dict[str, type[EnvOptions]] = {
    **dict.fromkeys(BRAX_TASK_NAMES, EnvOptions),
    "reacher1d": EnvOptions,
    "safety_reacher": SafetyOptions,
    "safety_halfcheetah": SafetyOptions,
}

# `lowlevel=`: the ten controllers of SPEC §4, in `evoctl.controllers.CONTROLLERS`' order.
LOWLEVEL_NAMES = (
    "pd",
    "pd_delta",
    "pd_velocity",
    "pd_kp",
    "torque",
    "torque_500hz",
    "mlp",
    "mlp_joint",
    "mlp_error",
    "mlp_target",
)
# Those PGPE trains (the controllers' `trainable`, which tests check this matches): the rest have no
# population to split over the devices.
TRAINABLE_LOWLEVELS = ("mlp", "mlp_joint", "mlp_error", "mlp_target")


# What `lowlevel.<option>=` may set for each controller: its class's fields but those the timing fixes
# (`substeps`, `sim_dt`); None, the default of each, is the controller's own (tests check the two match).
_MLP_OPTIONS = ("hidden_sizes", "out_init_scale")
LOWLEVEL_OPTIONS: dict[str, tuple[str, ...]] = {
    "pd": (),
    "pd_delta": ("max_delta",),
    "pd_velocity": ("max_velocity",),
    "pd_kp": ("kp_scale_min", "kp_scale_max"),
    "torque": (),
    "torque_500hz": (),
    **dict.fromkeys(TRAINABLE_LOWLEVELS, _MLP_OPTIONS),
}


def check_lowlevel_options(name: str, options: dict) -> None:
    """Raises ValueError for an option `name`'s controller does not take, or a value out of its range."""
    own = LOWLEVEL_OPTIONS[name]
    for key in options:
        if key not in own:
            theirs = [n for n, keys in LOWLEVEL_OPTIONS.items() if key in keys]
            what = f"its options: {', '.join(own)}" if own else "it has none"
            raise ValueError(
                f"lowlevel.{key}: lowlevel={name} has no such option ({what}); {key} is an option of "
                f"{', '.join(theirs)}"
            )
    sizes = options.get("hidden_sizes")
    if sizes is not None and (
        not sizes or any(isinstance(s, bool) or not isinstance(s, int) or s <= 0 for s in sizes)
    ):
        raise ValueError(f"lowlevel.hidden_sizes={list(sizes)!r}: must be one or more positive ints")
    limits = {
        "out_init_scale": (lambda v: v >= 0, ">= 0"),
        "max_delta": (lambda v: v > 0, "> 0"),
        "max_velocity": (lambda v: v > 0, "> 0"),
        "kp_scale_min": (lambda v: 0 < v < 1, "in (0, 1): the stiffness scale at action -1 (1 at action 0)"),
        "kp_scale_max": (lambda v: v > 1, "> 1: the stiffness scale at action +1 (1 at action 0)"),
    }
    for key, (ok, allowed) in limits.items():
        value = options.get(key)
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if value is not None and not (number and ok(value)):
            raise ValueError(f"lowlevel.{key}={value!r}: must be a number {allowed}")


def env_names() -> list[str]:
    return sorted(ENV_OPTIONS)


# Each env's observation size at its default options, for `evoctl envs`: the env's own `observation_size`
# traces its reset (1-2 s each on a CPU, most of the table's time). tests/test_envs.py checks each entry
# against the observations of a rollout.
OBSERVATION_SIZES = {
    "ant": 27,
    "halfcheetah": 17,
    "hopper": 11,
    "humanoid": 244,
    "humanoidstandup": 244,
    "inverted_double_pendulum": 8,
    "inverted_pendulum": 4,
    "pusher": 23,
    "reacher": 11,
    "reacher1d": 7,
    "safety_halfcheetah": 18,
    "safety_reacher": 8,
    "swimmer": 8,
    "walker2d": 17,
}


def make_options(name: str, **overrides) -> EnvOptions:
    """Validated options of env `name`; raises ValueError naming the unknown key or bad value."""
    if name not in ENV_OPTIONS:
        raise ValueError(f"unknown env {name!r}; registered envs: {', '.join(env_names())}")
    options_cls = ENV_OPTIONS[name]
    allowed = [f.name for f in dataclasses.fields(options_cls)]
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ValueError(
            f"env {name!r} has no option {', '.join(unknown)}; its options are: {', '.join(allowed)}"
        )
    return options_cls(**overrides)

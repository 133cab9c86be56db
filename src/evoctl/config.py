"""Typed configuration: the frozen dataclasses below `cli.py`, and their Hydra schemas.

Hydra composes `conf/` YAML against mutable mirrors of these dataclasses (registered in the ConfigStore), so a
wrong key or type fails at composition with the field's name; `to_train_config` then builds the frozen,
hashable dataclasses whose `__post_init__` checks ranges and divisibility. No `DictConfig` goes further.
Derived quantities are properties, never written back.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import typing
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from evoctl.algos.configs import PGPEConfig, PPOConfig
from evoctl.catalog import LOWLEVEL_NAMES, SUBSTEPS, TRAINABLE_LOWLEVELS, check_lowlevel_options, make_options

ANNEAL_SCHEDULES = ("linear", "cosine", "step", "none", "fixed")
# Each AnnealConfig option and the schedules that read it (the others ignore it)
ANNEAL_OPTION_READERS = {"value": ("fixed",), "steps": ("step",), "end": ("linear", "cosine", "step")}
SEED_LIMIT = 2**32  # jax.random.PRNGKey keeps a seed's low 32 bits (without x64): seed and seed + 2**32 alias
AUTO_RESUME = "auto"  # resume=auto: continue the job's own directory's run, if it holds one


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """`name` and the env's options; None means the env's own default (see `evoctl envs`)."""

    name: str = "reacher1d"
    episode_sim_steps: int = 1000
    kp: float = 1.0
    dampratio: float = 1.0
    obstacle_prob: float | None = None
    force_threshold: float | None = None
    violation_penalty: float | None = None

    def __post_init__(self):
        make_options(self.name, **self.overrides)  # unknown env, option or range: a clear ValueError

    @property
    def overrides(self) -> dict[str, Any]:
        return _options_set(self)


def _options_set(group: Any) -> dict[str, Any]:
    """A config group's fields but `name` that are set (not None): what the thing it names is built with."""
    fields = dataclasses.asdict(group)
    fields.pop("name")
    return {k: v for k, v in fields.items() if v is not None}


@dataclasses.dataclass(frozen=True)
class LowLevelConfig:
    """The low-level controller (SPEC §4): `name` from `evoctl.controllers.CONTROLLERS`, and the options its
    class takes (`catalog.LOWLEVEL_OPTIONS`); None is the controller's own default [ours]:
    hidden_sizes, out_init_scale: the MLP's hidden layers ([64, 64]) and its output layer's orthogonal
        init scale (0.01: the MLP starts near zero torque), for mlp, mlp_joint, mlp_error, mlp_target;
    max_delta: pd_delta's largest target step, rad (or m) per joint (a quarter of each joint's range span);
    max_velocity: pd_velocity's largest target velocity, per joint per s (one range span a second);
    kp_scale_min, kp_scale_max: pd_kp's stiffness scale at action -1 and +1 (0.1 and 2; 1 at action 0).
    """

    name: str = "mlp"
    hidden_sizes: tuple[int, ...] | None = None
    out_init_scale: float | None = None
    max_delta: float | None = None
    max_velocity: float | None = None
    kp_scale_min: float | None = None
    kp_scale_max: float | None = None

    def __post_init__(self):
        if self.name not in LOWLEVEL_NAMES:
            raise ValueError(f"unknown lowlevel {self.name!r}; valid: {', '.join(sorted(LOWLEVEL_NAMES))}")
        if self.hidden_sizes is not None:
            object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        check_lowlevel_options(self.name, self.overrides)

    @property
    def overrides(self) -> dict[str, Any]:
        """The options set (not None), as the controller's class takes them."""
        return _options_set(self)


@dataclasses.dataclass(frozen=True)
class AnnealConfig:
    """alpha (the PD share of the low-level torque) over training progress p in [0, 1] (SPEC §5).

    linear: 1 - p; cosine: (1 + cos(pi p)) / 2; step: 1 - floor(p * steps) / steps; none: 0 throughout
    (the "no PD pre-training" ablation); fixed: `value` throughout. `end`: the progress at which linear,
    cosine and step reach alpha 0, p read as min(p / end, 1) (1: at the end of training, SPEC §5; with
    1 - 1/K, (K - 1)/K, the last section's PPO phase trains the high level against the MLP alone, which
    SPEC's schedule never does).
    """

    schedule: str = "linear"
    value: float = 0.5
    steps: int = 4
    end: float = 1.0

    def __post_init__(self):
        if self.schedule not in ANNEAL_SCHEDULES:
            raise ValueError(f"anneal.schedule={self.schedule!r}; valid: {', '.join(ANNEAL_SCHEDULES)}")
        if not 0.0 <= self.value <= 1.0:
            raise ValueError(f"anneal.value must be in [0, 1], got {self.value!r}")
        if self.steps <= 0:
            raise ValueError(f"anneal.steps must be a positive int, got {self.steps!r}")
        if not 0.0 < self.end <= 1.0:
            raise ValueError(f"anneal.end must be in (0, 1], got {self.end!r}")

    def alpha(self, progress: float) -> float:
        p = min(max(progress / self.end, 0.0), 1.0)
        match self.schedule:
            case "linear":
                return 1.0 - p
            case "cosine":
                return 0.5 * (1.0 + math.cos(math.pi * p))
            case "step":  # the nudge: (15 / 22) * 22 is 14.999…, whose floor would miss its plateau
                return 1.0 - math.floor(p * self.steps + 1e-9) / self.steps
            case "none":
                return 0.0
            case _:
                return self.value


@dataclasses.dataclass(frozen=True)
class BudgetConfig:
    """How long to train: `hl_steps` high-level (31.25 Hz) steps split into `sections` (K, SPEC §5).

    `ppo_chunks` splits each section's PPO updates, and `pgpe_chunks` its PGPE generations, into jitted
    chunks between progress reports (the same updates and generations, bit for bit, in any split).
    `eval_episodes` episodes are run at the end to report the final return.
    """

    name: str = "paper"
    hl_steps: int = 1_000_000
    sections: int = 8
    ppo_chunks: int = 4
    pgpe_chunks: int = 1
    eval_episodes: int = 128

    def __post_init__(self):
        for name in ("hl_steps", "sections", "ppo_chunks", "pgpe_chunks", "eval_episodes"):
            if getattr(self, name) <= 0:
                raise ValueError(f"budget.{name} must be a positive int, got {getattr(self, name)!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    lowlevel: LowLevelConfig = dataclasses.field(default_factory=LowLevelConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    pgpe: PGPEConfig = dataclasses.field(default_factory=PGPEConfig)
    anneal: AnnealConfig = dataclasses.field(default_factory=AnnealConfig)
    budget: BudgetConfig = dataclasses.field(default_factory=BudgetConfig)
    seed: int = 0
    resume: str | None = None
    devices: int | None = None

    def __post_init__(self):
        # The count against this machine's devices is checked when the mesh is built (`sharding.make_mesh`):
        # a saved config must still load on a machine with fewer devices.
        check_seed(self.seed)
        _check_finite(self)
        check_devices(self.devices)
        # resume=<run_dir> trains the saved config: train.py checks its batches, not these
        if self.devices is not None and self.resume in (None, AUTO_RESUME):
            check_divisible(self.devices, batch_sizes(self))

    def ppo_updates_per_section(self, substeps: int = SUBSTEPS) -> int:
        """PPO iterations per section. A PPO step is `substeps` simulator steps, so torque_500hz (substeps 1)
        gets the same simulator-step budget: 16x the PPO steps [ours]. Rounded to the nearest whole update
        (the paper's 1M / 8 / 10240 = 12.2 gives 12), at least one."""
        ppo_steps = self.budget.hl_steps * (SUBSTEPS / substeps) / self.budget.sections
        return max(1, round(ppo_steps / self.ppo.batch_size))


def check_devices(devices: int | None) -> None:
    """Raises ValueError unless `devices` is a positive int or None."""
    if devices is not None and (isinstance(devices, bool) or not isinstance(devices, int) or devices <= 0):
        raise ValueError(f"devices must be a positive int or null (all local devices), got {devices!r}")


def check_divisible(count: int, sizes: dict[str, int]) -> None:
    """Raises ValueError naming every config field in `sizes` ({"ppo.num_envs": 1024, ...}) that `count`
    devices do not divide."""
    bad = [f"{name}={size}" for name, size in sizes.items() if size % count]
    if bad:
        raise ValueError(
            f"{' and '.join(bad)} must be divisible by the device count {count} (devices=, or every local "
            "device when unset), which splits them into equal shards"
        )


def batch_sizes(cfg: TrainConfig) -> dict[str, int]:
    """The config fields whose axes the mesh splits: the PPO env batch, and the PGPE population where the
    low level trains (a baseline has none, whatever `pgpe.pop_size` says)."""
    sizes = {"ppo.num_envs": cfg.ppo.num_envs}
    if cfg.lowlevel.name in TRAINABLE_LOWLEVELS:
        sizes["pgpe.pop_size"] = cfg.pgpe.pop_size
    return sizes


def check_seed(seed: Any, key: str = "seed") -> None:
    """A training or evaluation seed: an int in [0, 2**32), which jax.random.PRNGKey takes whole."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"{key}={seed!r}: must be an integer in [0, 2**32)")


def _check_finite(config: Any, prefix: str = "") -> None:
    """Every float of the config (and of its groups) finite: the range checks let `inf` through
    (`ppo.learning_rate=inf` is > 0), and it turns training into NaNs without an error."""
    for field in dataclasses.fields(config):
        value, key = getattr(config, field.name), f"{prefix}{field.name}"
        if dataclasses.is_dataclass(value):
            _check_finite(value, f"{key}.")
        elif isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{key}={value!r}: must be a finite number")


def _mirror(cls: type, name: str | None = None) -> type:
    """A mutable copy of a frozen config dataclass, for OmegaConf (which makes frozen ones read-only)."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            mirror = _MIRRORS[typ]
            fields.append((f.name, mirror, dataclasses.field(default_factory=mirror)))
        else:
            fields.append((f.name, typ, dataclasses.field(default=f.default)))
    return dataclasses.make_dataclass(name or f"{cls.__name__}Schema", fields)


_MIRRORS: dict[type, type] = {}
for _cls in (EnvConfig, LowLevelConfig, PPOConfig, PGPEConfig, AnnealConfig, BudgetConfig):
    _MIRRORS[_cls] = _mirror(_cls)
TrainSchema = _mirror(TrainConfig, "TrainSchema")


def sweep_subdir_suffix(override_dirname: str) -> str:
    """`${evoctl_overrides:${hydra.job.override_dirname}}` in conf/config.yaml's sweep subdir: the job's
    overrides but env, lowlevel and seed (already in the name; Hydra's exclude_keys) as "+key=value+...", or
    nothing. Without it, the jobs of a sweep over anything else (`-m pgpe.generations=1,2`, `anneal=...`)
    shared one directory. "+" (Hydra's item_sep there) keeps "," out of the name, which `evoctl eval runs=`
    splits on; "/", ",", "[" and "]" inside a value become "_"; a long suffix is cut, with a digest."""
    for char in "/,[]":  # a path or a list: no nested directory, no "," (runs=) or glob brackets (eval)
        override_dirname = override_dirname.replace(char, "_")
    suffix = "".join(f"+{item}" for item in override_dirname.split("+") if item)
    if len(suffix) > 180:  # a file name has at most 255 bytes: the start, then a digest of the whole
        suffix = f"{suffix[:160]}+{hashlib.sha1(suffix.encode()).hexdigest()[:12]}"
    return suffix


# At import, not in register_schemas: a submitit job resolves its directory in a worker process, which
# imports this module (the schemas' class) when it unpickles Hydra's state but runs no evoctl code before.
OmegaConf.register_new_resolver("evoctl_overrides", sweep_subdir_suffix, replace=True)


def register_schemas() -> None:
    ConfigStore.instance().store(name="train_schema", node=TrainSchema)


def top_level_keys() -> list[str]:
    """The config's top-level keys (TrainConfig's fields: the groups, then seed, resume, devices)."""
    return [f.name for f in dataclasses.fields(TrainConfig)]


def group_keys() -> dict[str, list[str]]:
    """The keys of each group of keys in the config (`ppo`: PPOConfig's fields...), for messages."""
    hints = typing.get_type_hints(TrainConfig)
    return {
        f.name: [field.name for field in dataclasses.fields(hints[f.name])]
        for f in dataclasses.fields(TrainConfig)
        if dataclasses.is_dataclass(hints[f.name])
    }


def check_new_run(cfg: TrainConfig) -> None:
    """Raises ValueError for what a new run is refused that a saved one is not (it resumes and evaluates as
    it ran): values found to break training after runs had been saved with them. No JAX: the command line's
    checks run it before JAX loads, for each job of a sweep."""
    if cfg.pgpe.stdev_max_change >= 1:  # a stdev may shrink by this fraction a generation
        raise ValueError(
            f"pgpe.stdev_max_change={cfg.pgpe.stdev_max_change!r}: must be < 1 for a new run (at 1 a stdev "
            "can reach 0 in one generation, and PGPE stop searching)"
        )
    # an anneal option the schedule does not read, set away from its default: the run would ignore it
    for option, schedules in ANNEAL_OPTION_READERS.items():
        value, default = getattr(cfg.anneal, option), getattr(AnnealConfig, option)
        if cfg.anneal.schedule not in schedules and value != default:
            raise ValueError(
                f"anneal.{option}={value!r} is read by anneal={'/'.join(schedules)} alone, and "
                f"anneal={cfg.anneal.schedule} would ignore it: add anneal={schedules[0]}, or drop "
                f"anneal.{option}"
            )


def to_train_config(cfg: DictConfig | dict) -> TrainConfig:
    """DictConfig (or a plain dict, e.g. a checkpoint's) -> validated frozen TrainConfig."""
    typed = isinstance(cfg, DictConfig)  # Hydra's composition typed it by the schema
    data = OmegaConf.to_container(cfg, resolve=True) if typed else dict(cfg)
    data = {k: v for k, v in data.items() if k != "hydra"}
    unknown = set(data) - set(top_level_keys())
    if unknown:
        raise ValueError(f"unknown config keys {sorted(unknown)}; valid: {', '.join(top_level_keys())}")
    hints = typing.get_type_hints(TrainConfig)
    for name, value in data.items():
        cls = hints[name]
        if not dataclasses.is_dataclass(cls):
            continue
        if not isinstance(value, dict):
            raise ValueError(f"{name} must be a group of keys, got {value!r}")
        known = {field.name for field in dataclasses.fields(cls)}
        unknown_keys = sorted(set(value) - known)
        if unknown_keys:
            raise ValueError(
                f"unknown config key(s) {', '.join(f'{name}.{k}' for k in unknown_keys)}; "
                f"{name} has: {', '.join(sorted(known))}"
            )
    if not typed:
        data = _typed_by_schema(data)
    kwargs = {}
    for name, value in data.items():
        cls = hints[name]
        kwargs[name] = cls(**value) if dataclasses.is_dataclass(cls) else value
    return TrainConfig(**kwargs)


def _typed_by_schema(data: dict) -> dict:
    """A plain dict (a saved config.yaml, a checkpoint's meta) typed as the command line's values are: a
    hand-edited `normalize_obs: 'false'` is False (a str would be truthy), `num_envs: true` refused. Only the
    keys `data` has: the rest keep the dataclasses' defaults."""
    from omegaconf.errors import OmegaConfBaseException

    missing = [key for key, value in flat_keys(data).items() if value == "???"]
    if missing:  # the merge would keep the schema's default in their place
        raise ValueError(f"{', '.join(missing)}: a missing value (???)")
    try:
        merged = OmegaConf.merge(OmegaConf.structured(TrainSchema), data)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        raise ValueError(f"{key + ': ' if key else ''}{str(err).splitlines()[0]}") from None
    typed = OmegaConf.to_container(merged)
    return {
        name: {k: typed[name][k] for k in value} if isinstance(value, dict) else typed[name]
        for name, value in data.items()
    }


# Keys added to the config after runs had been saved, with the value that reproduces those runs: a saved
# config without the key ran without the feature.
ADDED_KEYS: dict[tuple[str, ...], Any] = {
    ("ppo", "normalize_reward"): False,
    ("ppo", "start_pool"): False,
    ("budget", "pgpe_chunks"): 1,  # a run saved before it had its PGPE phase in one piece
    ("ppo", "lean_carry"): False,  # its PPO rollouts carried the full state (before 2026-12-24)
    ("anneal", "end"): 1.0,  # its schedule ended with training (before 2026-12-24, session 31)
}


def _holder(data: dict, path: tuple[str, ...]) -> dict | None:
    """The dict of `data` that holds the key `path[-1]`, if the groups on the way there exist."""
    node = data
    for key in path[:-1]:
        node = node.get(key) if isinstance(node, dict) else None
    return node if isinstance(node, dict) else None


def upgrade_saved_config(data: dict) -> dict:
    """A run's saved config (config.yaml, a checkpoint's meta) with the keys added since it was written set
    to the values it ran with, so that resuming or evaluating an older run does what it did."""
    data = copy.deepcopy(dict(data))
    for path, value in ADDED_KEYS.items():
        holder = _holder(data, path)
        if holder is not None:
            holder.setdefault(path[-1], value)
    return data


def keys_added_since(data: dict) -> set[str]:
    """The ADDED_KEYS (dotted) that the saved config `data` lacks: set by `upgrade_saved_config` to what the
    run ran with, not chosen by whoever resumes it."""
    return {".".join(path) for path in ADDED_KEYS if path[-1] not in (_holder(data, path) or {})}


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain, JSON/YAML-ready dict of a TrainConfig (tuples as lists)."""
    return OmegaConf.to_container(OmegaConf.create(dataclasses.asdict(cfg)))


def flat_keys(tree: dict, prefix: str = "") -> dict[str, Any]:
    """A nested dict (`to_dict`'s) as {dotted key: leaf value}; sorted keys sort as the nesting does."""
    items: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            items.update(flat_keys(value, f"{prefix}{key}."))
        else:
            items[f"{prefix}{key}"] = value
    return items

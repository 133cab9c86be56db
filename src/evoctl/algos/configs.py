"""The algorithms' hyper-parameters, PPOConfig and PGPEConfig, importable without JAX: the command line's
config is built and checked from them (`evoctl.config`) before JAX loads, so a bad value is refused at
once."""

from __future__ import annotations

import dataclasses

# The centre optimizers of `pgpe.CENTER_OPTIMIZERS`, by name (tests/test_pgpe.py checks they are the same).
CENTER_OPTIMIZER_NAMES = ("adam", "clipup", "sgd")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; defaults are the paper's (SPEC §5), which it calls PureJaxRL's: those of
    PureJaxRL's Brax example but for 1024 envs and 8 minibatches (PureJaxRL's: 2048 and 32).

    normalize_obs and normalize_reward are PureJaxRL's NORMALIZE_ENV (up to when statistics update):
    observations standardized by their running statistics, rewards divided by the running standard
    deviation of each env's discounted return.
    The latter keeps value targets near unit scale, which the value clipping (clip_eps in the value's own
    units) assumes: without it a critic for returns in the hundreds moves at most clip_eps per update.
    """

    learning_rate: float = 3e-4
    num_envs: int = 1024
    num_steps: int = 10
    update_epochs: int = 4
    num_minibatches: int = 8
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    anneal_lr: bool = False
    hidden_sizes: tuple[int, ...] = (256, 256)
    normalize_obs: bool = True
    normalize_reward: bool = True
    # The PPO env batch's auto-resets draw from a pool of fresh starts (VecBiLevelEnv.start_pool).
    start_pool: bool = True
    # Simulator steps per iteration of the bi-level step's substep scan in the PPO phase's rollouts
    # (BiLevelEnv.unroll): fewer, larger kernel launches for more compile time; the numbers change in their
    # last bits only. The PGPE phase and evaluation keep 1 (unrolled, PGPE's 8192-env step was slower).
    substep_unroll: int = 1
    # The PPO phase's rollouts carry through the substep scan only the MJX leaves a simulator step reads
    # (BiLevelEnv.lean_carry): the same steps to float rounding (another fusion). Measured on an H200, ant,
    # 1024 envs: PPO phase +16% (2.149 -> 2.498 M simulator steps/s), its compile 17.3 -> 13.6 s. The PGPE
    # phase keeps the full carry (lean, its 8192-env step was 7% slower).
    lean_carry: bool = True

    def __post_init__(self):
        # YAML and OmegaConf hand sequences over as lists; a list field would make the config unhashable
        # and so unusable as a static jit argument.
        if isinstance(self.hidden_sizes, list):
            object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        for name in ("num_envs", "num_steps", "update_epochs", "num_minibatches", "substep_unroll"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"ppo.{name} must be a positive integer, got {value!r}")
        for name in ("learning_rate", "clip_eps", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ppo.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("ent_coef", "vf_coef"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ppo.{name} must be non-negative, got {getattr(self, name)!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"ppo.gamma must be in (0, 1], got {self.gamma!r}")
        if not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"ppo.gae_lambda must be in [0, 1], got {self.gae_lambda!r}")
        if not self.hidden_sizes or not all(isinstance(h, int) and h > 0 for h in self.hidden_sizes):
            raise ValueError(f"ppo.hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"ppo.num_envs * ppo.num_steps = {self.batch_size} is not divisible by "
                f"ppo.num_minibatches = {self.num_minibatches}"
            )

    @property
    def batch_size(self) -> int:
        """Transitions per update: num_envs * num_steps."""
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches


@dataclasses.dataclass(frozen=True)
class PGPEConfig:
    """PGPE hyper-parameters; defaults of the extra fields are evojax's `PGPE.__init__` defaults.

    `rollouts` (episodes averaged per candidate) and `generations` (generations per PGPE phase) are read by
    the fitness function and the training loop, not by `ask`/`tell`.
    """

    pop_size: int = 512
    rollouts: int = 16
    center_lr: float = 0.05
    stdev_lr: float = 0.1
    init_stdev: float = 0.1
    generations: int = 8
    optimizer: str = "adam"
    stdev_max_change: float = 0.2
    solution_ranking: bool = True
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    adam_epsilon: float = 1e-8
    clipup_momentum: float = 0.9
    clipup_max_speed: float = 0.15
    clipup_fix_gradient_size: bool = True
    center_lr_decay_coef: float = 1.0
    center_lr_decay_steps: int = 1000

    def __post_init__(self):
        if self.pop_size <= 0 or self.pop_size % 2 != 0:
            raise ValueError(
                f"pgpe.pop_size={self.pop_size!r}: must be a positive even integer "
                "(symmetric sampling evaluates each noise direction as a +/- pair)"
            )
        for name in ("rollouts", "generations", "center_lr_decay_steps"):
            value = getattr(self, name)
            if value <= 0:
                raise ValueError(f"pgpe.{name}={value!r}: must be a positive integer")
        for name in ("adam_beta1", "adam_beta2", "clipup_momentum"):  # a moving average's weight
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ValueError(f"pgpe.{name}={value!r}: must be in [0, 1)")
        for name in (
            "center_lr",
            "stdev_lr",
            "init_stdev",
            "stdev_max_change",  # < 1 too, for a new run: `config.check_new_run`
            "adam_epsilon",
            "clipup_max_speed",
            "center_lr_decay_coef",  # the rate is center_lr * coef**k: a negative one flips its sign
        ):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"pgpe.{name}={value!r}: must be > 0")
        if self.optimizer not in CENTER_OPTIMIZER_NAMES:
            raise ValueError(
                f"pgpe.optimizer={self.optimizer!r}: must be one of {sorted(CENTER_OPTIMIZER_NAMES)}"
            )

    @property
    def num_directions(self) -> int:
        """Noise directions per generation; each is evaluated at centre + noise and centre - noise."""
        return self.pop_size // 2

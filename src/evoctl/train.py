"""The host loop of `evoctl train` (Algorithm 2, SPEC §5).

Each of the K sections: PPO for 1/K of the budget with the low level fixed (at alpha(k/K)), then, for the
EvoControl controllers, PGPE generations with the high level frozen at its mean action (optimizing the MLP at
alpha((k+1)/K), the mixture it runs in next), then the alpha update; a checkpoint after every section. Each
phase is a jitted scan, or a few in chunks (budget.ppo_chunks, budget.pgpe_chunks); the host only logs,
checkpoints and evaluates between them. Baselines (pd*, torque*) run the same sections without the PGPE
phase.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import dataclasses
import fcntl
import functools
import importlib.metadata
import io
import json
import logging
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from omegaconf import OmegaConf

from evoctl import checkpoint, sharding
from evoctl.algos import pgpe
from evoctl.algos.ppo import PPO, PPOState
from evoctl.config import (
    AUTO_RESUME,
    TrainConfig,
    check_new_run,
    flat_keys,
    keys_added_since,
    to_dict,
    to_train_config,
    upgrade_saved_config,
)
from evoctl.controllers import make_controller
from evoctl.envs import SUBSTEPS, make_env
from evoctl.envs.bilevel import BiLevelEnv, VecBiLevelEnv, rollout_returns
from evoctl.plots import plot_learning_curves
from evoctl.progress import ProgressReporter

log = logging.getLogger("evoctl.train")

METRIC_COLUMNS = (
    "phase",
    "section",
    "iteration",
    "ppo_steps",
    "sim_steps",
    "alpha",
    "train/return",
    "train/episodes",
    "train/reward",
    "train/ppo/policy_loss",
    "train/ppo/value_loss",
    "train/ppo/entropy",
    "train/ppo/approx_kl",
    "train/ppo/clip_frac",
    "train/ppo/reward_scale",
    "train/nan_resets",
    "train/pgpe/mean_fitness",
    "train/pgpe/max_fitness",
    "train/pgpe/center_norm",
    "train/pgpe/mean_stdev",
    "steps_per_s",
    "wall_s",
    "includes_compile",  # 1 where the row's steps_per_s includes the phase's compilation in this process
)
VERSIONED_PACKAGES = (
    "evoctl",
    "jax",
    "jaxlib",
    "brax",
    "mujoco",
    "mujoco-mjx",
    "flax",
    "optax",
    "orbax-checkpoint",
    "evojax",
    "hydra-core",
    "omegaconf",
    "numpy",
)


def split_into_chunks(n: int, chunks: int) -> list[int]:
    """n steps (PPO updates, PGPE generations) split into at most `chunks` jitted chunks between progress
    reports. Equal chunks where a count of at least half of `chunks` divides n: a chunk's length is static,
    so unequal chunks compile the phase twice (torque_500hz's 195 PPO updates give 3 x 65, not 49 + 48)."""
    most = min(chunks, n)
    for count in range(most, max(1, (most + 1) // 2) - 1, -1):
        if n % count == 0:
            return [n // count] * count
    return [n // most + (1 if i < n % most else 0) for i in range(most)]


@struct.dataclass
class TrainState:
    """Everything a checkpoint holds besides the JSON meta. pgpe is {} for the baselines."""

    ppo: PPOState
    pgpe: Any


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The static structure of a run: env, controller, PPO; built from the config, never mutated.

    bilevel_options: BiLevelEnv fields set beside the config, for an A/B of the bi-level step
    (`scripts/bench.py --lean-carry`, `--substep-unroll`). A field, not a later assignment: the jitted phases
    take the Trainer as a static argument, compared by its fields, so a Trainer that differs from another only
    here must not be equal to it (it would be handed the other's compiled program)."""

    cfg: TrainConfig
    bilevel_options: tuple[tuple[str, Any], ...] = ()

    @functools.cached_property
    def bilevel(self) -> BiLevelEnv:
        env = make_env(self.cfg.env.name, **self.cfg.env.overrides)
        controller = make_controller(self.cfg.lowlevel.name, env, **self.cfg.lowlevel.overrides)
        return BiLevelEnv(env, controller, **dict(self.bilevel_options))

    @functools.cached_property
    def vec_env(self) -> VecBiLevelEnv:
        lean = self.cfg.ppo.lean_carry or self.bilevel.lean_carry  # bilevel_options may ask it of both
        bilevel = dataclasses.replace(self.bilevel, unroll=self.cfg.ppo.substep_unroll, lean_carry=lean)
        return VecBiLevelEnv(bilevel, self.cfg.ppo.num_envs, start_pool=self.cfg.ppo.start_pool)

    @functools.cached_property
    def mesh(self) -> jax.sharding.Mesh:
        """The devices the env batch and the PGPE population are split over (`cfg.devices`)."""
        return sharding.make_train_mesh(self.cfg)

    @functools.cached_property
    def ppo(self) -> PPO:
        total_updates = self.updates_per_section * self.cfg.budget.sections
        return PPO(
            self.cfg.ppo,
            self.vec_env.reset,
            self.vec_env.step,
            self.bilevel.obs_size,
            self.bilevel.hl_action_size,
            total_updates=total_updates,
            # a lambda, not a partial: the mesh (and its check of the batch sizes against the devices) only
            # when a chunk is traced; `evoctl eval` builds a Trainer on any number of devices
            state_layout=lambda state: sharding.ppo_state_shardings(state, self.mesh),
        )

    @property
    def trainable(self) -> bool:
        return self.bilevel.controller.trainable

    @property
    def updates_per_section(self) -> int:
        return self.cfg.ppo_updates_per_section(self.bilevel.substeps)

    @property
    def chunk_sizes(self) -> list[int]:
        """The section's PPO updates split into at most `ppo_chunks` jitted chunks (`split_into_chunks`)."""
        return split_into_chunks(self.updates_per_section, self.cfg.budget.ppo_chunks)

    @property
    def pgpe_chunk_sizes(self) -> list[int]:
        """The section's PGPE generations split into at most `pgpe_chunks` jitted chunks."""
        return split_into_chunks(self.cfg.pgpe.generations, self.cfg.budget.pgpe_chunks)

    def alpha(self, progress: float) -> float:
        """The PD share; the baselines have no MLP and ignore it, and are run at 1."""
        return self.cfg.anneal.alpha(progress) if self.trainable else 1.0

    @functools.cached_property
    def pgpe_sections(self) -> tuple[int, ...]:
        """The sections with a PGPE phase: those whose alpha leaves the MLP a share of the action. At alpha 1
        (`anneal=step`'s first plateau, `anneal=fixed value=1`) every individual would score as the centre,
        and the phase would spend its rollouts to skip every generation (`pgpe.tell`)."""
        if not self.trainable:
            return ()
        sections = self.cfg.budget.sections
        return tuple(k for k in range(sections) if self.alpha((k + 1) / sections) < 1)

    def init(self, key: jax.Array) -> TrainState:
        key_ppo, key_ll, key_pgpe = jax.random.split(key, 3)
        ppo_state = self.ppo.init(key_ppo)
        ll_params = self.bilevel.controller.init(key_ll)
        env_state = ppo_state.env_state.replace(ll_params=ll_params, alpha=jnp.float32(self.alpha(0.0)))
        ppo_state = ppo_state.replace(env_state=env_state)
        pgpe_state = {}
        if self.trainable:
            center, _ = pgpe.flatten_params(ll_params)
            pgpe_state = pgpe.init(self.cfg.pgpe, center, key_pgpe)
        return TrainState(ppo=ppo_state, pgpe=pgpe_state)

    def hl_policy(self, ppo_state: PPOState):
        """The frozen high level at its mean action, for one env: obs [obs] -> action [hl_action]."""
        return functools.partial(self.ppo.policy_action, ppo_state.params, ppo_state.normalizer)

    @functools.partial(jax.jit, static_argnums=0, static_argnames="generations")
    def pgpe_phase(
        self, pgpe_state: Any, ppo_state: PPOState, alpha: jax.Array, generations: int | None = None
    ) -> tuple[Any, dict]:
        """`generations` PGPE generations (default: the section's, `pgpe.generations`) in one scan; fitness =
        mean return over `rollouts` episodes of the whole bi-level system, the same episode seeds for every
        individual of a generation [ours]. A chunk of a section's generations: the PRNG key is in the state,
        so chunks of any split run the section's generations bit for bit."""
        cfg = self.cfg.pgpe
        _, unravel = pgpe.flatten_params(ppo_state.env_state.ll_params)
        policy = self.hl_policy(ppo_state)

        def fitness_fn(population, key):
            keys = jax.random.split(key, cfg.rollouts)
            params = pgpe.unflatten_population(unravel, sharding.constrain_batch(population, self.mesh))
            evaluate = lambda p: rollout_returns(self.bilevel, policy, p, alpha, keys)["return"].mean()
            return sharding.constrain_batch(jax.vmap(evaluate)(params), self.mesh)

        body = lambda state, _: pgpe.generation_step(cfg, fitness_fn, state)
        return jax.lax.scan(body, pgpe_state, length=generations or cfg.generations)

    @functools.partial(jax.jit, static_argnums=(0, 5))
    def evaluate(self, ppo_state: PPOState, ll_params: Any, alpha: jax.Array, key: jax.Array, episodes: int):
        keys = jax.random.split(key, episodes)
        return rollout_returns(self.bilevel, self.hl_policy(ppo_state), ll_params, alpha, keys)

    def pgpe_sim_steps_per_section(self) -> int:
        c = self.cfg
        return c.pgpe.pop_size * c.pgpe.rollouts * c.env.episode_sim_steps * c.pgpe.generations

    def sim_steps_left(self, start: int = 0) -> dict[str, int]:
        """The simulator steps of each phase from section `start` on: every section's PPO updates ("ppo"),
        and the PGPE phases of the sections that have one ("pgpe", where any is left)."""
        ppo = self.updates_per_section * self.cfg.ppo.batch_size * self.bilevel.substeps
        left = {"ppo": (self.cfg.budget.sections - start) * ppo}
        if pgpe_phases := sum(k >= start for k in self.pgpe_sections):
            left["pgpe"] = pgpe_phases * self.pgpe_sim_steps_per_section()
        return left

    def total_sim_steps(self, start: int = 0) -> int:
        """The simulator steps of the whole run (from section `start` on): every section's PPO updates, and
        its PGPE phase if any."""
        return sum(self.sim_steps_left(start).values())


@functools.cache
def _source_commit() -> tuple[str | None, bool | None]:
    """The git commit of evoctl's source and whether its checkout had changes (None outside a checkout), read
    once a process: a sweep's jobs run in one process on the code it loaded, which is what each job records
    even if the checkout moves on meanwhile."""
    source = Path(__file__).resolve().parent
    try:
        run = lambda *args: subprocess.run(  # noqa: E731
            ["git", "-C", str(source), *args], capture_output=True, text=True, timeout=10
        )
        # an installed copy inside another checkout (a venv in some project) is not that project's commit
        if run("ls-files", "--error-unmatch", Path(__file__).name).returncode != 0:
            return None, None
        git = lambda *args: run(*args).stdout.strip()  # noqa: E731
        return git("rev-parse", "HEAD") or None, bool(git("status", "--porcelain"))
    except (OSError, subprocess.SubprocessError):
        return None, None


# Environment variables that change a run's numbers or speed: XLA's flags (--xla_gpu_deterministic_ops:
# whether a GPU run is reproducible bit for bit, docs/performance.md), JAX's settings, the devices made
# visible, evoctl's compilation cache
_RECORDED_ENV_PREFIXES = ("XLA_", "JAX_", "CUDA_VISIBLE_DEVICES", "EVOCTL_")


def environment_info() -> dict:
    """Package versions, git commit of evoctl's source (None outside a checkout), devices (and their kind),
    and the environment variables of _RECORDED_ENV_PREFIXES that are set."""
    versions = {}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    commit, dirty = _source_commit()
    return {
        "packages": versions,
        "git_commit": commit,
        "git_dirty": dirty,
        "devices": [str(d) for d in jax.devices()],
        "device_kind": jax.devices()[0].device_kind,
        "environment": {k: v for k, v in sorted(os.environ.items()) if k.startswith(_RECORDED_ENV_PREFIXES)},
    }


def record_environment(run_dir: Path) -> None:
    """versions.json: `environment_info()`."""
    checkpoint.write_json(run_dir / checkpoint.VERSIONS_FILE, environment_info())


class MetricsLog:
    """metrics.csv (one row per PPO update and per PGPE generation) and TensorBoard."""

    def __init__(
        self, run_dir: Path, keep_sections_below: int, enabled: bool = True, purge_step: int | None = None
    ):
        self.enabled = enabled  # False: writes nothing (the processes other than 0 of a multi-process job)
        self.path = run_dir / "metrics.csv"
        if not enabled:
            return
        rows = []
        if self.path.exists():  # a resumed run: drop rows of sections that will be redone
            rows = _kept_metric_rows(self.path.read_text(), keep_sections_below)
        text = io.StringIO()
        writer = csv.DictWriter(text, METRIC_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
        # atomic: a stop during the rewrite leaves the rows of the sections checkpointed before it
        checkpoint.write_text(self.path, text.getvalue())
        from tensorboardX import SummaryWriter

        # purge_step: TensorBoard drops the earlier event files' points at steps >= it (a resumed run's redone
        # updates would be drawn twice)
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=purge_step)

    def write(self, rows: list[dict]) -> None:
        if not self.enabled:
            return
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, METRIC_COLUMNS, extrasaction="ignore").writerows(rows)
        for row in rows:
            for key, value in row.items():
                if "/" in key and value is not None and np.isfinite(value):
                    self.tb.add_scalar(key, value, row["sim_steps"])
        self.tb.flush()

    def close(self) -> None:
        """Writes what TensorBoard's thread still holds; once (a stop closes it too: `_StopSignals`)."""
        if self.enabled:
            self.enabled = False
            self.tb.close()


def _kept_metric_rows(text: str, keep_sections_below: int) -> list[dict]:
    """The rows of metrics.csv's `text` that a resume from section `keep_sections_below` keeps: those of the
    sections before it. A kill while a chunk's rows were appended can leave the last line cut short (no
    newline at its end, or fields missing): it is of a section being redone, and dropped with any row that
    does not read."""
    complete = text[: text.rfind("\n") + 1]
    rows = []
    for row in csv.DictReader(io.StringIO(complete)):
        section = row.get("section")
        if None in row.values() or None in row or not (section or "").isdigit():
            continue
        if int(section) < keep_sections_below:
            rows.append(row)
    return rows


def _rows(metrics: dict, base: dict, per_row: dict[str, np.ndarray]) -> list[dict]:
    metrics = jax.tree.map(np.asarray, metrics)
    if "train/return" in metrics:  # no episode ended in that update: no return to report
        metrics["train/return"] = np.where(metrics["train/episodes"] > 0, metrics["train/return"], np.nan)
    n = len(next(iter(metrics.values())))
    return [
        {**base, **{k: float(v[i]) for k, v in metrics.items()}, **{k: v[i] for k, v in per_row.items()}}
        for i in range(n)
    ]


def _sections_without_pgpe(trainer: Trainer) -> str:
    """The plan line's note of the sections at alpha 1, which have no PGPE phase (`Trainer.pgpe_sections`)."""
    skipped = [k + 1 for k in range(trainer.cfg.budget.sections) if k not in trainer.pgpe_sections]  # from 1
    if not skipped:
        return ""
    return f" (none in section{'s' * (len(skipped) > 1)} {', '.join(map(str, skipped))}: alpha 1 there)"


def _chunk_return(rows: list[dict]) -> float:
    """A PPO chunk's mean episode return: each update's mean weighted by its episodes (NaN if none ended)."""
    ended = [(r["train/return"], r["train/episodes"]) for r in rows if np.isfinite(r["train/return"])]
    n_ended = sum(n for _, n in ended)
    return sum(j * n for j, n in ended) / n_ended if n_ended else float("nan")


# Metrics that are finite for as long as training is sound: the losses of every PPO update and PGPE's centre
DIVERGENCE_KEYS = ("train/ppo/policy_loss", "train/ppo/value_loss", "train/pgpe/center_norm")


def _diverged(rows: list[dict]) -> list[str]:
    """The DIVERGENCE_KEYS that are not finite in some of these metrics.csv rows."""
    return [k for k in DIVERGENCE_KEYS if any(k in row and not np.isfinite(row[k]) for row in rows)]


FAULT_ENV, FAULT_SIGNAL_ENV = "EVOCTL_FAULT_KILL_AFTER_SECTION", "EVOCTL_FAULT_SIGNAL"


def _fault_injection(point: str) -> None:
    """For the resume tests: a signal to this process (EVOCTL_FAULT_SIGNAL, default KILL; INT is a Ctrl-C)
    at the point EVOCTL_FAULT_KILL_AFTER_SECTION names: "N", right after section N's checkpoint, "N.ppo",
    after section N's PPO phase (its metrics written, its checkpoint not), "N.saving", as checkpoint N
    starts to be written, or "compiling <phase>", as `_CompiledAhead` starts to compile that phase."""
    if os.environ.get(FAULT_ENV) == point:
        os.kill(os.getpid(), signal.Signals[f"SIG{os.environ.get(FAULT_SIGNAL_ENV, 'KILL')}"])


class Terminated(KeyboardInterrupt):
    """A SIGTERM (`kill`, a scheduler stopping the job, `docker stop`), raised where a Ctrl-C would be: the
    run ends as after a Ctrl-C, with the same line on how to go on, and exit status 143."""


def log_to_files(line: str) -> None:
    """`line`, at WARNING, into the log files alone (train.log: Hydra's file handler). The stop lines go to
    stderr as they are; without this train.log would end at a progress line, as if the run had been cut
    off. A handler whose lock another thread holds for a second is passed over: the quit-at-once calls this
    from the watcher thread, and must not wait on it."""
    record = log.makeRecord(log.name, logging.WARNING, __file__, 0, line, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler) and handler.lock.acquire(timeout=1.0):
            try:
                handler.emit(record)
            finally:
                handler.lock.release()


class _StopSignals:
    """Ctrl-C and SIGTERM of a training, made safe: raised at once (KeyboardInterrupt; Terminated for a
    SIGTERM), as Python does for a Ctrl-C, except while a checkpoint is written (Orbax's save threads then
    fail with a hundred lines of tracebacks): there it is raised when the save is complete, and a second
    signal raises at once. One that Python discards, arriving inside a callback (JAX's GC callback during
    compilation), is raised at the next `check`.
    Python runs a handler only between bytecodes of the main thread, so one is not seen while that thread
    is inside an XLA call that does not return to Python: a compilation (minutes, for a large phase on a
    CPU), a hung device (waiting for a chunk, `jax.block_until_ready`, does return to it). A watcher thread,
    woken by the signal itself (`signal.set_wakeup_fd`), sees such a signal go unhandled for GRACE_S: it
    says the run stops once the call returns, and on a second one (or on the first it sees unhandled after one
    whose raise was discarded) it quits the process at once (`os._exit`
    with the signal's exit status) after `quit_line(how)`, the line naming where the run goes on from; the
    run's checkpoints are complete or absent, so the work since the last one is all that is lost.
    Only the main thread can hold a handler, and only the defaults are replaced (Python's for SIGINT, the
    system's for SIGTERM): an ignored signal stays ignored, and a launcher's own handler (submitit's) stays.
    A job of several processes neither defers nor quits at once: a process waiting for the others in a
    collective while they had stopped would hang."""

    DEFAULTS = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}
    GRACE_S = 1.0  # a signal whose handler the main thread has not run by then: that thread is inside a call
    # a signal this soon after a handled one is the same stop delivered twice (a wrapper forwarding the
    # terminal's Ctrl-C), not a second press: it gets the note, not the quit
    SAME_STOP_S = 0.1

    def __init__(self, quit_line: Callable[[str], str] | None = None):
        self.requested: type[KeyboardInterrupt] | None = None
        self._deferring, self._previous = False, {}
        self._handled = 0  # the handler's runs, which the watcher compares with the stop signals it saw
        self._handled_at = -math.inf  # time.monotonic() of the last
        self._quit_line = quit_line or (lambda how: f"evoctl train: {how}")
        self._wakeup: int | None = None  # the write end of the watcher's pipe
        # what the run must close however it ends (TensorBoard's queue): at the context's exit, and before
        # the watcher quits
        self.closers: list[Callable[[], None]] = []

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for signum, default in self.DEFAULTS.items():
                if signal.getsignal(signum) is default:
                    self._previous[signum] = signal.signal(signum, self._handle)
            if self._previous and jax.process_count() == 1:
                self._start_watcher()
        return self

    def __exit__(self, *exc):
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        if self._wakeup is not None:
            wakeup, self._wakeup = self._wakeup, None
            if (current := signal.set_wakeup_fd(-1)) != wakeup:  # one set during the run: theirs
                signal.set_wakeup_fd(current)
            try:
                with contextlib.suppress(BlockingIOError):  # a full pipe: the close is the cue
                    os.write(wakeup, b"\0")  # no signal is 0: the watcher's cue to end
            finally:
                os.close(wakeup)
        for close in self.closers:
            close()

    def _start_watcher(self) -> None:
        read, write = os.pipe()
        os.set_blocking(write, False)  # a full pipe drops a signal's byte rather than block its handler
        if (theirs := signal.set_wakeup_fd(write, warn_on_full_buffer=False)) != -1:  # an asyncio loop's
            signal.set_wakeup_fd(theirs)
            os.close(read), os.close(write)
            return
        self._wakeup = write
        threading.Thread(target=self._watch, args=(read,), name="evoctl-stop-signals", daemon=True).start()

    def _watch(self, read: int) -> None:
        seen = unanswered = 0  # the stop signals seen; those the main thread did not handle in time
        with os.fdopen(read, "rb", buffering=0) as pipe:
            while (data := pipe.read(64)) and 0 not in data:
                arrived = time.monotonic()
                for signum in (s for s in data if s in self._previous):
                    seen += 1
                    deadline = time.monotonic() + self.GRACE_S
                    while self._handled < seen and time.monotonic() < deadline and self._wakeup is not None:
                        time.sleep(0.02)
                    if self._handled >= seen or self._wakeup is None:
                        continue  # handled, or the run has ended
                    unanswered += 1
                    # a second stop signal quits: the first may have been unanswered, or handled but its raise
                    # discarded (inside a callback) while the main thread stayed in its call
                    after_one = self.requested is not None and arrived - self._handled_at > self.SAME_STOP_S
                    if unanswered == 1 and not after_one:
                        self._note(signum)
                    else:
                        self._quit(signum)

    def _note(self, signum: int) -> None:
        name = self.NAMES[signum]
        until = (
            "the checkpoint being written is complete"
            if self._deferring
            else "the call it is in returns (XLA cannot stop a compilation or a transfer midway)"
        )
        print(
            f"evoctl train: {name}: the run stops once {until}; {name} again quits at once, losing the "
            "work since the last checkpoint",
            file=sys.stderr,
            flush=True,
        )

    def _quit(self, signum: int) -> None:
        how = f"quit at once (a second {self.NAMES[signum]})"
        line = f"evoctl train: {how}"
        try:
            for close in self.closers:
                close()
            line = self._quit_line(how)
        except BaseException as err:  # the quit itself must not fail
            line += f" ({type(err).__name__} while closing the run: {err})"
        finally:
            with contextlib.suppress(Exception):
                if sys.__stderr__ is not None and sys.__stderr__.isatty():
                    sys.__stderr__.write("\x1b[?25h\n")  # the cursor a live progress bar hid
                print(line, file=sys.stderr, flush=True)
                log_to_files(line)
            os._exit(143 if signum == signal.SIGTERM else 130)

    def _handle(self, signum, frame):
        self._handled += 1
        self._handled_at = time.monotonic()
        again = self.requested is not None
        self.requested = Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        if not self._deferring or again:
            raise self.requested

    def check(self) -> None:
        if self.requested is not None:
            raise self.requested

    @contextlib.contextmanager
    def deferred(self):
        self._deferring = jax.process_count() == 1
        try:
            yield
        finally:
            self._deferring = False
        self.check()


def _run_dir() -> Path:
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


# The final evaluation's episodes: a stream of PRNGKey(seed) apart from training's split into 3 (a large
# fold_in tag; with partitionable threefry fold_in(key, i) == split(key, n)[i]).
FINAL_EVAL_STREAM = 0x46494E
# more simulator steps than this on the CPU is warned of: budget=small's reacher1d mlp run takes 13 M
CPU_WARN_SIM_STEPS = 100_000_000


def long_on_cpu_warning(total_sim: int, backend: str) -> str | None:
    """What a run of `total_sim` simulator steps on JAX's `backend` is warned of at its start, if anything:
    the paper's budget on a CPU (540 M steps for an mlp run) would run for hours, or days."""
    if backend != "cpu" or total_sim <= CPU_WARN_SIM_STEPS:
        return None
    return (
        f"JAX runs on the CPU here, and this run steps the simulator {total_sim / 1e6:.0f} M times: MJX on "
        "2 CPU cores steps reacher1d about 0.3 M times a second at 256 envs, reacher 35-250 k (as the "
        "states it visits go) and hopper about 5 k, so this takes hours, or days for a contact-rich env; "
        "budget=small or budget=smoke suit a CPU, the paper's budget a GPU"
    )


def load_saved_config(run_dir: Path) -> tuple[TrainConfig, set[str]]:
    """The run's config.yaml, upgraded, and the keys the upgrade added (`config.keys_added_since`); raises
    whatever reading or building it raises."""
    saved = OmegaConf.to_container(OmegaConf.load(run_dir / checkpoint.CONFIG_FILE))
    if not isinstance(saved, dict) or not saved:
        raise ValueError("empty, or not a mapping of keys")
    return to_train_config(upgrade_saved_config(saved)), keys_added_since(saved)


def _saved_config(run_dir: Path) -> tuple[TrainConfig, set[str]]:
    """`load_saved_config` of a run to resume, or a SystemExit saying what is wrong."""
    try:
        checkpoint.check_run_dir(run_dir, need_checkpoint=False)
    except ValueError as err:
        raise SystemExit(f"evoctl train: {err}") from None
    try:
        return load_saved_config(run_dir)
    except Exception as err:
        raise SystemExit(
            f"evoctl train: {run_dir / checkpoint.CONFIG_FILE} is not a config this evoctl can build "
            f"({checkpoint.brief_error(err)})"
        ) from None


def restore_train_state(
    run_dir: Path, step: int, template: TrainState, meta: dict | None = None
) -> tuple[TrainState, dict]:
    """(state, meta) of checkpoint `step`, from any checkpoint format. template: a TrainState, concrete or
    abstract. A format-1 checkpoint (checkpoint.FORMAT) lacks PPO's reward statistics: they come from the
    template; its run had them off (config.ADDED_KEYS)."""
    if meta is None:
        _, meta = checkpoint.restore(run_dir, step)
    checkpoint.check_format(meta)
    if checkpoint.format_of(meta) >= 2:
        return checkpoint.restore(run_dir, step, template)
    ppo = template.ppo
    legacy = template.replace(ppo=ppo.replace(return_normalizer=None, return_trace=None))
    state, meta = checkpoint.restore(run_dir, step, legacy)
    restored = state.ppo.replace(return_normalizer=ppo.return_normalizer, return_trace=ppo.return_trace)
    return state.replace(ppo=restored), meta


def _restore_or_explain(
    run_dir: Path, step: int, template: TrainState, meta: dict | None = None
) -> tuple[TrainState, dict]:
    """restore_train_state, or a SystemExit naming the damaged checkpoint and the earlier ones to go
    back to (Orbax's own account of a corrupt file runs to thousands of lines)."""
    return _read_or_explain(run_dir, step, lambda: restore_train_state(run_dir, step, template, meta))


def _read_or_explain(run_dir: Path, step: int, read: Callable[[], Any]) -> Any:
    """read() of checkpoint `step`, or the SystemExit of `_restore_or_explain`."""
    unmute = checkpoint.mute_read_failures()
    try:
        result = read()
        unmute()
        return result
    except Exception as err:  # left muted: the failed reads go on printing for a while, and the run ends
        raise _not_restoring(run_dir, step, checkpoint.brief_error(err)) from None


def _not_restoring(run_dir: Path, step: int, why: str) -> SystemExit:
    """The refusal of checkpoint `step`, which does not restore for `why`, naming the earlier one to go
    back to."""
    earlier = [s for s in checkpoint.complete_steps(run_dir) if s < step]
    where = run_dir / checkpoint.CHECKPOINT_DIR / str(step)
    advice = (
        f"if it is damaged, move {where} aside to resume from checkpoint {earlier[-1]} (complete: {earlier})"
        if earlier
        else "there is no earlier checkpoint to go back to"
    )
    return SystemExit(f"evoctl train: checkpoint {step} of {run_dir} does not restore ({why}); {advice}")


# The step counters a checkpoint's meta carries, which a resume goes on counting from (beside wall_s)
COUNTER_KEYS = ("ppo_steps", "sim_steps", "ppo_sim_steps", "pgpe_sim_steps")

# Keys that split a run into jitted calls without changing what it computes (bit for bit, tested)
REPORTING_KEYS = {"budget.ppo_chunks", "budget.pgpe_chunks"}


def _check_same_run(cfg: TrainConfig, saved: TrainConfig, run_dir: Path, added: set[str]) -> None:
    """resume=auto continues the run in its directory only if it is this config's run (but for `devices`,
    this machine's, the `added` keys, which an older run could not have saved, and REPORTING_KEYS, which
    it goes on with as saved): else stops, naming the keys that differ. An added key is passed over only at
    its default: one the command line sets away from it (`anneal.end=0.875`) asks for what the older run
    did not do, and would be dropped silently."""
    ours, defaults = flat_keys(to_dict(cfg)), flat_keys(to_dict(TrainConfig()))
    asked = {key for key in added if ours.get(key) != defaults.get(key)}
    differ = _config_differences(cfg, saved, "saved", skip=(added - asked) | REPORTING_KEYS)
    if differ:
        raise SystemExit(
            f"evoctl train: resume=auto: {run_dir} holds a run of another config "
            f"({', '.join(differ)}); "
            "choose another hydra.run.dir, or continue that run with resume=<its dir>"
        )


def _checkpoint_meta(run_dir: Path, step: int) -> dict | None:
    """Checkpoint `step`'s meta alone (a small JSON read), or None where it does not read: the state's
    restore then says what is damaged."""
    unmute = checkpoint.mute_read_failures()
    try:
        meta = checkpoint.restore(run_dir, step)[1]
    except Exception:
        return None
    unmute()
    return meta


def _check_checkpoint_config(saved: TrainConfig, meta: dict, run_dir: Path, step: int) -> None:
    """A resume continues with config.yaml (`saved`) only if it is the config checkpoint `step` was trained
    with (but for `devices` and `resume`): an edited config.yaml would change the run midway, or fail its
    restore as if the checkpoint were damaged. Checked before the run writes anything."""
    try:
        trained = to_train_config(upgrade_saved_config(meta["config"]))
    except Exception as err:  # config.yaml is then all there is
        why = checkpoint.brief_error(err)
        log.warning("checkpoint %d's own config does not build (%s): not compared", step, why)
        return
    differ = _config_differences(saved, trained, "checkpoint")
    if differ:
        raise SystemExit(
            f"evoctl train: {run_dir / checkpoint.CONFIG_FILE} is not the config checkpoint {step} was "
            f"trained with ({', '.join(differ)}); resuming would change the run midway. Put those values "
            "back, or start a new run (another hydra.run.dir) with the new config"
        )


def _is_complete(run_dir: Path, saved: TrainConfig, step: int) -> bool:
    """Checkpoint `step` is the last section's and the summary is written: a resume has nothing to do."""
    return step >= saved.budget.sections and (run_dir / checkpoint.SUMMARY_FILE).is_file()


def _check_final_checkpoint(saved: TrainConfig, run_dir: Path, step: int) -> None:
    """A complete run's last checkpoint reads (its policies are the run's result: `evoctl eval` reads
    them), else a SystemExit naming it and the earlier one a resume would train the rest from. Its meta and
    raw leaves are read, with no template to build (no env, no trace): 0.25 s for a smoke pd run on a
    2-core CPU (the command's 3.55 s -> 3.8 s)."""
    if _checked_meta(saved, run_dir, step) is None:  # its meta does not read: the restore says why
        _read_or_explain(run_dir, step, lambda: checkpoint.restore(run_dir, step))
    _read_or_explain(run_dir, step, lambda: checkpoint.restore_leaves(run_dir, step))


def _checked_meta(saved: TrainConfig, run_dir: Path, step: int) -> dict | None:
    """Checkpoint `step`'s meta, once `_check_checkpoint_config` has found config.yaml (`saved`) its config;
    None for step 0 (no checkpoint yet) or a meta that does not read."""
    meta = _checkpoint_meta(run_dir, step) if step else None
    if meta is not None:
        try:
            checkpoint.check_format(meta)
        except ValueError as err:
            raise SystemExit(f"evoctl train: checkpoint {step} of {run_dir} was {err}") from None
        counters = meta.get("counters")
        missing = [k for k in COUNTER_KEYS if not isinstance(counters, dict) or k not in counters]
        if missing:  # a meta that reads but is no checkpoint's: what the resume would crash on
            raise _not_restoring(run_dir, step, f"ValueError: its meta has no counters {', '.join(missing)}")
        _check_checkpoint_config(saved, meta, run_dir, step)
    return meta


def _config_differences(
    cfg: TrainConfig, other: TrainConfig, label: str, skip: set[str] = frozenset()
) -> list[str]:
    """'key=ours (<label>: theirs)' for each dotted key whose values differ, but `resume`, `devices` (this
    machine's) and those in `skip`."""
    plain = lambda c: flat_keys(to_dict(dataclasses.replace(c, resume=None, devices=None)))
    ours, theirs = plain(cfg), plain(other)
    return [
        f"{key}={ours.get(key)!r} ({label}: {theirs.get(key)!r})"
        for key in sorted(set(ours) | set(theirs))
        if ours.get(key) != theirs.get(key) and key not in skip
    ]


def _abstract(tree: Any, layout: bool = True) -> Any:
    """Shapes, dtypes and (with `layout`) shardings of a pytree's arrays: what lowering reads, without
    holding the arrays (a PPO chunk donates them). Without `layout`, for arguments made on the host's default
    device (alpha, a key), which a call then places where the computation wants them."""
    abstract = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding if layout else None)
    return jax.tree.map(abstract, tree)


class _CompiledAhead:
    """Jitted phases lowered and compiled, one after the other, on a daemon thread from the start of a run,
    while the first PPO chunks compile and run: XLA compiles with the GIL released, on the host's other
    cores, so a phase's compilation leaves the critical path (the PGPE phase after the first PPO phase, the
    final evaluation after the last section). A daemon thread: a run that fails early exits without waiting
    for compilations nobody will use.

    `add(name, lower, fallback)` -> a callable for the phase; after its first call,
    `compiled_before_first_call()` says whether that call ran the phase compiled ahead without waiting for
    it (so that its time is all running), not a fallback that compiled it.
    lower: () -> a `jax.stages.Lowered`; fallback: the jitted phase itself, called with the same (dynamic)
    arguments where compiling ahead failed or a call's arguments are not laid out as the ones it was
    compiled for (the compiled call's argument check: a TypeError or ValueError); either is logged as a
    warning. `close()` after the last `add`: the thread ends when it has compiled them (a sweep's jobs can
    share one process).
    """

    THREAD = "evoctl-compile"

    def __init__(self):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, name=self.THREAD, daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            name, lower, future = job
            try:
                lowered = lower()
                _fault_injection(f"compiling {name}")
                future.set_result(lowered.compile())
            except BaseException as err:  # handed to the phase's first call
                future.set_exception(err)

    def add(self, name: str, lower: Callable[[], Any], fallback: Callable) -> Callable:
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((name, lower, future))
        compiled = None
        waited = True  # the first call found no compiled phase ready, or compiled one itself

        def call(*args):
            nonlocal compiled, waited
            if compiled is None:
                waited = not future.done()
                try:
                    compiled = future.result()
                except Exception as err:
                    log.warning("%s: compiling ahead failed (%s); compiling it again", name, err)
                    compiled = fallback
            if compiled is fallback:
                return fallback(*args)
            try:
                return compiled(*args)
            except (TypeError, ValueError) as err:  # the argument check; runtime failures: JaxRuntimeError
                log.warning("%s: compiled ahead for other arguments (%s); compiling it again", name, err)
                compiled = fallback
                return fallback(*args)

        call.compiled_before_first_call = lambda: not waited and compiled is not fallback
        return call

    def close(self) -> None:
        self._jobs.put(None)


def compiling_ahead() -> bool:
    """Whether a phase is still being compiled ahead (`_CompiledAhead`'s daemon thread). If so, the
    interpreter cannot end normally: that thread, taking the GIL back from XLA after the interpreter began to
    finalize, is ended inside C++ and the process aborts ("FATAL: exception not rethrown", status 134);
    cli's exit is then `os._exit`."""
    return any(t.name == _CompiledAhead.THREAD and t.is_alive() for t in threading.enumerate())


def _not_mjx_device_notice(record: logging.LogRecord) -> bool:
    """MJX logs "Using JAX default device" (root logger, INFO) at every model it places: once per env."""
    return not record.getMessage().startswith("Using JAX default device")


LOCK_FILE = ".evoctl.lock"


LOCK_WAIT_ENV = "EVOCTL_LOCK_WAIT_S"
LOCK_WAIT_S = 120.0  # an NFSv4 lease is 90 s by default: a dead client's locks last until it ends
LOCK_POLL_S = 2.0


@contextlib.contextmanager
def _only_writer(run_dir: Path, guard: bool, wait_s: float = 0.0):
    """Holds an exclusive `flock` on run_dir/.evoctl.lock while the run trains (if `guard`): a second
    training in the same directory (two sweep jobs given one subdir, or one command started twice) stops at
    once instead of interleaving its checkpoints and metrics with this one's. The kernel drops the lock when
    the process dies, so a killed run leaves nothing to clean up. On a filesystem without flock (Lustre
    without -o flock, NFS without lockd) the run trains unguarded, with a warning.

    On NFS a crashed node's lock outlives it until the server's lease for that node ends, so a requeued job
    would be refused by its own dead predecessor: a lock held from another host is waited for, up to
    `wait_s` seconds (a resume's; a holder on this host is alive, since its kernel would have dropped it)."""
    if not guard:
        yield
        return
    with open(run_dir / LOCK_FILE, "a+") as lock:
        try:
            _acquire(lock, run_dir, wait_s)
            locked = True
        except OSError as err:
            log.warning(
                "%s: cannot lock it (%s); training without the guard against a second writer", run_dir, err
            )
            locked = False
        if locked:
            lock.seek(0)
            lock.truncate()
            lock.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            lock.flush()
            os.fsync(lock.fileno())  # on the server before this node can crash, for the next job's wait
        try:
            yield
        finally:
            if locked:
                fcntl.flock(lock, fcntl.LOCK_UN)


def _acquire(lock, run_dir: Path, wait_s: float) -> None:
    """flock(lock) at once, or within wait_s while another host holds it; else the refusal (SystemExit)."""
    start = time.monotonic()
    waited = False
    while True:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if waited:
                log.info("%s: lock acquired after %.0f s; training", run_dir, time.monotonic() - start)
            return
        except BlockingIOError:
            pass
        lock.seek(0)
        holder = lock.read().strip()  # "pid N on HOST"; empty while a holder writes it, or a crashed one's
        elsewhere = not holder.endswith(f" on {socket.gethostname()}")
        left = wait_s - (time.monotonic() - start)
        holder = holder or "another process"
        if not elsewhere or left <= 0:
            after = f" (after waiting {time.monotonic() - start:.0f} s)" if waited else ""
            raise SystemExit(
                f"evoctl train: {run_dir} is in use by {holder}, training there now{after}; two jobs must "
                "not share a run directory (hydra.run.dir, or a sweep's hydra.sweep.subdir: by default it "
                "holds each job's overrides)"
            )
        if not waited:
            log.warning(
                "%s is locked by %s, not on this host: waiting up to %.0f s for it (a crashed node's lock "
                "lasts until its NFS lease ends; %s sets the wait)",
                run_dir,
                holder,
                wait_s,
                LOCK_WAIT_ENV,
            )
            waited = True
        try:
            time.sleep(min(LOCK_POLL_S, left))
        except KeyboardInterrupt:  # not the run's Ctrl-C: this job never held the directory
            raise SystemExit(
                f"evoctl train: interrupted while waiting for {run_dir}'s lock (held by {holder})"
            ) from None


def _lock_wait_s(cfg: TrainConfig) -> float:
    """How long a resume (resume=auto: a requeued job) waits for another host's lock; a fresh run does not."""
    if not cfg.resume:
        return 0.0
    value = os.environ.get(LOCK_WAIT_ENV, "")
    try:
        wait_s = float(value) if value else LOCK_WAIT_S
    except ValueError:
        raise SystemExit(f"evoctl train: {LOCK_WAIT_ENV}={value!r} must be a number of seconds") from None
    return max(wait_s, 0.0)


def run_training(
    cfg: TrainConfig,
    run_dir: Path | None = None,
    on_locked: Callable[[Path], None] | None = None,
    stop_line: Callable[[Path, str], str] | None = None,
) -> dict:
    """Trains (or resumes) one run in `run_dir` (default: Hydra's output dir). Returns the final summary.
    on_locked(run_dir): called once the run holds its directory (`_only_writer`), before it writes there.
    stop_line(run_dir, how): the line printed where a second stop signal quits at once (`_StopSignals`)."""
    logging.getLogger("absl").setLevel(logging.WARNING)  # Orbax logs every file it writes at INFO
    logging.getLogger().addFilter(_not_mjx_device_notice)
    run_dir = Path(run_dir) if run_dir is not None else _run_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    # One process alone: the processes of a multi-process job would have to agree on a refusal (else the
    # others wait in their first collective), so those jobs train unguarded.
    stop_line = stop_line or (lambda run_dir, how: f"evoctl train: {how}; go on with: resume={run_dir}")
    stop_signals = _StopSignals(functools.partial(stop_line, run_dir))
    with _only_writer(run_dir, jax.process_count() == 1, _lock_wait_s(cfg)), stop_signals as stop:
        return _train_in(cfg, run_dir, stop, on_locked)


def _train_in(
    cfg: TrainConfig, run_dir: Path, stop: _StopSignals, on_locked: Callable[[Path], None] | None = None
) -> dict:
    # In a job of several processes (docs/scaling.md) every process trains, and Orbax has them all take part
    # in each checkpoint; the run's other files are written by process 0 alone.
    primary = jax.process_index() == 0
    try:
        checkpoint.check_checkpoint_dir(run_dir)
    except ValueError as err:
        raise SystemExit(f"evoctl train: {err}") from None
    latest = checkpoint.latest_step(run_dir)
    if latest is None and (run_dir / checkpoint.SUMMARY_FILE).is_file():
        # a fresh run or resume=auto, as resume=<dir> is refused (rundir.check_restartable), before any write
        nothing = "resume=auto has nothing to resume from, and " if cfg.resume == AUTO_RESUME else ""
        raise SystemExit(
            f"evoctl train: {run_dir} holds a run that finished ({checkpoint.SUMMARY_FILE}) but whose "
            f"checkpoints are gone: {nothing}training again there would overwrite its results; move it "
            "aside, or choose another hydra.run.dir"
        )
    start, meta = 0, None  # meta: that of the checkpoint resumed from, read before the run writes anything
    # resume=auto (a requeued or relaunched sweep job): continue this directory's run if it has a checkpoint
    resuming = bool(cfg.resume) and (cfg.resume != AUTO_RESUME or latest is not None)
    if resuming:
        saved, added = _saved_config(run_dir)
        start = latest or 0
        if cfg.resume == AUTO_RESUME:
            _check_same_run(cfg, saved, run_dir, added)
        if _is_complete(run_dir, saved, start):
            _check_final_checkpoint(saved, run_dir, start)
            log.info("%s is complete (resume=%s): nothing to do", run_dir, cfg.resume)
            return json.loads((run_dir / checkpoint.SUMMARY_FILE).read_text())
        meta = _checked_meta(saved, run_dir, start)
        cfg = dataclasses.replace(saved, resume=cfg.resume, devices=cfg.devices)  # devices: this machine's
        if not start:
            log.info("%s has no checkpoint yet: training it from the start, with its saved config", run_dir)
    elif latest is not None:
        raise SystemExit(
            f"evoctl train: {run_dir} already holds a run's checkpoints; continue it with "
            f"resume={run_dir} (or resume=auto), or choose another hydra.run.dir (in a sweep: "
            "hydra.sweep.dir or hydra.sweep.subdir)"
        )
    if not resuming:
        try:
            check_new_run(cfg)
        except ValueError as err:
            raise SystemExit(f"evoctl train: invalid config: {err}") from None
    try:
        sharding.make_train_mesh(cfg)  # its batch sizes on this machine's devices, before it writes a file
    except ValueError as err:
        raise SystemExit(
            f"evoctl train: {f'cannot resume {run_dir} here' if resuming else 'invalid config'}: {err}"
        ) from None
    if primary:
        # a stop between config.yaml and versions.json would leave a folder that `resume=` takes for no run
        with stop.deferred():
            if not resuming:
                checkpoint.write_text(run_dir / checkpoint.CONFIG_FILE, OmegaConf.to_yaml(to_dict(cfg)))
            record_environment(run_dir)
            if resuming:  # to train again: a summary there is of an end this run no longer has (its final
                # checkpoint moved aside); kept, a stop before the new end would pass the run for complete
                (run_dir / checkpoint.SUMMARY_FILE).unlink(missing_ok=True)
        if on_locked is not None:  # every refusal is behind: the run is this job's
            on_locked(run_dir)

    trainer = Trainer(cfg)
    sections = cfg.budget.sections
    substeps = trainer.bilevel.substeps
    ppo_batch = cfg.ppo.batch_size
    done = meta["counters"]["sim_steps"] if start and meta is not None else 0
    # a resume: what is left, counted from its sections (the counters of a run saved before a rule that
    # changed the count, as `pgpe_sections`, would not subtract)
    left_by_phase = trainer.sim_steps_left(start)
    left = sum(left_by_phase.values())
    total_sim = done + left
    pgpe_left = "pgpe" in left_by_phase
    if warning := long_on_cpu_warning(left, jax.default_backend()):
        log.warning(warning)
    log.info("sharding the env batch and the PGPE population over %s", sharding.describe_mesh(trainer.mesh))
    state = sharding.place_train_state(trainer.init(jax.random.PRNGKey(cfg.seed)), trainer.mesh)
    counters = dict.fromkeys(COUNTER_KEYS, 0) | {"wall_s": 0.0}
    resumed_from: list[int] = []  # the checkpoints each later attempt went on from: its wall_s is theirs too
    if start:
        state, meta = _restore_or_explain(run_dir, start, state, meta)
        counters = meta["counters"]
        resumed_from = [*meta.get("resumed_from", []), start]
        log.info(
            "resuming %s from checkpoint %d: %s next",
            run_dir,
            start,
            f"section {start + 1}/{sections}" if start < sections else "the final evaluation",
        )

    ckpt = checkpoint.RunCheckpointer(run_dir)
    # TensorBoard hides what an interrupted attempt logged after the checkpoint (whose last row has sim_steps
    # == counters["sim_steps"]), as metrics.csv drops those rows. On every start: resume=auto after a kill
    # before the first checkpoint starts over at 0; on an empty tb/ it purges nothing.
    purge = counters["sim_steps"] + 1
    metrics_log = MetricsLog(run_dir, keep_sections_below=start, enabled=primary, purge_step=purge)
    stop.closers.append(metrics_log.close)
    progress = ProgressReporter(
        left_by_phase,
        done=counters["sim_steps"],
        title=f"{cfg.env.name}/{cfg.lowlevel.name}",
        sections=sections,
    )
    final_alpha = jnp.float32(trainer.alpha(1.0))
    final_key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), FINAL_EVAL_STREAM)
    episodes = cfg.budget.eval_episodes
    ahead = _CompiledAhead()
    ppo_shape, pgpe_shape = _abstract(state.ppo), _abstract(state.pgpe)
    pgpe_phases = {}  # a chunk's generations -> the PGPE phase of that length
    if pgpe_left:
        for gens in dict.fromkeys(trainer.pgpe_chunk_sizes):
            pgpe_phases[gens] = ahead.add(
                f"the PGPE phase ({gens} generations a chunk)",
                functools.partial(
                    Trainer.pgpe_phase.lower,
                    trainer,
                    pgpe_shape,
                    ppo_shape,
                    _abstract(final_alpha, False),
                    generations=gens,
                ),
                functools.partial(trainer.pgpe_phase, generations=gens),
            )
    evaluate = ahead.add(
        "the final evaluation",
        lambda: Trainer.evaluate.lower(
            trainer,
            ppo_shape,
            ppo_shape.env_state.ll_params,
            *_abstract((final_alpha, final_key), False),
            episodes,
        ),
        lambda *args: trainer.evaluate(*args, episodes),
    )
    ahead.close()
    t_run = time.perf_counter() - counters["wall_s"]
    log.info(
        "%s: %d sections x %d PPO updates of %d steps (substeps %d)%s: %s simulator steps",
        run_dir.name,
        sections,
        trainer.updates_per_section,
        ppo_batch,
        substeps,
        f", PGPE {cfg.pgpe.generations} generations of {cfg.pgpe.pop_size} individuals x "
        f"{cfg.pgpe.rollouts} rollouts"
        + (f" in chunks of {trainer.pgpe_chunk_sizes}" if len(trainer.pgpe_chunk_sizes) > 1 else "")
        + _sections_without_pgpe(trainer)
        if trainer.trainable
        else "",
        f"{total_sim / 1e6:.1f} M" if total_sim >= 1e6 else f"{total_sim:,}",
    )
    planned = sections * trainer.updates_per_section * ppo_batch * substeps // SUBSTEPS  # high-level steps
    if abs(planned - cfg.budget.hl_steps) > 0.25 * cfg.budget.hl_steps:
        log.warning(
            "budget.hl_steps=%d trains %d high-level steps: whole PPO updates of ppo.num_envs x "
            "ppo.num_steps = %d, at least one a section (%d sections)",
            cfg.budget.hl_steps,
            planned,
            ppo_batch,
            sections,
        )
    diverged = False  # warned of once

    def check_diverged(rows: list[dict], phase: str, section: int) -> None:
        nonlocal diverged
        if not diverged and (keys := _diverged(rows)):
            diverged = True
            log.warning(
                "training has diverged: %s went non-finite in section %d/%d's %s phase (a learning rate or "
                "pgpe.init_stdev too large?); the run goes on, and metrics.csv shows from where (its "
                "section counts from 0)",
                ", ".join(keys),
                section + 1,
                sections,
                phase,
            )

    def report_chunk(phase, section, alpha, metrics, per_row, sim, dt, value_of, compiled=False, **fixed):
        """A jitted chunk's rows into metrics.csv (`_rows` of its metrics, the values `per_row` and the
        `fixed` ones), the divergence check and the progress line, whose return or fitness is
        value_of(rows); compiled: the phase was compiled ahead (`_CompiledAhead`)."""
        base = {
            "phase": phase,
            "section": section,
            "alpha": alpha,
            "steps_per_s": sim / dt,
            "wall_s": time.perf_counter() - t_run,
            "includes_compile": int(progress.includes_compile(phase, sim, compiled)),
            **fixed,
        }
        rows = _rows(metrics, base, per_row)
        metrics_log.write(rows)
        check_diverged(rows, phase, section)
        progress.update(counters["sim_steps"], phase, section, value_of(rows), sim, dt, compiled)
        stop.check()

    with progress:
        for section in range(start, sections):
            stop.check()
            alpha_ppo = trainer.alpha(section / sections)
            env_state = state.ppo.env_state.replace(alpha=jnp.float32(alpha_ppo))
            # Each section starts from the placed layout (its alpha and the low level PGPE left are new
            # arrays), and each chunk hands its state back in it (PPO.state_layout). Without the latter, on
            # a one-device mesh a chunk's state came back as P() where the placed one had P('batch'): the
            # same bytes, another signature, and the second chunk compiled the PPO phase again (H100, ant:
            # 21 s of a 123 s run); placing every chunk instead costs ~10 ms of host time each.
            ppo_state = sharding.place_ppo_state(state.ppo.replace(env_state=env_state), trainer.mesh)
            for chunk in trainer.chunk_sizes:
                t0 = time.perf_counter()
                ppo_state, metrics = trainer.ppo.train_chunk(ppo_state, chunk)
                jax.block_until_ready(ppo_state)
                dt = time.perf_counter() - t0
                sim = chunk * ppo_batch * substeps
                ppo_steps = counters["ppo_steps"] + ppo_batch * (np.arange(chunk) + 1)
                sim_steps = counters["sim_steps"] + ppo_batch * substeps * (np.arange(chunk) + 1)
                counters["ppo_steps"] += chunk * ppo_batch
                counters["ppo_sim_steps"] += sim
                counters["sim_steps"] += sim
                per_row = {
                    "ppo_steps": ppo_steps,
                    "sim_steps": sim_steps,
                    "iteration": int(ppo_state.update_step) - chunk + np.arange(chunk),
                }
                report_chunk("ppo", section, alpha_ppo, metrics, per_row, sim, dt, _chunk_return)
            _fault_injection(f"{section}.ppo")
            pgpe_state = state.pgpe
            if section in trainer.pgpe_sections:
                alpha_pgpe = trainer.alpha((section + 1) / sections)
                per_gen = trainer.pgpe_sim_steps_per_section() // cfg.pgpe.generations
                done_gens = 0
                for gens in trainer.pgpe_chunk_sizes:
                    pgpe_phase = pgpe_phases[gens]
                    t0 = time.perf_counter()
                    # pgpe_state in the layout it was compiled for (on a resume it is the restored one's)
                    pgpe_state = sharding.replicate(pgpe_state, trainer.mesh)
                    pgpe_state, metrics = pgpe_phase(pgpe_state, ppo_state, jnp.float32(alpha_pgpe))
                    jax.block_until_ready(pgpe_state)
                    dt = time.perf_counter() - t0
                    sim = gens * per_gen
                    iteration = section * cfg.pgpe.generations + done_gens + np.arange(gens)
                    sim_steps = counters["sim_steps"] + per_gen * (np.arange(gens) + 1)
                    done_gens += gens
                    counters["pgpe_sim_steps"] += sim
                    counters["sim_steps"] += sim
                    report_chunk(
                        "pgpe",
                        section,
                        alpha_pgpe,
                        metrics,
                        {"sim_steps": sim_steps, "iteration": iteration},
                        sim,
                        dt,
                        lambda rows: rows[-1]["train/pgpe/mean_fitness"],
                        pgpe_phase.compiled_before_first_call(),
                        ppo_steps=counters["ppo_steps"],
                    )
                ll_params = pgpe.flatten_params(ppo_state.env_state.ll_params)[1](pgpe_state.center)
                ppo_state = ppo_state.replace(env_state=ppo_state.env_state.replace(ll_params=ll_params))
            state = TrainState(ppo=ppo_state, pgpe=pgpe_state)
            counters["wall_s"] = time.perf_counter() - t_run
            meta = {
                "section": section + 1,
                "sections": sections,
                "counters": counters,
                "resumed_from": resumed_from,
                "config": to_dict(cfg),
                "alpha_next": trainer.alpha((section + 1) / sections),
            }
            with stop.deferred():  # a Ctrl-C or SIGTERM during the save: raised once it is complete
                _fault_injection(f"{section + 1}.saving")
                ckpt.save(section + 1, sharding.to_host(state), meta)
            _fault_injection(str(section + 1))
            log.info(
                "section %d/%d done: %s sim steps, %.0f s",
                section + 1,
                sections,
                f"{counters['sim_steps']:,}",
                counters["wall_s"],
            )
    ckpt.close()
    metrics_log.close()

    ppo_state = sharding.place_ppo_state(state.ppo, trainer.mesh)  # the layout `evaluate` was compiled for
    result = evaluate(ppo_state, ppo_state.env_state.ll_params, final_alpha, final_key)
    jax.block_until_ready(result)
    stop.check()  # a Ctrl-C dropped during the evaluation: before summary.json marks the run complete
    summary = {
        "env": cfg.env.name,
        "lowlevel": cfg.lowlevel.name,
        "seed": cfg.seed,
        "final_alpha": float(final_alpha),
        "eval/return": float(np.mean(result["return"])),
        "eval/return_std": float(np.std(result["return"])),
        "eval/violations": float(np.mean(result["violations"])),
        "eval/episodes": episodes,
        "resumed_from": resumed_from,
        **counters,
    }
    if primary:
        plot_learning_curves(
            run_dir / "metrics.csv",
            run_dir / "curves.png",
            f"{cfg.env.name} / {cfg.lowlevel.name}",
            cfg.env.episode_sim_steps,
        )
        # last: resume=auto reads it as "complete"
        checkpoint.write_json(run_dir / checkpoint.SUMMARY_FILE, summary)
    if not np.isfinite(summary["eval/return"]):
        log.warning(
            "the final evaluation's return is %s: its policies produce non-finite rewards (see the losses "
            "and train/nan_resets in metrics.csv)",
            summary["eval/return"],
        )
    log.info(
        "done: eval return %.3f +- %.3f over %d episodes (alpha %.2f); %s",
        summary["eval/return"],
        summary["eval/return_std"],
        episodes,
        float(final_alpha),
        run_dir,
    )
    return summary

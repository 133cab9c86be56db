"""`evoctl eval`: the evaluation protocol of SPEC §6 (the paper's Appendix H) over finished runs.

Each run's latest complete checkpoint is restored (both policies, and the config from the checkpoint's own
meta), and `episodes` whole episodes are run as one jitted, vmapped batch, the high level at its mean action.
Every run uses the same episode keys, split from `eval_root_key(seed)`, so methods meet the same start
states. The random reference (a uniformly random normalized torque at every simulator step) uses those
keys too and is cached in the output directory. `scores.py` does the arithmetic; this module finds,
restores, rolls out and writes. A run that cannot be read is reported by name and skipped: one bad
checkpoint does not lose a sweep.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from evoctl import checkpoint, scores
from evoctl.algos.configs import PPOConfig
from evoctl.catalog import LOWLEVEL_OPTIONS
from evoctl.checkpoint import brief_error
from evoctl.config import (
    ANNEAL_OPTION_READERS,
    BudgetConfig,
    EnvConfig,
    TrainConfig,
    flat_keys,
    to_dict,
    to_train_config,
    upgrade_saved_config,
)
from evoctl.envs import EvoEnv, make_env, make_options
from evoctl.envs.bilevel import freeze_after_end
from evoctl.episode_cache import EpisodeCache, environment_fingerprint
from evoctl.eval_args import LOG_FILE, OUTPUT_FILES, RANDOM_CACHE_FILE, EvalArgs, prepare
from evoctl.plots import plot_scores, plot_training_curves
from evoctl.train import Trainer, TrainState, environment_info, load_saved_config, restore_train_state

log = logging.getLogger("evoctl.eval")


class RunError(Exception):
    """One run that cannot be evaluated; the message says why and the others go on."""


def method_name(cfg: TrainConfig) -> str:
    """The low level's name; an EvoControl variant with a non-linear anneal, or one that ends before training
    does, adds it: `mlp[none]`, `mlp[fixed=0.5]`, `mlp[step=4]`, `mlp[end=0.875]`, `mlp[cosine,end=0.875]`.
    The baselines run at alpha = 1 whatever the schedule: left out. The name is all that tells anneals apart
    (`_training_keys` leaves them out), so a number is written in full where 6 digits would merge two:
    `mlp[fixed=0.5000001]`."""
    name, anneal = cfg.lowlevel.name, cfg.anneal
    if not scores.is_evocontrol(name):
        return name
    parts = []
    if anneal.schedule != "linear":
        detail = {"fixed": f"={_in_full(anneal.value)}", "step": f"={anneal.steps}"}.get(anneal.schedule, "")
        parts.append(f"{anneal.schedule}{detail}")
    if anneal.end != 1 and anneal.schedule in ANNEAL_OPTION_READERS["end"]:
        parts.append(f"end={_in_full(anneal.end)}")
    return f"{name}[{','.join(parts)}]" if parts else name


def _in_full(number: float) -> str:
    """`number` in 6 digits where they give it back exactly, else in full."""
    short = f"{number:g}"
    return short if float(short) == number else repr(float(number))


def _changed_options(cfg: EnvConfig) -> dict[str, Any]:
    """The options `cfg` sets away from its env's registered defaults (an option set to its default is the
    default), in field order."""
    options, defaults = make_options(cfg.name, **cfg.overrides), make_options(cfg.name)
    return {
        field.name: getattr(options, field.name)
        for field in dataclasses.fields(options)
        if getattr(options, field.name) != getattr(defaults, field.name)
    }


def env_options(env_cfg: EnvConfig) -> str:
    """The options set away from the env's defaults as canonical JSON: with the env's name, what tells tasks
    apart, in the random reference's cache key and a training's identity (as `env_label` does the rows)."""
    return json.dumps(_changed_options(env_cfg), sort_keys=True)


def env_label(cfg: EnvConfig) -> str:
    """The table's row of an env config: its name, with the options it sets away from the env's defaults
    (`evoctl envs`; another task: `reacher1d{episode_sim_steps=500}`), as method variants are named. It
    does not depend on the other runs evaluated, so a `reference=` CSV's rows match the same task in another
    call, and an option set to its default is the default."""
    changed = [f"{name}={value}" for name, value in _changed_options(cfg).items()]  # str: exact
    return f"{cfg.name}{{{','.join(changed)}}}" if changed else cfg.name


# Config fields that do not change what a checkpoint's policies do: evaluation resets them, so runs that
# differ only there share one compiled `evaluate` (`devices` only shards training).
RUN_ONLY_FIELDS = {"seed": 0, "resume": None, "devices": None}
# Budget keys that do not change what a run trains, so not a variant: the length of the run's own final
# evaluation (summary.json), and how its PPO updates and PGPE generations are split between progress reports
# (the same updates and generations, bit for bit: tests/test_evocontrol.py).
UNTRAINED_BUDGET_KEYS = {
    "eval_episodes": BudgetConfig.eval_episodes,
    "ppo_chunks": BudgetConfig.ppo_chunks,
    "pgpe_chunks": BudgetConfig.pgpe_chunks,
}
# PPO keys of the same kind: how the PPO rollouts' bi-level step is compiled (its last bits only)
UNTRAINED_PPO_KEYS = {"substep_unroll": PPOConfig.substep_unroll, "lean_carry": PPOConfig.lean_carry}


def evaluation_trainer(cfg: TrainConfig) -> tuple[Trainer, TrainState]:
    """The Trainer for evaluating a run of `cfg`, shared (with its compiled `evaluate`) by all runs that
    differ only in their seed; and the abstract TrainState (`jax.eval_shape`) their checkpoints fill."""
    key = _evaluation_config(cfg)
    if key not in _HELD:
        if len(_HELD) >= HELD_CONFIGS:
            release_compiled()
        trainer = Trainer(key)
        trainer.ppo  # noqa: B018 -- build the cached env, controller and PPO outside the trace below
        _HELD[key] = trainer, jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    return _HELD[key]


def _evaluation_config(cfg: TrainConfig) -> TrainConfig:
    """`cfg` but for what its evaluation does not depend on (RUN_ONLY_FIELDS, UNTRAINED_BUDGET_KEYS,
    UNTRAINED_PPO_KEYS): the key of the evaluation trainer its runs share."""
    independent = {k: v for k, v in RUN_ONLY_FIELDS.items() if k in {f.name for f in dataclasses.fields(cfg)}}
    budget = dataclasses.replace(cfg.budget, **UNTRAINED_BUDGET_KEYS)
    ppo = dataclasses.replace(cfg.ppo, **UNTRAINED_PPO_KEYS)
    return dataclasses.replace(cfg, budget=budget, ppo=ppo, **independent)


def _evaluation_order(run_dirs: list[Path]) -> list[Path]:
    """run_dirs with the runs of one evaluation config together, the configs in the order of their first
    run, each config's runs in their order (sorted by path: a sweep's `mlp-seed0`, `mlp-seed0+<variant>`,
    `mlp-seed1`... interleave variants), so no more than one config at a time needs its compiled code
    (HELD_CONFIGS). The config is each run's config.yaml; a run whose config.yaml does not read keeps a
    place of its own (its restore says what is wrong)."""
    groups: dict[object, list[Path]] = {}
    for run_dir in run_dirs:
        try:
            key: object = _evaluation_config(load_saved_config(run_dir)[0])
        except Exception:
            key = run_dir
        groups.setdefault(key, []).append(run_dir)
    return [run_dir for members in groups.values() for run_dir in members]


# The evaluation trainers built so far, by config, with their compiled `evaluate`. At most HELD_CONFIGS
# are held: XLA:CPU maps each executable's code into memory of its own (about 420 mappings a config on
# reacher1d), and a Table 3 evaluation in one process (scripts/reproduce_table3.sh: 14 envs x 10 methods)
# would hold some 59,000 at reacher1d's size, near Linux's vm.max_map_count (65,530), where a process dies
# mid-way (as a sweep did: cli._release_compiled). `_evaluation_order` puts a config's runs together, so a
# release costs no compilation twice.
HELD_CONFIGS = 8
_HELD: dict[TrainConfig, tuple[Trainer, TrainState]] = {}


def release_compiled() -> None:
    """Drops the held evaluation trainers and every compiled executable of the process (jax's caches hold
    each trainer through its jitted methods' static `self`)."""
    _HELD.clear()
    jax.clear_caches()
    gc.collect()


@dataclasses.dataclass(frozen=True)
class RestoredRun:
    run_dir: Path
    step: int
    cfg: TrainConfig
    state: TrainState | None  # None until `with_state` (a checkpoint whose rollouts are cached needs none)
    finished: bool
    meta: dict = dataclasses.field(repr=False, default_factory=dict)
    chosen: bool = False  # step was asked for (checkpoint=), not the latest


def _fill_empty(template_leaf):
    """Orbax stores no zero-size leaves; `restore` hands back the abstract template's for them."""
    if isinstance(template_leaf, jax.ShapeDtypeStruct):
        return np.zeros(template_leaf.shape, template_leaf.dtype)
    return template_leaf


def _other_checkpoint_hint(run_dir: Path, step: int, chosen: bool) -> str:
    """Where a damaged checkpoint can be gone back from (evaluation never picks an older one itself: the
    table would mix training lengths without saying so). chosen: `step` was asked for by checkpoint=, so
    moving it aside would not help; another checkpoint= would: the nearest, the earlier where two are."""
    steps = checkpoint.complete_steps(run_dir)
    if chosen:
        others = sorted((s for s in steps if s != step), key=lambda s: (abs(s - step), s))
        if not others:
            return "; it has no other checkpoint"
        return f"; pass checkpoint={others[0]} (every run's) to evaluate its checkpoint {others[0]} instead"
    earlier = [s for s in steps if s < step]
    if not earlier:
        return "; it has no earlier checkpoint"
    where = run_dir / checkpoint.CHECKPOINT_DIR / str(step)
    return (
        f"; move {where} aside to evaluate checkpoint {earlier[-1]} instead (or pass "
        f"checkpoint={earlier[-1]}: every run's)"
    )


def restore_run(run_dir: Path, step: int | None = None, state: bool = True) -> RestoredRun:
    """Checkpoint `step` of `run_dir` (None: its latest complete one): config from its meta, and (`state`)
    the state from its template (`with_state`). Raises RunError saying what is wrong (no such checkpoint,
    unreadable, incompatible config)."""
    try:
        checkpoint.check_checkpoint_dir(run_dir)
    except ValueError as err:
        raise RunError(str(err)) from None
    try:
        steps = checkpoint.complete_steps(run_dir)
    except Exception as err:
        raise RunError(f"cannot list its checkpoints ({brief_error(err)})") from err
    if not steps:
        raise RunError(f"no complete checkpoint under {run_dir / checkpoint.CHECKPOINT_DIR}")
    chosen = step is not None
    if step is None:
        step = steps[-1]
    elif step not in steps:
        raise RunError(f"no complete checkpoint {step} (checkpoint=): it has {', '.join(map(str, steps))}")
    try:
        _, meta = checkpoint.restore(run_dir, step)
    except Exception as err:
        raise RunError(
            f"checkpoint {step} is partial or corrupt: its meta does not read ({brief_error(err)})"
            f"{_other_checkpoint_hint(run_dir, step, chosen)}"
        ) from err
    try:
        checkpoint.check_format(meta)
    except ValueError as err:
        raise RunError(f"checkpoint {step} was {err}") from None
    try:
        cfg = to_train_config(upgrade_saved_config(meta["config"]))
    except Exception as err:
        raise RunError(f"checkpoint {step} has an incompatible config ({brief_error(err)})") from err
    run = RestoredRun(run_dir, step, cfg, None, step >= cfg.budget.sections, meta, chosen)
    return with_state(run) if state else run


def with_state(run: RestoredRun) -> RestoredRun:
    """`run` with its checkpoint's state, restored into its config's template. Raises RunError."""
    try:
        _, template = evaluation_trainer(run.cfg)
    except Exception as err:
        raise RunError(f"checkpoint {run.step} has an incompatible config ({brief_error(err)})") from err
    try:
        state, _ = restore_train_state(run.run_dir, run.step, template, run.meta)
    except Exception as err:
        gc.collect()  # let the other failed reads of this checkpoint report (muted) now
        raise RunError(
            f"checkpoint {run.step} is partial or corrupt, or does not match its config ({brief_error(err)})"
            f"{_other_checkpoint_hint(run.run_dir, run.step, run.chosen)}"
        ) from err
    return dataclasses.replace(run, state=jax.tree.map(_fill_empty, state))


def evaluate_run(run: RestoredRun, episodes: int, seed: int) -> pd.DataFrame:
    """`episodes` rollouts of the run's two policies, one jitted vmapped batch: rows of EPISODE_COLUMNS.

    alpha is the one the low level was last optimized for, alpha(step / sections): the final alpha
    alpha(1) for a finished run.
    """
    trainer, _ = evaluation_trainer(run.cfg)
    alpha = jnp.float32(trainer.alpha(run.step / run.cfg.budget.sections))
    ppo_state = run.state.ppo
    result = trainer.evaluate(ppo_state, ppo_state.env_state.ll_params, alpha, eval_root_key(seed), episodes)
    result = jax.device_get(result)
    return pd.DataFrame(
        {
            "env": run.cfg.env.name,
            "method": method_name(run.cfg),
            "seed": run.cfg.seed,
            "run_dir": str(run.run_dir),
            "checkpoint_step": run.step,
            "budget_sections": run.cfg.budget.sections,
            "budget_hl_steps": run.cfg.budget.hl_steps,
            "episode": np.arange(episodes),
            "return": np.asarray(result["return"], np.float64),
            "violations": np.asarray(result["violations"], np.float64),
        },
        columns=list(scores.EPISODE_COLUMNS),
    )


# fold_in tags that give each use of a key its own stream. With threefry's partitionable mode (jax's
# default) fold_in(key, i) equals split(key, n)[i], so a small tag could repeat bits the same key's
# consumers already take (Brax's reset splits its key into 3).
EVAL_STREAM = 0x45564C  # the evaluation's episode keys, apart from PRNGKey(seed)'s training uses
RANDOM_TORQUE_STREAM = 0x524E44  # the random reference's torques, apart from the episode's reset


def eval_root_key(seed: int) -> jax.Array:
    """The key the evaluation's episode keys are split from (`Trainer.evaluate` splits it)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM)


def episode_keys(seed: int, episodes: int) -> jax.Array:
    """[episodes, 2]: the evaluation's episode keys, the same for every run and the random reference."""
    return jax.random.split(eval_root_key(seed), episodes)


def make_random_rollout(env: EvoEnv):
    """keys [E, 2] -> {"return": [E], "violations": [E]}: per key one episode of `episode_sim_steps`
    simulator steps, each a uniformly random normalized torque [action_size] in [-1, 1]. The start state is
    `env.reset(key)`, as in `rollout_returns`, so the reference meets the trained policies' start states;
    after a termination what is read is held and adds no reward, like the bi-level step (freeze_after_end)."""
    steps, size = env.episode_sim_steps, env.action_size

    def episode(key):
        sim = env.reset(key)
        key_torques = jax.random.fold_in(key, RANDOM_TORQUE_STREAM)
        torques = jax.random.uniform(key_torques, (steps, size), minval=-1.0, maxval=1.0)

        def sim_step(carry, torque):
            sim, total, alive = carry
            stepped, live = env.step(sim, torque), alive > 0
            total = total + jnp.where(live, stepped.reward, 0.0)
            return (freeze_after_end(live, stepped, sim), total, alive * (1.0 - stepped.done)), None

        (sim, total, _), _ = jax.lax.scan(sim_step, (sim, jnp.zeros(()), 1.0 - sim.done), torques)
        return {"return": total, "violations": sim.metrics.get("violations", jnp.zeros(()))}

    return jax.jit(jax.vmap(episode))


def compute_random_return(env_cfg: EnvConfig, seed: int, episodes: int) -> tuple[float, int]:
    """J_random: the mean return of the random reference over the evaluation's episode keys, and how many
    episodes went non-finite (left out of the mean)."""
    env = make_env(env_cfg.name, **env_cfg.overrides)
    keys = episode_keys(seed, episodes)
    returns = np.asarray(jax.device_get(make_random_rollout(env)(keys)["return"]), np.float64)
    finite = np.isfinite(returns)
    return (float(returns[finite].mean()) if finite.any() else math.nan), int((~finite).sum())


def random_references(env_cfgs: dict[str, EnvConfig], args: EvalArgs, progress) -> dict[str, float]:
    """J_random per env row (`env_label`), from out/random_reference.csv where env, options, seed, episodes
    and environment (this process's code, packages, devices and settings) match, else computed and added."""
    path = args.out / RANDOM_CACHE_FILE
    cache = scores.read_random_cache(path)
    environment = environment_fingerprint()
    references = {}
    task = progress.add_task("random reference", total=len(env_cfgs), status="")
    for name, env_cfg in sorted(env_cfgs.items()):
        options = env_options(env_cfg)
        cached = scores.lookup_random(cache, env_cfg.name, options, args.seed, args.episodes, environment)
        if cached is not None:
            references[name] = cached
            log.info("random reference %s: J_random = %.4f (cached in %s)", name, cached, path)
        else:
            t0 = time.perf_counter()
            references[name], bad = compute_random_return(env_cfg, args.seed, args.episodes)
            if bad:
                log.warning(
                    "random reference %s: %d of %d episodes went NaN, left out", name, bad, args.episodes
                )
            cache = scores.add_random(
                cache, env_cfg.name, options, args.seed, args.episodes, environment, references[name]
            )
            try:
                checkpoint.write_csv(path, cache)  # atomic: a kill never leaves a J_random cut short
            except OSError as err:  # the evaluation goes on: the cache only saves the next call's rollouts
                log.warning("random reference: cannot cache it in %s (%s)", path, err.strerror or err)
            log.info(
                "random reference %s: J_random = %.4f over %d episodes (%.1f s)",
                name,
                references[name],
                args.episodes,
                time.perf_counter() - t0,
            )
        progress.update(task, advance=1, status=name)
    return references


@contextlib.contextmanager
def _reporting(out: Path):
    """Log lines to stderr (through rich's console while its live bar runs) and out/eval.log, and the bar
    itself, shown only on a terminal."""
    from rich.console import Console
    from rich.highlighter import NullHighlighter
    from rich.logging import RichHandler
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    tty = sys.stderr.isatty()
    console = Console(stderr=True)
    if tty:
        stream = RichHandler(
            console=console, show_time=False, show_path=False, markup=False, highlighter=NullHighlighter()
        )
    else:
        stream = logging.StreamHandler(sys.stderr)
        stream.setFormatter(logging.Formatter("evoctl eval: %(message)s"))
    try:
        logfile = logging.FileHandler(out / LOG_FILE, mode="w")
    except OSError as err:  # out not writable
        raise SystemExit(f"evoctl eval: cannot write {out / LOG_FILE} ({err.strerror or err})") from None
    logfile.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    absl = logging.getLogger("absl")
    absl_level = absl.level
    absl.setLevel(logging.ERROR)  # Orbax warns on every read-only CheckpointManager
    log.setLevel(logging.INFO)
    log.propagate = False
    log.addHandler(stream)
    log.addHandler(logfile)
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        disable=not tty,
    )
    try:
        with progress:
            yield progress
    finally:
        for handler in (stream, logfile):
            log.removeHandler(handler)
            handler.close()
        absl.setLevel(absl_level)


def evaluate_runs(
    run_dirs: list[Path], args: EvalArgs, progress
) -> tuple[pd.DataFrame, dict[str, EnvConfig], list[str], dict[str, dict]]:
    """Restores and evaluates every run. Returns the episode rows of the evaluated ones (`env`: the env's
    row, `env_label`), the env config of each row (J_random's), a line per skipped run and the keys of
    each variant label (`variant_configs`)."""
    frames, skipped, evaluated = [], [], []
    # One training counts once: per _training_identity, the run scored for it, the one trained furthest
    # (the first by path on a tie; run_dirs are sorted). A copy trained no further than it is skipped
    # before its rollouts; one that a later copy outdid is dropped at the end. Two copies of one run would
    # count as two seeds and narrow the CI with the same episodes.
    trained: dict[tuple, tuple[Path, int]] = {}
    cache = EpisodeCache(args.out)
    task = progress.add_task("checkpoints", total=len(run_dirs), status="")
    for i, run_dir in enumerate(_evaluation_order(run_dirs), 1):
        progress.update(task, status=run_dir.name)
        t0 = time.perf_counter()
        try:
            run = restore_run(run_dir, args.checkpoint, state=False)
            identity = _training_identity(run.cfg)
            same = trained.get(identity)
            if same is not None and same[1] >= run.step:
                skipped.append(_repeated(run_dir, run.step, *same))
                log.warning("[%d/%d] skipped %s", i, len(run_dirs), skipped[-1])
                progress.update(task, advance=1)
                continue
            key = cache.key(run_dir, run.step, args.episodes, args.seed)
            frame = cache.get(key, run_dir, args.episodes)
            if frame is None:
                run = with_state(run)
                try:
                    frame = evaluate_run(run, args.episodes, args.seed)
                except Exception as err:
                    why = brief_error(err)
                    raise RunError(f"evaluation of checkpoint {run.step} failed ({why})") from err
                cache.put(key, frame)
                took = f"{time.perf_counter() - t0:.1f} s"
            else:
                took = f"cached in {cache.path}"
        except RunError as err:
            skipped.append(f"{run_dir}: {err}")
            log.warning("[%d/%d] skipped %s", i, len(run_dirs), skipped[-1])
            progress.update(task, advance=1)
            continue
        frames.append(frame)
        evaluated.append((run_dir, run.cfg, run.step))
        trained[identity] = (run_dir, run.step)
        what = (env_label(run.cfg.env), method_name(run.cfg), run.cfg.seed)
        returns = frame["return"].to_numpy()
        finite = np.isfinite(returns)
        if not finite.all():
            log.warning(
                "%s: %d of %d episodes went NaN, left out of the means",
                run_dir,
                (~finite).sum(),
                len(returns),
            )
        log.info(
            "[%d/%d] %s/%s seed %d, checkpoint %d%s: return %s (%s) %s",
            i,
            len(run_dirs),
            *what,
            run.step,
            "" if run.finished else f" of {run.cfg.budget.sections} (unfinished run)",
            _describe_returns(returns[finite]),
            took,
            run_dir,
        )
        progress.update(task, advance=1)
    release_compiled()  # the random references compile rollouts of their own
    kept = {run_dir for run_dir, _ in trained.values()}
    for run_dir, cfg, step in evaluated:
        if run_dir not in kept:  # outdone by a copy trained further, evaluated after it
            skipped.append(_repeated(run_dir, step, *trained[_training_identity(cfg)]))
            log.warning("skipped %s", skipped[-1])
    labels = method_labels([(run_dir, cfg) for run_dir, cfg, _ in evaluated])
    env_cfgs = {env_label(cfg.env): cfg.env for run_dir, cfg, _ in evaluated if run_dir in kept}
    frames = [
        frame.assign(env=env_label(cfg.env), method=labels[run_dir])
        for frame, (run_dir, cfg, _) in zip(frames, evaluated, strict=True)
        if run_dir in kept
    ]
    episodes = (
        pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(scores.EPISODE_COLUMNS))
    )
    variants = variant_configs([(run_dir, cfg) for run_dir, cfg, _ in evaluated if run_dir in kept], labels)
    return episodes, env_cfgs, skipped, variants


def variant_configs(runs: list[tuple[Path, TrainConfig]], labels: dict[Path, str]) -> dict[str, dict]:
    """Per variant label (`mlp{pgpe.generations=8}`), every key in which the runs of its method differ, with
    its value: a label names only the fewest keys that tell them apart (eval.json's `method_configs`)."""
    variants = {}
    for members in _method_groups(runs).values():
        keys = sorted({k for _, flat in members for k in flat})
        differ = [k for k in keys if len({repr(flat.get(k)) for _, flat in members}) > 1]
        for run_dir, flat in members:
            if differ:
                variants[labels[run_dir]] = {k: flat.get(k) for k in differ}
    return dict(sorted(variants.items()))


def _method_groups(runs: list[tuple[Path, TrainConfig]]) -> dict[str, list[tuple[Path, dict]]]:
    """The runs by `method_name`, each with its `_training_keys`."""
    groups: dict[str, list[tuple[Path, dict]]] = {}
    for run_dir, cfg in runs:
        groups.setdefault(method_name(cfg), []).append((run_dir, _training_keys(cfg)))
    return groups


def _training_keys(cfg: TrainConfig) -> dict[str, object]:
    """The config keys, dotted, that can tell two runs of one method apart in the table: all but those that
    do not change what a run trains (RUN_ONLY_FIELDS, UNTRAINED_BUDGET_KEYS, UNTRAINED_PPO_KEYS), the env's
    (rows, not columns), the anneal's (`method_name` has what of it matters) and, for a low level PGPE does
    not train, PGPE's."""
    from evoctl.controllers import CONTROLLERS

    controller = CONTROLLERS[cfg.lowlevel.name].func  # a partial of the controller class
    unread = ("env.", "anneal.") + (() if controller.trainable else ("pgpe.",))
    untrained = {*RUN_ONLY_FIELDS, *(f"budget.{name}" for name in UNTRAINED_BUDGET_KEYS)}
    untrained |= {f"ppo.{name}" for name in UNTRAINED_PPO_KEYS}
    # a low-level option left unset trains its controller's own default, as one set to it does (as an env's
    # option does): both read as that default, `[64, 64]`, or `default` where it is per joint (max_delta)
    defaults = {f.name: f.default for f in dataclasses.fields(controller)}
    keys = flat_keys(to_dict(cfg))
    for option in LOWLEVEL_OPTIONS[cfg.lowlevel.name]:
        value = cfg.lowlevel.overrides.get(option, defaults[option])
        value = defaults[option] if value == defaults[option] else value  # 2 and 2.0: one training
        keys[f"lowlevel.{option}"] = (
            "default" if value is None else list(value) if type(value) is tuple else value
        )
    return {k: v for k, v in keys.items() if k not in untrained and not k.startswith(unread)}


def method_labels(runs: list[tuple[Path, TrainConfig]]) -> dict[Path, str]:
    """Each run's method in the outputs: `method_name`, and where runs of that method (on any env) differ in
    what they train (`_training_keys`), a few of the keys that differ, enough to tell them apart
    (`_telling_keys`): `mlp{pgpe.generations=2}`, `pd{budget.name=smoke}`. So an ablation sweep's variants
    are scored apart, never pooled as seeds of one method, and a method is one column of the table across
    its envs."""
    labels = {}
    for method, members in _method_groups(runs).items():
        keys = sorted({k for _, flat in members for k in flat})
        differ = _telling_keys(keys, [flat for _, flat in members])
        for run_dir, flat in members:
            detail = ",".join(f"{k}={flat.get(k)}" for k in differ)
            labels[run_dir] = f"{method}{{{detail}}}" if differ else method
    return labels


def _telling_keys(keys: list[str], flats: list[dict]) -> list[str]:
    """The keys, of `keys`, that label the configs `flats` apart: chosen greedily, each time the one that
    tells the most of them apart (on a tie a preset's name, `budget.name`, before the values it sets, then
    the first by name), until every two different configs differ in one. Runs of two budgets then read
    `{budget.name=small}`, not every number the budgets set."""
    value = lambda flat, key: repr(flat.get(key))
    distinct = {tuple(value(flat, k) for k in keys): flat for flat in flats}.values()
    chosen: list[str] = []
    told = lambda ks: len({tuple(value(flat, k) for k in ks) for flat in distinct})
    while told(chosen) < len(distinct):
        rest = [k for k in keys if k not in chosen]
        chosen.append(max(rest, key=lambda k: (told([*chosen, k]), k.endswith(".name"), -rest.index(k))))
    return sorted(chosen)


def _training_identity(cfg: TrainConfig) -> tuple:
    """What makes two runs the same training: env and its options, method, the keys that tell configs
    apart (`_training_keys`, so the same method label: `method_labels`) and seed."""
    keys = tuple(sorted((k, repr(v)) for k, v in _training_keys(cfg).items()))
    return cfg.env.name, env_options(cfg.env), method_name(cfg), keys, cfg.seed


def _describe_returns(returns: np.ndarray) -> str:
    """`mean (std s) over n episodes` of the finite returns: the spread of the episodes, not a CI (eval's
    summary.csv has those); no std for a single episode, whose spread is unknown rather than 0."""
    n = returns.size
    if n == 0:
        return "n/a (no finite episode)"
    if n == 1:
        return f"{returns[0]:.3f} over 1 episode"
    return f"{returns.mean():.3f} (std {returns.std():.3f}) over {n} episodes"


def _repeated(run_dir: Path, step: int, other: Path, other_step: int) -> str:
    return (
        f"{run_dir}: the same config and seed as {other} (checkpoint {other_step}; this one's: {step}), "
        "which is scored instead"
    )


def _origin_of(record: dict) -> dict:
    """`episodes`, `seed` and `checkpoint` (None: each run's latest; absent from an eval.json written
    before checkpoint= was) of an eval.json's args or of the reference_origin it recorded."""
    chosen = record.get("checkpoint")
    return {
        "episodes": int(record["episodes"]),
        "seed": int(record["seed"]),
        "checkpoint": None if chosen is None else int(chosen),
    }


def reference_origin(reference: Path) -> dict | None:
    """The `episodes`, `seed` and `checkpoint` the references of the `reference=` CSV were measured over,
    where it is an earlier summary.csv whose eval.json is beside it (and names that directory as its out):
    that evaluation's, or, if it took its references from a `reference=` itself, the origin it recorded.
    None where unknown."""
    try:
        record = json.loads((reference.parent / "eval.json").read_text())
        wrote = (Path(record["cwd"]) / record["args"]["out"]).resolve()
        if record["args"].get("reference") is not None:  # its references were not its own
            chained = record.get("reference_origin")
            origin = _origin_of(chained) if chained else None
        else:
            origin = _origin_of(record["args"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return origin if wrote == reference.parent.resolve() and reference.name == "summary.csv" else None


def write_outputs(
    episodes: pd.DataFrame,
    summary: pd.DataFrame,
    args: EvalArgs,
    not_evaluated: list[str],
    origin: dict | None = None,
    variants: dict[str, dict] | None = None,
    mismatched: pd.DataFrame | None = None,
) -> list[str]:
    """Writes OUTPUT_FILES into args.out; returns those written (the curves' figures need metrics.csv).
    not_evaluated: a line per run found but not scored, for eval.json; origin: `reference_origin` of
    args.reference; variants: `variant_configs`; mismatched: `scores.mismatched_budgets` (None with a
    reference=, whose J_best's budget is not seen)."""
    episodes = episodes.sort_values(["env", "method", "seed", "run_dir", "episode"], kind="stable")
    checkpoint.write_csv(args.out / "episodes.csv", episodes)
    checkpoint.write_csv(args.out / "summary.csv", summary)
    aggregate = scores.aggregate_scores(summary, episodes)
    checkpoint.write_csv(args.out / "aggregate.csv", aggregate)
    differences = scores.compute_differences(episodes, summary)
    checkpoint.write_csv(args.out / "differences.csv", differences)
    at = "" if args.checkpoint is None else f", checkpoint {args.checkpoint} of each run"
    title = f"Normalized evaluation scores R ({args.episodes} episodes per checkpoint, seed={args.seed}{at})"
    table = scores.format_table(summary, title, args.reference, origin, differences, aggregate, args.episodes)
    hidden = {
        label: keys for label, keys in (variants or {}).items() if any(f"{k}=" not in label for k in keys)
    }
    if hidden:  # a label names fewer keys than its runs differ in
        every = "; ".join(
            f"{label}: {', '.join(f'{k}={v}' for k, v in keys.items())}" for label, keys in hidden.items()
        )
        table = (
            f"{table.rstrip()}\n\nA variant's label names the fewest keys that tell its method's runs apart; "
            f"they differ in more (eval.json's `method_configs`): {every}.\n"
        )
    if mismatched is not None and (note := budget_note(mismatched)):
        table = f"{table.rstrip()}\n\n{note}\n"
    checkpoint.write_text(args.out / "table.md", table)
    plot_scores(summary, args.out / "scores.png", fixed_references=args.reference is not None)
    curves = scores.compute_learning_curves(list(_training_metrics(episodes)))
    checkpoint.write_csv(args.out / "curves.csv", curves)
    written = list(OUTPUT_FILES)
    for name, x in (("curves.png", "ppo_sim_steps"), ("curves_sim_steps.png", "sim_steps")):
        if curves.empty:  # no scored run has its metrics.csv: no stale figure of an earlier call either
            (args.out / name).unlink(missing_ok=True)
            written.remove(name)
        else:
            plot_training_curves(curves, args.out / name, x)
    record = {
        "args": {field.name: getattr(args, field.name) for field in dataclasses.fields(args)},
        "cwd": str(Path.cwd()),  # where the relative paths of args are
        "runs_scored": sorted(episodes["run_dir"].astype(str).unique()),
        "not_evaluated": not_evaluated,
        "method_configs": variants or {},  # per variant label, every key its method's runs differ in
        # EvoControl methods trained for other high-level steps than J_best's baseline (`budget_note`)
        "budget_mismatches": [] if mismatched is None else mismatched.to_dict("records"),
        "reference_origin": origin,  # episodes, seed, checkpoint of the eval that wrote args.reference
        "environment": environment_info(),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    checkpoint.write_json(args.out / "eval.json", record)
    return written


def budget_note(mismatched: pd.DataFrame) -> str:
    """What `scores.mismatched_budgets` found, as one line for the log and table.md ("" where nothing)."""
    if mismatched.empty:
        return ""
    each = "; ".join(
        f"{row.env}: {row.method} for {row.hl_steps}, J_best's {row.baseline} for {row.baseline_hl_steps}"
        for row in mismatched.itertuples()
    )
    return (
        f"EvoControl trained for other high-level steps (budget.hl_steps) than the baseline that sets "
        f"J_best, so its R compares trainings of unequal length: {each}. Evaluate one budget per call, or "
        f"fix J_best with reference= from an evaluation of baselines of the same budget."
    )


CURVE_METRICS = ("section", "sim_steps", "train/return")  # metrics.csv's numeric columns a curve reads


def _training_metrics(episodes: pd.DataFrame):
    """(env, method, metrics.csv rows up to the scored checkpoint) of every scored run that has them."""
    runs = episodes.drop_duplicates("run_dir")
    for env, method, run_dir, step in runs[["env", "method", "run_dir", "checkpoint_step"]].itertuples(
        index=False
    ):
        path = Path(run_dir) / "metrics.csv"
        try:
            metrics = pd.read_csv(path)
            missing = [c for c in ("phase", *CURVE_METRICS) if c not in metrics.columns]
            if missing:
                raise ValueError(f"no column {', '.join(missing)}")
        except (OSError, ValueError) as err:  # pandas' ParserError and EmptyDataError are ValueErrors
            log.warning("%s: no training curve (%s)", path, brief_error(err))
            continue
        # a damaged row (a torn last line) reads as NaN and drops out, instead of failing every curve
        metrics = metrics.assign(**{c: pd.to_numeric(metrics[c], errors="coerce") for c in CURVE_METRICS})
        yield env, method, metrics[metrics["section"] < step]  # checkpoint N: after sections 0..N-1


def main(argv: Sequence[str]) -> None:
    """`evoctl eval key=value...`: exits non-zero on a bad command line or when no run could be evaluated."""
    if (prepared := prepare(argv)) is not None:
        run(*prepared)


EVAL_LOCK_FILE = ".evoctl-eval.lock"


@contextlib.contextmanager
def _holding(out: Path):
    """An exclusive `flock` on out/.evoctl-eval.lock for the evaluation: two at once into one `out` would
    each rewrite the episode cache from the copy it read, losing the other's rollouts, and leave whichever
    outputs ended last. A second is refused at once; on a filesystem without flock, none is held. The lock
    goes with the process (the file stays: deleting it would race with the next opener)."""
    import fcntl

    try:
        lock = open(out / EVAL_LOCK_FILE, "a+")  # noqa: SIM115 -- closed by the with below
    except OSError as err:
        why = err.strerror or err
        raise SystemExit(f"evoctl eval: cannot write {out / EVAL_LOCK_FILE} ({why})") from None
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SystemExit(
                f"evoctl eval: out={out} is in use by another evoctl eval; wait for it to end, or choose "
                "another out="
            ) from None
        except OSError:  # no flock here (NFS without lockd, Lustre without -o flock): unguarded
            pass
        yield


def run(args: EvalArgs, fixed: pd.DataFrame | None, run_dirs: list[Path], problems: list[str]) -> None:
    """Evaluates the runs of a checked command line (`eval_args.prepare`) into args.out."""
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SystemExit(f"evoctl eval: out={args.out}: cannot create it ({err.strerror or err})") from None
    # Muted to the end of the process: a corrupt checkpoint's abandoned reads print until it exits.
    checkpoint.mute_read_failures()
    with _holding(args.out), _reporting(args.out) as progress:
        log.info(
            "%d run(s), %d episodes each, seed %d%s -> %s",
            len(run_dirs),
            args.episodes,
            args.seed,
            "" if args.checkpoint is None else f", checkpoint {args.checkpoint} of each",
            args.out,
        )
        if args.episodes == 1:
            log.warning(
                "episodes=1: one start state has no spread, so no method gets a pooled CI (the CI over seeds "
                "needs two seeds or more)"
            )
        origin = reference_origin(args.reference) if args.reference is not None else None
        if origin is not None and (origin["episodes"], origin["seed"]) != (args.episodes, args.seed):
            log.warning(
                "reference=%s was measured over %d episodes of seed %d, and this evaluation runs %d of seed "
                "%d: its J_random and J_best come from other start states than these scores (episodes=%d "
                "seed=%d would match them)",
                args.reference,
                origin["episodes"],
                origin["seed"],
                args.episodes,
                args.seed,
                origin["episodes"],
                origin["seed"],
            )
        episodes, env_cfgs, skipped, variants = evaluate_runs(run_dirs, args, progress)
        if episodes.empty:
            kept = [name for name in OUTPUT_FILES if (args.out / name).exists()]
            earlier = f" ({args.out} keeps an earlier evaluation's {', '.join(kept)})" if kept else ""
            raise SystemExit(f"evoctl eval: none of the {len(run_dirs)} run(s) could be evaluated{earlier}")
        method_returns = scores.compute_method_returns(episodes)
        if fixed is None:
            random = random_references(env_cfgs, args, progress)
        else:
            random = {}
            missing = sorted(set(episodes["env"]) - set(fixed["env"]))
            if missing:
                log.warning(
                    "reference=%s has no row for %s: their scores are n/a", args.reference, ", ".join(missing)
                )
            for row in fixed[fixed["env"].isin(episodes["env"])].itertuples():
                empty = [c for c in ("random_return", "best_baseline_return") if math.isnan(getattr(row, c))]
                if empty:
                    log.warning(
                        "reference=%s: the row of %s has no %s: its scores are n/a",
                        args.reference,
                        row.env,
                        " or ".join(empty),
                    )
        references = scores.compute_references(method_returns, random, fixed)
        for env in references.loc[references["best_baseline_return"].isna(), "env"] if fixed is None else ():
            baselines = method_returns[
                (method_returns["env"] == env) & ~method_returns["method"].map(scores.is_evocontrol)
            ]
            why = (
                f"every episode of its baselines ({', '.join(baselines['method'])}) has a non-finite return"
                if len(baselines)
                else "no non-EvoControl method was evaluated"
            )
            log.warning("%s: %s, so J_best and its scores are n/a (reference= can give them)", env, why)
        if fixed is not None:  # J_best is the reference's, but differences.csv compares this call's episodes
            own = scores.compute_best_baselines(method_returns)
            for env in own.loc[own["best_baseline_method"] == "", "env"]:
                log.warning("%s: no baseline in this evaluation, so differences.csv has no row for it", env)
        for ref in scores.reversed_references(references).itertuples():
            level = ref.best_baseline_return == ref.random_return
            log.warning(
                "%s: J_best = %.3f (%s) is %s J_random = %.3f: %s; compare the returns (summary.csv)",
                ref.env,
                ref.best_baseline_return,
                (ref.best_baseline_method or "reference").strip("()"),  # REFERENCE_METHOD has its own
                "equal to" if level else "below",
                ref.random_return,
                "R is undefined there (its scores are n/a)"
                if level
                else "no baseline beats random torques, so R is reversed there (a higher score is a lower "
                "return; train the baselines longer)",
            )
        summary = scores.compute_summary(method_returns, references)
        mismatched = scores.mismatched_budgets(episodes, summary) if fixed is None else None
        if mismatched is not None and (note := budget_note(mismatched)):
            log.warning("%s", note)
        for weak in scores.uncertain_references(summary).itertuples():
            log.warning(
                "%s: J_best - J_random = %.3g is inside J_best's 95%% CI (± %.3g): R's scale is uncertain "
                "there; evaluate more episodes or seeds",
                weak.env,
                weak.gap,
                weak.half_width,
            )
        try:
            written = write_outputs(episodes, summary, args, problems + skipped, origin, variants, mismatched)
        except OSError as err:  # out made read-only, or full, during the evaluation
            where = err.filename or args.out
            raise SystemExit(f"evoctl eval: cannot write {where} ({err.strerror or err})") from None
        for line in problems + skipped:
            log.warning("not evaluated: %s", line)
        log.info(
            "%d of %d run(s) evaluated%s%s; wrote %s to %s",
            len(run_dirs) - len(skipped),
            len(run_dirs),
            f", {len(skipped)} skipped" if skipped else "",
            f"; {len(problems)} path(s) without a run" if problems else "",
            ", ".join(written),
            args.out,
        )
    print((args.out / "table.md").read_text())

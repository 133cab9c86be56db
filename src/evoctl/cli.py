"""The `evoctl` command: `train` (a Hydra app), `eval`, `envs`.

Hydra owns `train`'s command line (overrides, `-m` multirun, `--cfg job`...). This module is the only
place that sees a DictConfig: it turns it into the frozen `TrainConfig` before any JAX work.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import io
import logging
import os
import re
import shlex
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import NoReturn

USAGE = """usage: evoctl <command> [args]

commands:
  train [overrides]      train a bi-level controller (Hydra: env=ant lowlevel=mlp seed=0, -m for sweeps)
  train resume=<run_dir> continue an interrupted run from its latest checkpoint
  train -m ... resume=auto  relaunch a sweep (same hydra.sweep.dir): unfinished jobs go on, done ones skip
  eval runs=<dirs> ...   evaluate runs into normalized-score CSVs
  envs                   list the registered environments with their sizes and PD gains
  --version              evoctl's version and those of jax, mujoco, brax, evojax, hydra, orbax
"""


def config_dir() -> str:
    """conf/ of the source tree, or the copy packaged into the wheel."""
    packaged = Path(__file__).parent / "conf"
    source = Path(__file__).parents[2] / "conf"
    return str(packaged if packaged.is_dir() else source)


def _train(argv: list[str]) -> None:
    import hydra

    from evoctl.config import register_schemas

    _check_command_form(argv)
    _check_top_level_keys(argv)
    _check_group_choices(argv)
    _check_value_types(argv)
    _check_output_dirs(argv)
    register_schemas()  # before the compositions of --cfg job's checks
    argv = _resume_overrides(argv)
    _check_composed_configs(argv)

    @hydra.main(config_path=config_dir(), config_name="config", version_base="1.3")
    def train_app(cfg):
        from hydra.core.hydra_config import HydraConfig

        from evoctl.config import AUTO_RESUME, check_new_run, to_train_config

        # "Unable to initialize backend 'tpu'" at INFO on every machine without one, before any refusal
        logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
        try:
            try:  # the config's own checks need no JAX: a bad value is refused before it loads
                train_cfg = to_train_config(cfg)
            except ValueError:
                if _valid_but_for_devices(cfg):  # first the count (JAX's), then the batches it splits
                    from evoctl.sharding import make_mesh

                    make_mesh(cfg.devices)
                raise
            from evoctl.rundir import CONFIG_FILE

            # resume=auto in a directory without a run is a fresh run
            new_run = train_cfg.resume is None or (
                train_cfg.resume == AUTO_RESUME
                and not (Path(HydraConfig.get().runtime.output_dir) / CONFIG_FILE).is_file()
            )
            if new_run:
                check_new_run(train_cfg)  # before JAX loads
            from evoctl.sharding import make_mesh, make_train_mesh

            # more devices than this machine has, or batches its devices do not split: say so before any work.
            # A resume's batches are checked in train.py: the saved run's (a complete one needs no devices)
            if new_run:
                make_train_mesh(train_cfg)
            else:
                make_mesh(train_cfg.devices)
        except ValueError as err:
            _discard_unused_run_dir()
            raise SystemExit(f"evoctl train: invalid config: {err}") from None
        enable_compilation_cache()
        from omegaconf import OmegaConf

        from evoctl.train import run_training

        hydra_cfg = HydraConfig.get()
        sweep_dir = hydra_cfg.sweep.dir if hydra_cfg.mode.name == "MULTIRUN" else None
        # a run directory named by the time (the default's ${now:}) is new each time
        timed_run_dir = "${now:" in str(OmegaConf.to_container(hydra_cfg.run, resolve=False).get("dir"))
        if train_cfg.resume == AUTO_RESUME and sweep_dir is None and timed_run_dir:
            logging.getLogger("evoctl.train").warning(
                "resume=auto resumes the run in this job's hydra.run.dir, and this one, named by the time, "
                "is new (%s): this is a fresh run. To go on with a run, give resume=<its directory> (or "
                "resume=auto hydra.run.dir=<its directory>)",
                hydra_cfg.runtime.output_dir,
            )
        stop_line = lambda run_dir, how: _interrupted(run_dir, argv, sweep_dir, how)  # noqa: E731
        try:
            run_training(
                train_cfg, on_locked=lambda run_dir: _save_hydra_files(cfg, run_dir), stop_line=stop_line
            )
        except KeyboardInterrupt as stop:  # a Ctrl-C, or a SIGTERM (train.Terminated)
            from evoctl.train import Terminated, log_to_files

            terminated = isinstance(stop, Terminated)
            how = "terminated (SIGTERM)" if terminated else "interrupted"
            line = stop_line(Path(hydra_cfg.runtime.output_dir), how)
            print(line, file=sys.stderr)
            log_to_files(line)
            _exit_now(143 if terminated else 130)  # the shell's codes for SIGTERM, SIGINT
        finally:
            _release_compiled()

    sys.argv = ["evoctl train", *argv]
    try:
        train_app()
    except BaseException as end:
        train = sys.modules.get("evoctl.train")  # not imported: nothing compiled
        if train is not None and train.compiling_ahead():
            _exit_now(_reported_status(end))
        raise


def _release_compiled() -> None:
    """Drops the run's compiled executables, so that a sweep's jobs (one process under Hydra's basic launcher)
    do not pile them up: on a CPU each holds its own mappings of JIT code, and a sweep of 25 `small` jobs
    exhausted Linux's 65,530 (vm.max_map_count: "LLVM ERROR: Unable to allocate section memory", the
    process killed). The persistent compilation cache keeps the next job's compile short."""
    import gc

    import jax

    from evoctl import train

    if train.compiling_ahead():  # a phase still compiles in its thread: clearing under it is not safe
        logging.getLogger(__name__).debug("a phase still compiles ahead: its job's executables are kept")
        return
    with contextlib.suppress(Exception):  # never in the place of the run's own end
        jax.clear_caches()
        gc.collect()


def _reported_status(end: BaseException) -> int:
    """The exit status Python gives an uncaught `end`, with its message printed as Python would."""
    if not isinstance(end, SystemExit):
        traceback.print_exception(end)
        return 130 if isinstance(end, KeyboardInterrupt) else 1
    if end.code is None or isinstance(end.code, int):
        return end.code or 0
    print(end.code, file=sys.stderr)
    return 1


def _exit_now(status: int) -> NoReturn:
    """Leaves without the interpreter's finalization, once a run has closed its files: that would wait for a
    chunk still running on the device (XLA cannot cancel one: minutes, for a large phase on a CPU), and a
    phase still being compiled ahead would abort it (`train.compiling_ahead`)."""
    logging.shutdown()
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(status)


def _valid_but_for_devices(cfg) -> bool:
    """Whether the config is refused only for its `devices=` count, against the batches it would split."""
    from omegaconf import OmegaConf

    from evoctl.config import to_train_config

    if not isinstance(cfg.get("devices"), int):
        return False
    try:
        to_train_config(OmegaConf.merge(cfg, {"devices": None}))
    except ValueError:
        return False
    return True


HYDRA_FILES_DIR = ".hydra"


def _save_hydra_files(task_cfg, run_dir: Path) -> None:
    """Hydra's record of the job (config.yaml, hydra.yaml, overrides.yaml in .hydra/), written once the job
    holds its directory: conf/config.yaml turns Hydra's own writing off (hydra.output_subdir: null), which
    comes before the task and so would overwrite a running job's record from a second job refused there."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from evoctl.config import AUTO_RESUME

    hydra_cfg = HydraConfig.get()
    if hydra_cfg.output_subdir is not None:  # the user asked Hydra for it: Hydra has written it
        return
    out = run_dir / HYDRA_FILES_DIR
    # resume=<dir> composed the defaults: the run's own record stays (resume=auto composed the run's config)
    if task_cfg.get("resume") not in (None, AUTO_RESUME) and out.is_dir():
        return
    out.mkdir(exist_ok=True)
    for name, node in (
        ("config.yaml", task_cfg),
        ("hydra.yaml", OmegaConf.create({"hydra": hydra_cfg})),
        ("overrides.yaml", hydra_cfg.overrides.task),
    ):
        OmegaConf.save(node, out / name)


def _check_command_form(argv: list[str]) -> None:
    """Forms of the command line Hydra would take and then fail on with a traceback, or follow silently to
    something else than was asked: one line each, saying what works instead."""
    args = _hydra_args(argv)
    if args is None or args.help or args.hydra_help:  # Hydra's usage message, or its help (which wins)
        return
    modes = [name for name, on in (("-m", args.multirun), ("--cfg", args.cfg), ("--info", args.info)) if on]
    if len(modes) > 1:
        hint = "; --cfg job shows one job's config: drop -m and give one value per key" if args.cfg else ""
        both = " and ".join(modes)
        raise SystemExit(f"evoctl train: {both} cannot be combined (Hydra does one of them){hint}")
    if args.package and not args.cfg:
        raise SystemExit(f"evoctl train: -p {args.package} selects what --cfg prints; add --cfg job")
    if args.experimental_rerun:
        raise SystemExit(
            "evoctl train: --experimental-rerun is not supported (evoctl writes a run's .hydra/ itself); "
            "continue a run with resume=<run_dir>, or train its config again with the overrides in "
            "<run_dir>/.hydra/overrides.yaml"
        )
    choices = group_choices()
    # interval() samples: a sweeper plugin's, chosen here or in another config
    sampler = args.config_path or args.config_dir or args.config_name
    sampler = sampler or any(w.lstrip("+").startswith("hydra/sweeper") for w in args.overrides)
    for word in args.overrides:
        key, _, value = word.partition("=")
        if key.startswith("~") and not key.lstrip("~").startswith("hydra"):
            name = key.lstrip("~")
            raise SystemExit(
                f"evoctl train: {word}: every key of evoctl's config is needed, so none can be deleted; "
                f"set it instead ({name}=...; `evoctl train --cfg job` shows the values)"
            )
        group = key.lstrip("+")
        if group in choices and value.strip().startswith("["):
            listed = [o.strip() for o in value.strip()[1:-1].split(",") if o.strip()]
            if not listed:
                options = ", ".join(choices[group])
                raise SystemExit(f"evoctl train: {word}: {group} is needed; the {group} options: {options}")
            if len(listed) > 1:  # [ant] is ant
                raise SystemExit(
                    f"evoctl train: {word}: one {group} per run (a list would merge the options, the last "
                    f"one winning); to sweep them: evoctl train -m {group}={','.join(listed)}"
                )
        if args.multirun and not sampler and re.search(r"(^|[=(,\s])interval\(", value):
            raise SystemExit(
                f"evoctl train: {word}: interval() needs a sweeper plugin that samples (Optuna, Nevergrad: "
                "hydra/sweeper=...); Hydra's basic sweeper takes lists (a,b), range() and glob()"
            )


def _check_top_level_keys(argv: list[str]) -> None:
    """An override of a key the config does not have (`foo=1`, `+foo=1`, `ppo.lerning_rate=1e-4`): one line
    naming the valid ones (and the nearest). Hydra's own message suggests `+foo=1`, which cannot work
    either."""
    from evoctl.config import group_keys, top_level_keys

    if any(arg in ("-sc", "--shell-completion") for arg in argv):  # its words are not overrides
        return
    valid, groups = top_level_keys(), group_keys()
    for arg in argv:
        key = arg.split("=", 1)[0].lstrip("+~")
        if arg.startswith("-") or "=" not in arg or key.startswith("hydra") or "/" in key or "@" in key:
            continue
        top, _, rest = key.partition(".")
        if top not in valid:
            known, name, prefix, where = valid, top, "", "the config's keys"
        elif rest and top in groups:
            known, name, prefix, where = groups[top], rest.split(".", 1)[0], f"{top}.", f"{top} has"
            after = rest.split(".")[1:]
            if after and name in known and not after[0].isdigit():  # ppo.hidden_sizes.0=128: an item
                raise SystemExit(f"evoctl train: {arg}: {top}.{name} is a value, not a group of keys")
        elif rest:
            raise SystemExit(f"evoctl train: {arg}: {top} is a value, not a group of keys")
        else:
            continue
        if name not in known:
            near = difflib.get_close_matches(name, known, n=1)
            hint = f" (did you mean {prefix}{near[0]}?)" if near else ""
            raise SystemExit(f"evoctl train: {arg}: no config key {key!r}{hint}; {where}: {', '.join(known)}")


def group_choices() -> dict[str, list[str]]:
    """conf/'s config groups (env, lowlevel, budget...) and the options of each, from the files there."""
    root = Path(config_dir())
    return {
        group.name: sorted(p.stem for p in group.glob("*.yaml"))
        for group in sorted(root.iterdir())
        if group.is_dir() and group.name != "hydra"
    }


_PLAIN_CHOICE = re.compile(r"[\w.-]+")


def _check_group_choices(argv: list[str]) -> None:
    """`env=foo`: one line naming the group's options (and the nearest), where Hydra prints its whole search
    path. Sweep values (`env=ant,foo`) are checked one by one; Hydra's functions (`glob(...)`) are left to
    it. `null` is refused too, whatever the flags: every group is needed, and Hydra's own refusal is a
    traceback. The options are left to Hydra when the command line names other configs (`--config-dir`,
    `-cp`, `-cn`), extends the search path (`hydra.searchpath`) or, where Hydra's parser refuses it, has a
    flag other than -m: they may not all be in conf/. A search path set in a config file or by a plugin is
    not seen here."""
    args = _hydra_args(argv)
    if args is None:  # Hydra's parser refuses it (overrides on both sides of -m): only -m is known to be safe
        elsewhere = any(a.startswith("-") and a not in ("-m", "--multirun") for a in argv)
    else:
        elsewhere = bool(args.config_path or args.config_dir or args.config_name)
    elsewhere = elsewhere or any(a.lstrip("+").startswith("hydra.searchpath") for a in argv)
    choices = group_choices()
    for arg in argv:
        key, equals, value = arg.partition("=")
        group = key.lstrip("+~")
        if not equals or group not in choices or key.startswith("~"):
            continue
        for option in (o.strip().removesuffix(".yaml") for o in value.split(",")):
            if option in ("null", ""):
                what = "null" if option else "empty"
                raise SystemExit(
                    f"evoctl train: {arg}: {group} is needed (it cannot be {what}); the {group} options: "
                    f"{', '.join(choices[group])}"
                )
            if not elsewhere and _PLAIN_CHOICE.fullmatch(option) and option not in choices[group]:
                near = difflib.get_close_matches(option, choices[group], n=1)
                hint = f" (did you mean {near[0]}?)" if near else ""
                raise SystemExit(
                    f"evoctl train: {arg}: no {group} {option!r}{hint}; the {group} options: "
                    f"{', '.join(choices[group])}"
                )


def _check_value_types(argv: list[str]) -> None:
    """`seed=abc`, `ppo.hidden_sizes=32`, `devices=auto`: one line with OmegaConf's reason, where Hydra prints
    a block naming evoctl's schema classes. Each value of a sweep is checked; a group choice, a `hydra.` key,
    an interpolation and a command line Hydra's grammar refuses are left to Hydra."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf, ValidationError

    from evoctl.config import TrainSchema, check_seed, top_level_keys

    if any(arg in ("-sc", "--shell-completion") for arg in argv):
        return
    parser = OverridesParser.create()
    schema, groups, keys = OmegaConf.structured(TrainSchema), set(group_choices()), set(top_level_keys())
    for word in argv:
        if word.startswith("-") or "=" not in word or word.lstrip("+~").startswith("hydra"):
            continue
        try:  # a word Hydra's grammar refuses (or a sweep this cannot list: interval, glob) is Hydra's
            override = parser.parse_override(word)
            key = override.key_or_group
            if (
                override.is_delete()
                or key in groups
                or key.split(".")[0] not in keys
                or "/" in key
                or "@" in key
            ):
                continue
            values = list(override.sweep_iterator()) if override.is_sweep_override() else [override.value()]
        except Exception:
            continue
        if not values:  # range(0,-3): Hydra would launch no job and exit 0
            raise SystemExit(f"evoctl train: {word}: sweeps no value, so no job would run")
        for value in values:
            if isinstance(value, str) and "${" in value:
                continue
            if key == "seed" and isinstance(value, int):  # every seed of a sweep (`_sweep_jobs` composes one)
                try:
                    check_seed(value)
                except ValueError as err:
                    where = f" (the sweep {word})" if len(values) > 1 else ""
                    raise SystemExit(f"evoctl train: invalid config: {err}{where}") from None
            try:
                OmegaConf.update(schema, key, value, merge=True)
            except ValidationError as err:
                raise SystemExit(f"evoctl train: {word}: {str(err).splitlines()[0]}") from None
            except Exception:  # not a value this check understands: Hydra's to judge
                continue


def _hydra_args(argv: list[str]):
    """The command line as Hydra's own parser reads it (`cfg`, `config_path`, `overrides`...: every form
    argparse takes, `-cjob` and `-cp=DIR` as well), or None where it refuses it: Hydra's to report."""
    from hydra._internal.utils import get_args_parser

    try:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            return get_args_parser().parse_args(argv)  # --help, --version: Hydra prints them
    except SystemExit:
        return None


def _with_overrides(argv: list[str], drop: tuple[str, ...], new: list[str]) -> list[str]:
    """`argv` less the overrides that start with `drop`, and `new` right after its other overrides: Hydra's
    parser takes them as one run of words (`seed=0,1 -m resume=auto` is refused), so not after a flag."""
    args = _hydra_args(argv)
    kept = [a for a in argv if not a.lstrip("+").startswith(drop)]
    others = {o for o in (args.overrides if args is not None else []) if not o.lstrip("+").startswith(drop)}
    at = max((i + 1 for i, a in enumerate(kept) if a in others), default=len(kept))
    return [*kept[:at], *new, *kept[at:]]


# Overrides under which the composition here is not the job's: another search path, environment variables
# Hydra sets before the job (interpolations may read them), another mode
_COMPOSED_ELSEWHERE = ("hydra.searchpath", "hydra.job.env_set", "hydra.mode")


def _check_composed_configs(argv: list[str]) -> None:
    """`--cfg job` prints the composed config without calling the job, and a sweep (`-m`) calls each job in
    turn, so evoctl's own checks of a config's values (ranges, one of, finite, batch splits, a new run's
    rules) would run for a printed config never, and for a sweep's later jobs only after the earlier ones had
    trained (and a refused job ends the sweep). They run here, before JAX loads, on the same composition: the
    config, or each job's, and a config training would refuse is refused with its reason (and, in a sweep, the
    job's overrides) rather than printed or launched. A sweep over `devices` is refused: the count is left
    out of a job's directory name (a resume on another machine finds its run), so its jobs would share one.
    What depends on the machine that trains (the device count, the batches' split over it) is left to it.
    Left to Hydra: `--cfg hydra` and `all`, `resume=<dir>` (its saved config: `_resume_overrides`), another
    config file, search path or environment, a sweep Hydra's basic sweeper does not list, and what does not
    compose or resolve."""
    args = _hydra_args(argv)
    if (
        args is None
        or (args.cfg != "job" if not args.multirun else args.cfg is not None)
        or args.config_path
        or args.config_name
        or args.config_dir
        or any(o.lstrip("+~").startswith(_COMPOSED_ELSEWHERE) for o in args.overrides)
    ):
        return
    resume = [o for o in args.overrides if o.lstrip("+~").startswith("resume=")]
    if resume and (not args.multirun or any(_string_or_null(o) not in (None, "auto") for o in resume)):
        return
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from evoctl.config import check_new_run, to_train_config

    overrides = [o for o in args.overrides if not o.lstrip("+~").startswith("hydra")]
    jobs = _sweep_jobs(overrides) if args.multirun else [overrides]
    if jobs is None:
        return
    try:
        with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
            for job in jobs:
                try:
                    composed = compose(config_name="config", overrides=job)
                    values = OmegaConf.to_container(composed, resolve=True)
                except Exception:  # Hydra's to report, as it would without this check
                    continue
                try:
                    train_cfg = to_train_config(values)
                    if train_cfg.resume is None:  # resume=auto: the job knows whether its run is new
                        check_new_run(train_cfg)
                except ValueError as err:
                    which = f" (the sweep's job {' '.join(job)})" if args.multirun else ""
                    raise SystemExit(f"evoctl train: invalid config{which}: {err}") from None
    except Exception:  # Hydra's to report (a refusal above is a SystemExit, no Exception)
        return


def _sweep_jobs(overrides: list[str]) -> list[list[str]] | None:
    """Each job's overrides, as Hydra's basic sweeper will list them, with a sweep of `seed` cut to its first
    value (a seed makes no config invalid: `_check_value_types` checks each); None for a sweep it cannot
    list (an interval). A sweep over `devices` is refused (`_check_composed_configs`)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception:
        return None
    for override in parsed:
        if override.key_or_group == "devices" and override.is_sweep_override():
            if len(list(override.sweep_iterator())) > 1:
                raise SystemExit(
                    f"evoctl train: {override.input_line}: a sweep over devices would put its jobs in one "
                    "directory (the count is left out of a job's directory name, so that a resume on another "
                    "machine finds its run); run one sweep per count, each with its own hydra.sweep.dir"
                )
    try:
        jobs = [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]
    except Exception:
        return None
    seen, kept = set(), []
    for job in jobs:  # the first job of each set of overrides other than the seed
        rest = tuple(o for o in job if not o.lstrip("+").startswith("seed="))
        if rest not in seen:
            seen.add(rest)
            kept.append(job)
    return kept


# The directory hydra.run.dir= (or hydra.sweep.dir=) named, with its entries, where it was there before this
# process: a refused job's directory among them is the user's, not one Hydra made for it.
_DIRS_AT_START: dict[Path, set[str]] = {}


def _check_output_dirs(argv: list[str]) -> None:
    """`hydra.run.dir=` (or with -m `hydra.sweep.dir=`) at a file, under one, or where no directory can be
    made (no permission, a read-only or special file system): one line, where Hydra's makedirs raises out of
    its launcher. A value with an interpolation (`${now:...}`) is Hydra's."""
    args = _hydra_args(argv)
    if args is None or args.help or args.hydra_help or args.cfg or args.info or args.shell_completion:
        return  # Hydra's refusal, or a mode that makes no directory
    used = "hydra.sweep.dir" if args.multirun else "hydra.run.dir"
    from evoctl.rundir import why_not_creatable

    for arg in argv:
        if arg.lstrip("+").partition("=")[0] != used:
            continue
        if _string_or_null(arg) in ("", None):  # Hydra's reading of it: `=`, `=''`, `=null`
            raise SystemExit(
                f"evoctl train: {arg}: needs a directory (empty or null, Hydra would write the run into the "
                "working directory)"
            )
        if (value := _override_value(arg)) is None:
            continue
        path = Path(value).expanduser().resolve()
        with contextlib.suppress(OSError):  # what was there before Hydra makes anything: not to discard
            _DIRS_AT_START[path] = set(os.listdir(path))
        if (why := why_not_creatable(Path(value))) is not None:
            raise SystemExit(f"evoctl train: {arg}: {why}; choose another dir")


def _interrupted(
    run_dir: Path, argv: list[str], sweep_dir: str | None = None, how: str = "interrupted"
) -> str:
    """A Ctrl-C's or SIGTERM's one line instead of a traceback out of JAX: where the run can go on from. In a
    sweep (`sweep_dir`), the sweep's command relaunched with resume=auto, which also runs the jobs not
    started. how: what stopped it ("interrupted", "terminated (SIGTERM)")."""
    from evoctl.checkpoint import latest_step

    step = latest_step(run_dir)
    done = "before its first checkpoint" if step is None else f"after checkpoint {step}"
    if sweep_dir is None:
        resume = shlex.quote(str(run_dir))
        return f"evoctl train: {how} {done}; go on with: evoctl train resume={resume}"
    sweep = _hydra_quoted(str(Path(sweep_dir).resolve()))
    again = _with_overrides(
        argv, ("resume=", "hydra.sweep.dir="), ["resume=auto", f"hydra.sweep.dir={sweep}"]
    )
    return (
        f"evoctl train: {how} {run_dir} {done}; to go on with the sweep (this job and the ones not "
        f"run yet), relaunch it with resume=auto: evoctl train {shlex.join(again)}"
    )


_STARTED = time.time()


def _cwd_entries() -> tuple[Path | None, set[str]]:
    """The working directory and its entries as this process found them (None, {} where it is gone)."""
    try:
        cwd = Path.cwd()
        return cwd, set(os.listdir(cwd))
    except OSError:
        return None, set()


_CWD_AT_START, _ENTRIES_AT_START = _cwd_entries()  # what a refused job's empty `runs/` was not


SWEEP_RECORD = "multirun.yaml"  # Hydra's record of a sweep, in its hydra.sweep.dir


def _discard_unused_run_dir() -> None:
    """The job's directory, if Hydra made it for this refused config alone (nothing in it but Hydra's
    `.hydra/` and the job's log, all written by this process): a rejected override should not leave a
    run-looking directory behind. In a sweep refused at its first job, Hydra's multirun.yaml too."""
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    if not run_dir.is_dir() or not {p.name for p in run_dir.iterdir()} <= {HYDRA_FILES_DIR, "train.log"}:
        return
    resolved = run_dir.resolve()
    if (
        resolved in _DIRS_AT_START
        or run_dir.name in _DIRS_AT_START.get(resolved.parent, ())  # a sweep's job directory, there before
        or (_CWD_AT_START is not None and resolved == _CWD_AT_START.resolve())
    ):
        return  # the user's directory (empty, or with files older than this process), not Hydra's new one
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    if not all(p.stat().st_mtime >= _STARTED for p in files):  # not all of it this process's
        return
    shutil.rmtree(run_dir, ignore_errors=True)
    if hydra_cfg.mode.name == "MULTIRUN":  # no job of the sweep is left: its record goes too
        record = Path(hydra_cfg.sweep.dir) / SWEEP_RECORD
        with contextlib.suppress(OSError):
            if os.listdir(record.parent) == [SWEEP_RECORD] and record.stat().st_mtime >= _STARTED:
                record.unlink()
    if _CWD_AT_START is None:  # no working directory at the start: nothing to compare the folders with
        return
    # and the folders Hydra made for it (`runs/`), if they are empty and were not there when it started
    for parent in run_dir.resolve().parents:
        try:
            top = parent.relative_to(_CWD_AT_START.resolve()).parts[:1]
        except ValueError:  # outside it
            return
        if not top or top[0] in _ENTRIES_AT_START or any(parent.iterdir()):
            return
        parent.rmdir()


CACHE_ENV = "EVOCTL_COMPILATION_CACHE"


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so the jobs of a sweep after the first skip most compilation.
    `EVOCTL_COMPILATION_CACHE` names the directory (default ~/.cache/evoctl/jax); empty disables it."""
    import jax

    directory = os.environ.get(CACHE_ENV, str(Path.home() / ".cache" / "evoctl" / "jax"))
    if directory:
        jax.config.update("jax_compilation_cache_dir", directory)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _resume_overrides(argv: list[str]) -> list[str]:
    """`resume=<run_dir>`: check it is a run, and write Hydra's outputs into it again (with `--cfg job`: print
    the config it goes on with, its saved one)."""
    resume = [_string_or_null(a) for a in argv if a.lstrip("+").startswith("resume=")]  # +, ++: the same
    # null: a fresh run (the default); auto: the run's own hydra.run.dir, resumed if it holds one
    if not resume or resume[-1] is None or resume[-1] == "auto":
        return argv
    from evoctl.rundir import check_layout

    if any(a in ("-m", "--multirun") for a in argv):
        raise SystemExit(
            f"evoctl train: resume={resume[-1]} continues one run and cannot be swept; to go on with a "
            "sweep, relaunch its command with resume=auto (and the same hydra.sweep.dir)"
        )
    if not resume[-1]:
        raise SystemExit("evoctl train: resume= needs a run directory (or auto)")
    run_dir = Path(resume[-1]).expanduser().resolve()
    try:  # no JAX nor Orbax yet: a path that is no run is refused at once
        check_layout(run_dir)
    except ValueError as err:
        raise SystemExit(f"evoctl train: {err}") from None
    args = _hydra_args(argv)
    if args is None:  # a command line Hydra's parser refuses: its usage error, not a guess at the overrides
        return argv
    overrides = args.overrides
    ignored = [o for o in overrides if not o.lstrip("+").startswith(("resume=", "hydra.", "devices="))]
    if ignored:
        raise SystemExit(
            f"evoctl train: resume={resume[-1]} continues that run with its saved config; these overrides "
            f"would be ignored: {' '.join(ignored)} (only devices=, hydra.* and Hydra's flags may be given)"
        )
    elsewhere = [
        o
        for o in overrides
        if o.lstrip("+").startswith("hydra.run.dir=")
        and ((value := _override_value(o)) is None or Path(value).resolve() != run_dir)
    ]
    if elsewhere:
        raise SystemExit(
            f"evoctl train: resume={resume[-1]} trains on in the run's own directory; {elsewhere[-1]} would "
            "be ignored (to branch a run off, copy its directory and resume the copy)"
        )
    from evoctl.checkpoint import check_run_dir

    try:
        check_run_dir(run_dir, need_checkpoint=False)  # killed before its first checkpoint: from the start
    except ValueError as err:
        raise SystemExit(f"evoctl train: {err}") from None
    if args.cfg == "job":
        _print_resumed_config(run_dir, overrides, args.package)
        raise SystemExit(0)
    if args.cfg == "all":
        raise SystemExit(
            f"evoctl train: resume={resume[-1]} goes on with the run's saved config, which --cfg all would "
            "not show (Hydra composes the defaults): --cfg job prints it, --cfg hydra Hydra's"
        )
    quoted = _hydra_quoted(str(run_dir))  # a sweep job's directory holds "=" (its overrides)
    return _with_overrides(argv, ("resume=",), [f"resume={quoted}", f"hydra.run.dir={quoted}"])


def _override_value(override: str) -> str | None:
    """The string an override such as `hydra.run.dir='a b'` sets, as Hydra's grammar reads its value
    (quotes, escapes); None where it does not parse, is empty or not a string, or interpolates."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        value = OverridesParser.create().parse_override(override).value()
    except Exception:
        return None
    return value if isinstance(value, str) and value and "${" not in value else None


def _string_or_null(override: str) -> str | None:
    """An override's value as Hydra's grammar reads it where it is null (None) or a string (quotes removed:
    `resume='a b'`), else its text as written (where the grammar refuses it, as a sweep job's directory with
    "=" in its name, or reads a number or a list)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    raw = override.split("=", 1)[1]
    try:
        value = OverridesParser.create().parse_override(override).value()
    except Exception:
        return raw
    return value if value is None or isinstance(value, str) else raw


def _print_resumed_config(run_dir: Path, overrides: list[str], package: str | None) -> None:
    """The config a `resume=<run_dir>` goes on with, as `--cfg job` prints one: the saved one, upgraded as
    training upgrades it, with this command's `devices=` (`-p`: one package of it, as Hydra selects it).
    Refused as training would refuse it: a config.yaml edited since its last checkpoint, a bad `devices=`."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from evoctl import checkpoint
    from evoctl.config import batch_sizes, check_divisible, to_dict
    from evoctl.train import _checked_meta, _is_complete, _saved_config

    saved, _ = _saved_config(run_dir)
    latest = checkpoint.latest_step(run_dir) or 0
    complete = _is_complete(run_dir, saved, latest)  # not resumed ("nothing to do"): nothing to refuse
    if not complete:
        _checked_meta(saved, run_dir, latest)
    devices = [o for o in overrides if o.lstrip("+").startswith("devices=")][-1:]
    value = None
    if devices:  # the value as training's composition types it (quotes, interpolations)
        try:
            with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
                value = OmegaConf.to_container(compose(config_name="config", overrides=devices), resolve=True)
            value = value["devices"]
        except Exception as err:  # Hydra's or OmegaConf's: a value that does not compose, type or resolve
            raise SystemExit(f"evoctl train: {devices[0]}: {checkpoint.brief_error(err)}") from None
    try:  # then training's own checks, and a given count against the saved batches (train.py's)
        cfg = OmegaConf.create(to_dict(dataclasses.replace(saved, resume=str(run_dir), devices=value)))
        if value is not None and not complete:
            check_divisible(value, batch_sizes(saved))
    except ValueError as err:
        raise SystemExit(f"evoctl train: invalid config: {err}") from None
    if package in (None, "_global_"):
        node = cfg
    else:
        node = OmegaConf.select(cfg, package)
        if node is None:
            raise SystemExit(f"evoctl train: package '{package}' not found in config")
        if OmegaConf.is_config(node):
            print(f"# @package {package}")
    print(OmegaConf.to_yaml(node).rstrip("\n") if OmegaConf.is_config(node) else node)


_PLAIN_PATH = re.compile(r"/[A-Za-z0-9_./-]*")  # an absolute path Hydra's grammar reads as it is: no quotes


def _hydra_quoted(value: str) -> str:
    """`value` as a string of Hydra's override grammar, which refuses "=", ",", spaces, brackets and more
    unquoted: quoted unless it is a plain absolute path (a command to copy reads better without them). In
    quotes a backslash escapes only a quote, so backslashes before a quote (or the closing one) are doubled,
    then each quote escaped."""
    if _PLAIN_PATH.fullmatch(value):
        return value
    doubled = re.sub(r"(\\+)(?='|$)", lambda m: m.group(1) * 2, value)
    return "'" + doubled.replace("'", "\\'") + "'"


def _envs(argv: list[str]) -> None:
    if argv in (["-h"], ["--help"]):
        print("usage: evoctl envs   (the registered environments, with their sizes and PD gains)")
        return
    if argv:
        raise SystemExit(f"evoctl envs: takes no arguments, got: {' '.join(argv)}")
    from rich.console import Console
    from rich.table import Table

    from evoctl.catalog import OBSERVATION_SIZES
    from evoctl.envs import REGISTRY, SUBSTEPS, env_names, make_env

    table = Table(title=f"evoctl environments ({len(REGISTRY)})")
    for column in ("env", "obs", "act", "sim_dt", "substeps", "episode", "Kd per joint (Kp = 1)", "about"):
        table.add_column(column)
    for name in env_names():
        env = make_env(name)
        _, kd = env.pd_gains()
        table.add_row(
            name,
            str(OBSERVATION_SIZES[name]),  # env.observation_size would trace the env's reset
            str(env.action_size),
            f"{env.sim_dt:g}",
            str(SUBSTEPS),
            str(env.episode_sim_steps),
            " ".join(f"{k:.3g}" for k in kd),
            REGISTRY[name].description,
        )
    Console(width=None if sys.stdout.isatty() else 200).print(table)  # a pipe or file: no wrapping


def _eval(argv: list[str]) -> None:
    from evoctl.eval_args import prepare

    if (prepared := prepare(argv)) is None:  # a bad command line is refused before JAX loads
        return
    from evoctl.evaluate import run

    enable_compilation_cache()
    run(*prepared)


def _version_line() -> str:
    """evoctl's version, and those of the packages its numbers depend on (a run's versions.json has all)."""
    from importlib.metadata import PackageNotFoundError, version

    def of(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    packages = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "evojax", "hydra-core", "orbax-checkpoint")
    return f"evoctl {of('evoctl')} ({', '.join(f'{name} {of(name)}' for name in packages)})"


COMMANDS = {"train": _train, "eval": _eval, "envs": _envs}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        raise SystemExit(USAGE)  # a command is needed: exit status 1, as for an unknown one
    if argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return
    if argv[0] in ("-V", "--version"):
        print(_version_line())
        return
    command, rest = argv[0], argv[1:]
    if command == "train" and any(a in ("-V", "--version") for a in rest):  # Hydra's would name Hydra's
        print(_version_line())
        return
    if command not in COMMANDS:
        raise SystemExit(f"evoctl: unknown command {command!r}; valid: {', '.join(COMMANDS)}\n\n{USAGE}")
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    COMMANDS[command](rest)

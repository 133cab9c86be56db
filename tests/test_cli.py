"""The `evoctl` entry point: envs table, help, unknown commands, a bad value refused before JAX loads."""

import json
import os
import shutil

from evoctl_cli import run_evoctl, run_python

from evoctl.envs import env_names

evoctl = run_evoctl
SMOKE = ["budget=smoke", "env=reacher1d"]


def test_envs_lists_every_env_with_sizes_and_gains():
    result = evoctl("envs")
    assert result.returncode == 0, result.stderr
    lines = {line.split("│")[1].strip(): line for line in result.stdout.splitlines() if line.count("│") > 5}
    assert set(env_names()) <= set(lines)
    reacher1d = [cell.strip() for cell in lines["reacher1d"].split("│")[1:-1]]
    assert reacher1d[:6] == ["reacher1d", "7", "1", "0.002", "16", "1000"]
    assert float(reacher1d[6]) > 0  # Kd
    assert len(lines["ant"].split("│")[7].split()) == 8  # one Kd per actuated joint


def test_unknown_command_lists_the_valid_ones():
    result = evoctl("trian")
    assert result.returncode != 0 and "valid: train, eval, envs" in result.stderr
    bare = evoctl()
    assert bare.returncode != 0 and "usage: evoctl <command>" in bare.stderr
    helped = evoctl("--help")
    assert helped.returncode == 0 and "usage: evoctl <command>" in helped.stdout
    assert "usage: evoctl envs" in evoctl("envs", "--help").stdout
    for args in (["--version"], ["train", "--version"]):  # not Hydra's "Hydra 1.3.8"
        version = evoctl(*args)
        assert (
            version.returncode == 0
            and version.stdout.startswith("evoctl 0.")
            and "mujoco-mjx 3." in version.stdout
        ), args
    extra = evoctl("envs", "--bogus")
    assert extra.returncode == 1 and "evoctl envs: takes no arguments, got: --bogus" in extra.stderr


def test_train_prints_the_composed_config():
    result = evoctl("train", "env=ant", "lowlevel=pd", "--cfg", "job")
    assert result.returncode == 0, result.stderr
    assert (
        "name: ant" in result.stdout
        and "pop_size: 512" in result.stdout
        and "hl_steps: 1000000" in result.stdout
    )

    refused = evoctl("train", "ppo.learning_rate=-1", "--cfg", "job")  # training's own checks, not only types
    assert refused.returncode == 1 and refused.stdout == ""
    reason = "ppo.learning_rate must be positive, got -1.0"
    assert refused.stderr.strip() == f"evoctl train: invalid config: {reason}"
    short = evoctl("train", "ppo.learning_rate=-1", "-cjob")  # any form argparse takes
    assert short.returncode == 1 and reason in short.stderr
    # the device count is the training machine's: a login node printing a GPU job's config has none
    login = evoctl("train", "devices=4", "--cfg", "job")
    assert login.returncode == 0 and "devices: 4" in login.stdout
    hydra = evoctl("train", "ppo.learning_rate=-1", "--cfg", "hydra")  # Hydra's config, not the job's
    assert hydra.returncode == 0 and "job_logging" in hydra.stdout
    # forms near the ones refused in one line (a list of envs, a key of a value), which Hydra reads right
    near = evoctl("train", "env=[ant]", "ppo.hidden_sizes.0=128", "--cfg", "job", "-p", "ppo.hidden_sizes")
    assert near.returncode == 0 and near.stdout.split()[-4:] == ["-", "128", "-", "256"], near.stderr


def test_a_group_option_from_an_added_search_path_is_not_refused(tmp_path):
    """evoctl's own check of `budget=...` knows conf/ only; with the search path extended (a user's own
    presets), Hydra decides."""
    (tmp_path / "budget").mkdir()
    preset = "defaults:\n  - smoke\n  - _self_\nname: tiny\nsections: 3\n"
    (tmp_path / "budget" / "tiny.yaml").write_text(preset)
    result = evoctl("train", "budget=tiny", f"hydra.searchpath=[file://{tmp_path}]", "--cfg", "job")
    assert result.returncode == 0, result.stderr
    assert "name: tiny" in result.stdout and "sections: 3" in result.stdout
    refused = evoctl("train", "budget=tiny")  # refused before any work
    assert refused.returncode != 0
    assert "no budget 'tiny'; the budget options: paper, small, smoke" in refused.stderr


def test_overrides_put_back_stay_in_one_run_of_words():
    """Hydra's parser refuses an override after a flag: a resume's or relaunch's words join the others."""
    from evoctl.cli import _with_overrides

    drop, new = ("resume=", "hydra.sweep.dir="), ["resume=auto", "hydra.sweep.dir=S"]
    assert _with_overrides(["seed=0,1", "-m"], drop, new) == ["seed=0,1", *new, "-m"]
    assert _with_overrides(["-m", "a=1", "hydra.sweep.dir=x", "b=2"], drop, new) == ["-m", "a=1", "b=2", *new]
    assert _with_overrides(["resume=X", "--cfg", "job"], drop, new) == ["--cfg", "job", *new]


# `evoctl <command> ...` with a bad value, run as `python -m evoctl` is, then which heavy modules it imported
_LOADED_AFTER = """
import runpy, sys
sys.argv = ["evoctl", *sys.argv[1:]]
try:
    runpy.run_module("evoctl", run_name="__main__")
except SystemExit as exit:  # the refusal's message is its code
    print(exit.code, file=sys.stderr)
    heavy = ["jax", "brax", "mujoco", "orbax"] + (["scipy"] if sys.argv[1] == "eval" else [])
    print("LOADED", exit.code != 0, sorted(m for m in heavy if m in sys.modules))
"""


def test_a_bad_value_is_refused_before_jax_loads(tmp_path):
    """The config's checks (Hydra's schema, then TrainConfig's) import no JAX, MJX or Orbax: the refusal of
    a bad value takes about a second, not the five it takes to import them."""
    light = run_python(
        "-c", "import json, sys, evoctl.cli, evoctl.config; print(json.dumps(list(sys.modules)))"
    )
    assert light.returncode == 0, light.stderr
    assert not {"jax", "brax", "mujoco", "orbax", "flax"} & set(json.loads(light.stdout))
    bad_values = [
        "pgpe.pop_size=3",
        "ppo.num_minibatches=3",
        "env.kp=-1",
        "seed=-1",
        "pgpe.optimizer=lion",
        "ppo.substep_unroll=0",
        "pgpe.stdev_max_change=1",  # a new run's rule (config.check_new_run)
        "anneal.value=0.3",  # anneal=fixed's option, which anneal=linear (the default) would ignore
        "anneal=fixed anneal.steps=8",
        "anneal=none anneal.end=0.875",  # linear's, cosine's and step's option
    ]
    for bad in [*bad_values, "seed=-1 devices=1"]:  # a devices= given: counted by JAX only if the rest passes
        args = ["budget=smoke", "env=reacher1d", *bad.split(), f"hydra.run.dir={tmp_path / 'run'}"]
        result = run_python("-c", _LOADED_AFTER, "train", *args)
        assert result.returncode == 0, result.stderr[-2000:]
        assert "evoctl train: invalid config: " in result.stderr, (bad, result.stderr[-2000:])
        assert "LOADED True []" in result.stdout, (bad, result.stdout)
    assert not (tmp_path / "run").exists()
    # in Hydra's default runs/<name>: neither is left behind (runs/ was not there before)
    default = evoctl("train", "ppo.learning_rate=-1", cwd=tmp_path)
    assert default.returncode == 1 and "invalid config" in default.stderr
    assert not (tmp_path / "runs").exists()
    # a sweep refused at its first job: nor its folder with Hydra's multirun.yaml
    swept = evoctl("train", "-m", "ppo.learning_rate=-1,1e-3", cwd=tmp_path)
    assert swept.returncode == 1 and "invalid config" in swept.stderr
    assert not (tmp_path / "multirun").exists()
    # a sweep whose later job is bad: refused before its first trains (Hydra would end the sweep there)
    for sweep, message in [
        (["ppo.learning_rate=1e-3,-1"], "(the sweep's job budget=smoke ppo.learning_rate=-1): "),
        (  # resume=null: the default's fresh runs, checked as they are
            ["ppo.learning_rate=1e-3,-1", "resume=null"],
            "(the sweep's job budget=smoke ppo.learning_rate=-1 resume=null): ",
        ),
        (
            ["lowlevel=mlp,pd", "lowlevel.hidden_sizes=[128,128]", "seed=0,1"],
            "(the sweep's job budget=smoke lowlevel=pd lowlevel.hidden_sizes=[128,128] seed=0): "
            "lowlevel.hidden_sizes: lowlevel=pd has no such option",
        ),
        (["devices=1,2"], "devices=1,2: a sweep over devices would put its jobs in one directory"),
    ]:
        result = evoctl("train", "-m", "budget=smoke", *sweep, cwd=tmp_path)
        assert result.returncode == 1 and message in result.stderr, (sweep, result.stderr[-2000:])
        assert "Traceback" not in result.stderr and not (tmp_path / "multirun").exists()


def test_a_job_refused_in_a_directory_that_was_there_leaves_it(tmp_path):
    """A job refused once Hydra has made its run directory (devices= more than there are: JAX counts them)
    removes that directory if Hydra made it, but not one the user had, empty or the working directory."""
    mine = tmp_path / "mine"
    mine.mkdir()
    os.utime(mine, (0, 0))  # older than the process: its own time says nothing (the checks probe it)
    for run_dir, cwd in [(mine, tmp_path), (".", mine), (tmp_path / "new", tmp_path)]:
        result = evoctl("train", *SMOKE, "devices=2", f"hydra.run.dir={run_dir}", cwd=cwd)
        assert result.returncode == 1 and "devices=2, but this process has 1" in result.stderr, result.stderr
    assert mine.is_dir() and not any(mine.iterdir()) and not (tmp_path / "new").exists()
    # resume=null is the default's fresh run, not a run directory named "null"
    fresh = evoctl("train", *SMOKE, "resume=null", "--cfg", "job", cwd=tmp_path)
    assert fresh.returncode == 0 and "resume: null" in fresh.stdout, fresh.stderr


def test_a_resume_of_a_path_that_is_no_run_is_refused_before_jax_loads(tmp_path):
    """`resume=` a missing path, a file, a folder without a saved config or with one but nothing training
    writes, a run swept or given overrides the saved config would ignore: refused before JAX and Orbax load
    (their listing of checkpoints comes next)."""
    (tmp_path / "a_file").write_text("")
    (tmp_path / "no_config").mkdir()
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("seed: 0\n")
    (tmp_path / "configs").mkdir()
    shutil.copy(run / "config.yaml", tmp_path / "configs")
    (run / "versions.json").write_text("{}")  # killed before its first checkpoint: it may start over
    cases = [
        ([f"resume={tmp_path / 'missing'}"], "missing: no such directory"),
        ([f"resume={tmp_path / 'a_file'}"], "a_file: a file, not a run directory"),
        ([f"resume={tmp_path / 'no_config'}"], "no_config: not an evoctl run directory (no config.yaml)"),
        ([f"resume={tmp_path / 'configs'}"], "configs: not an evoctl run directory (a config.yaml without"),
        ([f"resume={run}", "-m"], "continues one run and cannot be swept"),
        ([f"resume={run}", "seed=3"], "these overrides would be ignored: seed=3"),
        ([f"resume={run}", f"hydra.run.dir={tmp_path}"], f"hydra.run.dir={tmp_path} would be ignored"),
    ]
    for args, message in cases:
        result = run_python("-c", _LOADED_AFTER, "train", *args)
        assert result.returncode == 0, result.stderr[-2000:]
        assert message in result.stderr, (args, result.stderr[-2000:])
        assert "LOADED True []" in result.stdout, (args, result.stdout)


def test_a_bad_eval_command_line_is_refused_before_jax_loads(tmp_path):
    """`evoctl eval`'s checks (its arguments, the runs= paths, out=, a reference= CSV) import no JAX, MJX
    or Orbax: the refusal takes about a second, not the seven it takes to import the evaluation."""
    (tmp_path / "out" / "eval.log").mkdir(parents=True)  # a directory where eval writes its log
    (tmp_path / "refs.csv").write_text("env,random\nreacher1d,1.0\n")
    cases = [
        (["runs=x", "episodes=0"], "episodes=0: must be positive"),
        (["runs=x", "seed=-1"], "seed=-1: must be >= 0"),
        ([f"runs={tmp_path / 'missing'}"], "no run to evaluate"),
        (["runs=x", f"reference={tmp_path / 'refs.csv'}"], "missing column(s) random_return"),
        (
            ["runs=x", f"out={tmp_path / 'out'}"],
            "eval.log is a directory, where the evaluation writes a file",
        ),
        (["runs=x", f"out={tmp_path / 'refs.csv' / 'out'}"], "refs.csv is a file, not a directory"),
        (["runs=x", "out=/proc/evoctl"], "cannot make directories in /proc"),
    ]
    for args, message in cases:
        result = run_python("-c", _LOADED_AFTER, "eval", *args, cwd=tmp_path)
        assert result.returncode == 0, result.stderr[-2000:]
        assert message in result.stderr, (args, result.stderr[-2000:])
        assert "LOADED True []" in result.stdout, (args, result.stdout)


def test_command_lines_hydra_would_fail_on_or_misread_are_refused_in_one_line_before_jax_loads(tmp_path):
    """Forms Hydra takes and then fails on with a traceback (a deleted key, a null group under --cfg, -m with
    --cfg, interval() without a sampling sweeper, --experimental-rerun, a run directory that cannot be
    made), or follows to something not asked for (a list of envs trains the last, -p without --cfg trains,
    an empty range launches nothing and exits 0)."""
    cases = [
        (["~seed", "budget.sections=0"], "~seed: every key of evoctl's config is needed"),
        (["~devices"], "~devices: every key of evoctl's config is needed"),
        (["env=null", "--cfg", "job"], "env=null: env is needed (it cannot be null)"),
        (["env="], "env=: env is needed (it cannot be empty); the env options: ant,"),  # Hydra's search path
        (["env=[ant,hopper]"], "to sweep them: evoctl train -m env=ant,hopper"),
        (["-m", "seed=0,1", "--cfg", "job"], "-m and --cfg cannot be combined"),
        (["-m", "ppo.learning_rate=interval(0,1)"], "interval() needs a sweeper plugin that samples"),
        (["--experimental-rerun", "x.pickle"], "--experimental-rerun is not supported"),
        (["-p", "ppo"], "-p ppo selects what --cfg prints; add --cfg job"),
        (["-m", "seed=range(0,-3)"], "seed=range(0,-3): sweeps no value, so no job would run"),
        (["hydra.run.dir=/proc/evoctl/run"], "cannot make directories in /proc"),
        (["hydra.run.dir="], "hydra.run.dir=: needs a directory (empty or null, Hydra would write the run"),
        (["-m", "hydra.sweep.dir=null"], "hydra.sweep.dir=null: needs a directory"),
        (["-m", "seed=0,-1"], "seed=-1: must be an integer in [0, 2**32) (the sweep seed=0,-1)"),
        (["ppo.learning_rate.x=1"], "ppo.learning_rate is a value, not a group of keys"),
        (["env=foo", "--cfg", "job"], "no env 'foo'; the env options: ant,"),  # Hydra's search path block
        (["env=foo", "--help"], "no env 'foo'; the env options: ant,"),  # a traceback of Hydra's
    ]
    for args, message in cases:
        result = run_python("-c", _LOADED_AFTER, "train", *args, cwd=tmp_path)
        assert result.returncode == 0, result.stderr[-2000:]
        assert message in result.stderr and "Traceback" not in result.stderr, (args, result.stderr[-2000:])
        assert "LOADED True []" in result.stdout, (args, result.stdout)
    assert not any(tmp_path.iterdir())  # nor a runs/ or multirun/ left behind


def test_a_saved_config_is_typed_as_the_command_line_is(tmp_path):
    """A config.yaml edited by hand (a run killed before its first checkpoint may start over with it): a
    quoted 'false' is false, not a truthy string, and a bool where a count belongs is refused."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "versions.json").write_text("{}")
    (run / "config.yaml").write_text("ppo:\n  normalize_obs: 'false'\n")
    shown = evoctl("train", f"resume={run}", "--cfg", "job", "-p", "ppo.normalize_obs")
    assert shown.returncode == 0 and shown.stdout.strip() == "False", shown.stderr[-2000:]
    (run / "config.yaml").write_text("ppo:\n  num_envs: true\n")
    refused = evoctl("train", f"resume={run}", "--cfg", "job")
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert "ppo.num_envs: Value 'True' of type 'bool' could not be converted to Integer" in refused.stderr
    (run / "config.yaml").write_text("seed: '???'\n")  # OmegaConf's mark of a missing value
    missing = evoctl("train", f"resume={run}", "--cfg", "job")
    assert missing.returncode == 1 and "seed: a missing value (???)" in missing.stderr

"""Data parallelism (`evoctl.sharding`): the mesh and its checks in this one-device process; then, in a
subprocess with 4 simulated CPU devices, a budget=smoke EvoControl run whose env batch and PGPE population are
split 4 ways, compared with the one-device run, and its checkpoints restored and resumed on one device."""

import csv
import dataclasses
import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from evoctl_cli import run_python
from omegaconf import OmegaConf

from evoctl import checkpoint, sharding
from evoctl.algos.pgpe import PGPEConfig
from evoctl.algos.ppo import PPOConfig
from evoctl.config import BudgetConfig, EnvConfig, LowLevelConfig, TrainConfig, to_dict
from evoctl.train import Trainer

FOUR_DEVICES = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
# A 4-device run's PPO sums its losses, gradients and normalizer statistics per device, then across them:
# another order of float32 additions than on one device, so the runs agree to rounding, which the physics
# and PGPE carry on through the run's 8 PPO updates and 4 PGPE generations. Measured (budget=smoke, pop 8):
# metrics 1.7e-7 relative at most (PGPE fitness), checkpoint leaves 5e-6 absolute (1/15 of the bound below).
RTOL = 1e-5
LEAF_RTOL, LEAF_ATOL = 1e-4, 1e-5
# PGPE alone, from the same PPO state: each individual's arithmetic is the same, but XLA:CPU vectorizes the
# 2 rows a device gets and the 8 of one device differently. Measured: 1.2e-7 relative.
PGPE_RTOL = 1e-6


def smoke_config(devices=None, pop_size=8, ppo_chunks=1):
    """budget=smoke on reacher1d (conf/budget/smoke.yaml), pop_size 8 so that 4 devices get 2 rows each."""
    return TrainConfig(
        env=EnvConfig(name="reacher1d"),
        ppo=PPOConfig(num_envs=16, num_steps=8, num_minibatches=2, update_epochs=2, hidden_sizes=(32, 32)),
        pgpe=PGPEConfig(pop_size=pop_size, rollouts=2, generations=2),
        budget=BudgetConfig(name="smoke", hl_steps=1024, sections=2, ppo_chunks=ppo_chunks, eval_episodes=4),
        devices=devices,
    )


def test_the_default_mesh_is_every_local_device_on_one_batch_axis():
    mesh = sharding.make_mesh()
    assert mesh.axis_names == ("batch",) and mesh.size == jax.local_device_count()
    assert sharding.make_mesh(1).size == 1


def test_more_devices_than_the_process_has_fail_with_the_count_and_the_cpu_hint():
    too_many = jax.local_device_count() + 1
    with pytest.raises(ValueError, match=f"devices={too_many}, but this process has") as err:
        sharding.make_mesh(too_many)
    assert f"--xla_force_host_platform_device_count={too_many}" in str(err.value)


@pytest.mark.parametrize("devices", [0, -2, True, "2", 1.5])
def test_devices_must_be_a_positive_int(devices):
    with pytest.raises(ValueError, match="devices must be a positive int or null"):
        smoke_config(devices=devices)


def test_batch_sizes_the_device_count_does_not_divide_are_named():
    with pytest.raises(ValueError) as err:
        smoke_config(devices=3)
    assert "ppo.num_envs=16 and pgpe.pop_size=8 must be divisible by the device count 3" in str(err.value)
    with pytest.raises(ValueError, match=r"^pgpe.pop_size=6 must be divisible by the device count 4"):
        smoke_config(devices=4, pop_size=6)
    assert smoke_config(devices=8).devices == 8  # a saved 8-device config still loads on this 1-device host
    # a baseline has no population to split: pgpe.pop_size is not its business
    pd = dataclasses.replace(smoke_config(pop_size=6), lowlevel=LowLevelConfig(name="pd"), devices=4)
    assert sharding.batch_sizes(pd) == {"ppo.num_envs": 16}


def test_the_cli_rejects_more_devices_than_there_are_before_the_batches_they_would_split(tmp_path):
    """devices=3 on a one-device machine: the count is what is wrong, not that 3 does not divide a batch."""
    result = subprocess.run(
        [sys.executable, "-m", "evoctl", "train", "budget=smoke", "env=reacher1d", "devices=3"],
        cwd=tmp_path,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0
    assert "devices=3, but this process has 1 local cpu device" in result.stderr
    assert "divisible" not in result.stderr and "Traceback" not in result.stderr


def test_all_devices_by_default_are_checked_against_the_batches_before_any_work(tmp_path):
    """devices unset (every local device: 3 simulated) and batches they do not split: one line, and no run
    directory left behind; resuming a saved run of such batches there: one line too."""
    three = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=3"}
    run = tmp_path / "run"
    args = [sys.executable, "-m", "evoctl", "train", "budget=smoke", "env=reacher1d", f"hydra.run.dir={run}"]
    result = subprocess.run(
        args, cwd=tmp_path, env={**os.environ, **three}, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert "ppo.num_envs=16 and pgpe.pop_size=4 must be divisible by the device count 3" in result.stderr
    assert not run.exists()
    fresh_auto = subprocess.run(  # resume=auto where no run is yet: a fresh run, refused the same way
        [*args, "resume=auto"], cwd=tmp_path, env={**os.environ, **three}, capture_output=True, text=True
    )
    assert fresh_auto.returncode == 1 and "Traceback" not in fresh_auto.stderr
    assert "invalid config: ppo.num_envs=16 and pgpe.pop_size=4 must be divisible" in fresh_auto.stderr
    assert not run.exists()  # neither train.log nor .evoctl.lock left there

    run.mkdir()  # a run killed before its first checkpoint, saved on a one-device machine
    OmegaConf.save(OmegaConf.create(to_dict(smoke_config())), run / "config.yaml")
    (run / "versions.json").write_text("{}")
    for devices in ([], ["devices=3"]):  # all devices, or named: the saved batches are checked, not defaults
        resume = [sys.executable, "-m", "evoctl", "train", f"resume={run}", *devices]
        result = subprocess.run(
            resume, cwd=tmp_path, env={**os.environ, **three}, capture_output=True, text=True, timeout=120
        )
        assert result.returncode == 1 and "Traceback" not in result.stderr
        assert f"cannot resume {run} here: ppo.num_envs=16 and pgpe.pop_size=8 must be" in result.stderr
    assert (run / "versions.json").read_text() == "{}" and not (run / ".hydra").exists()  # nothing rewritten


def test_an_evaluation_trainer_builds_on_a_device_count_that_does_not_divide_the_batches():
    """`evoctl eval` uses every local device whatever the run was trained on: its Trainer must not build
    (and check) the training mesh, which a PPO state layout bound eagerly once did."""
    script = (
        "import jax; from evoctl.config import TrainConfig; from evoctl.evaluate import evaluation_trainer; "
        "trainer, template = evaluation_trainer(TrainConfig()); "
        "print('REPORT', jax.local_device_count(), template.ppo.env_state.obs.shape[0])"
    )
    result = run_python(
        "-c", script, env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "REPORT 3 1024" in result.stdout


def test_distributed_start_is_a_no_op_outside_a_multi_task_slurm_step(monkeypatch):
    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert sharding.initialize_distributed() is False  # SLURM_NTASKS without a Slurm job: not Slurm
    monkeypatch.setenv("SLURM_JOB_ID", "123")
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert sharding.initialize_distributed() is False
    monkeypatch.setenv("SLURM_NTASKS", "2")
    # this process's backend is up already (the test imported evoctl): joining late must say how to launch
    with pytest.raises(RuntimeError, match="hydra/launcher=slurm_gpu"):
        sharding.initialize_distributed()


FOUR_DEVICE_RUN = """
    import json, sys
    from pathlib import Path
    import jax, jax.numpy as jnp, numpy as np
    from evoctl import checkpoint, sharding
    from evoctl.algos import pgpe
    from evoctl.algos.ppo import PPO
    from evoctl.train import Trainer, run_training
    sys.path.insert(0, {tests!r})
    from test_sharding import smoke_config

    run_dir = Path({run_dir!r})
    report = {{"local_devices": jax.local_device_count()}}
    try:
        sharding.make_train_mesh(smoke_config(pop_size=6))
    except ValueError as err:
        report["indivisible_error"] = str(err)

    # What XLA's partitioner made of the population and fitness inside pgpe_phase's fitness function, and of
    # the env batch after every PPO chunk, recorded during the real run.
    inside, after_chunks = [], []
    constrain_batch, train_chunk = sharding.constrain_batch, PPO.train_chunk

    def recording_constrain_batch(tree, mesh):
        tree = constrain_batch(tree, mesh)
        record = lambda shape: lambda s: inside.append(
            {{"shape": list(shape), "devices": len(s.device_set), "shard_shape": list(s.shard_shape(shape))}}
        )
        jax.tree.map(lambda x: jax.debug.inspect_array_sharding(x, callback=record(x.shape)), tree)
        return tree

    def recording_train_chunk(self, state, num_updates):
        state, metrics = train_chunk(self, state, num_updates)
        after_chunks.append(sharding.describe_sharding(state.env_state.obs))
        return state, metrics

    sharding.constrain_batch, PPO.train_chunk = recording_constrain_batch, recording_train_chunk
    cfg = smoke_config(devices=4, ppo_chunks=2)  # two chunks a section: the second takes the first's output
    run_training(cfg, run_dir)
    sharding.constrain_batch, PPO.train_chunk = constrain_batch, train_chunk
    report["inside_pgpe_phase"], report["env_batch_after_chunks"] = inside, after_chunks
    report["train_chunk_signatures"] = train_chunk._cache_size()

    trainer = Trainer(cfg)
    template = sharding.place_train_state(trainer.init(jax.random.PRNGKey(1)), trainer.mesh)
    state, _ = checkpoint.restore(run_dir, 1, template)
    report["restored"] = {{
        "obs": sharding.describe_sharding(state.ppo.env_state.obs),
        "ll_params": sharding.describe_sharding(jax.tree.leaves(state.ppo.env_state.ll_params)[0]),
        "pgpe_center": sharding.describe_sharding(state.pgpe.center),
    }}
    _, population, _ = pgpe.ask(cfg.pgpe, state.pgpe)
    report["population"] = sharding.describe_sharding(
        jax.jit(sharding.constrain_batch, static_argnums=1)(population, trainer.mesh)
    )

    # PGPE alone, from the same restored state, on 4 devices and on one.
    alpha = jnp.float32(0.0)
    one = Trainer(smoke_config(devices=1))
    report["pgpe_only"] = {{}}
    for n, t in ((4, trainer), (1, one)):
        placed = sharding.place_train_state(state, t.mesh)
        center, metrics = t.pgpe_phase(placed.pgpe, placed.ppo, alpha)
        report["pgpe_only"][n] = {{
            "center": np.asarray(center.center).tolist(),
            "fitness": np.asarray(metrics["train/pgpe/mean_fitness"]).tolist(),
        }}
    print("REPORT " + json.dumps(report))
"""


def assert_close_checkpoints(run_a, run_b, step=2):
    """Float leaves equal to rounding; integer leaves (PRNG keys, counters) exactly."""
    leaves_a, leaves_b = checkpoint.restore_leaves(run_a, step), checkpoint.restore_leaves(run_b, step)
    assert leaves_a.keys() == leaves_b.keys()
    for key, leaf in leaves_a.items():
        if np.issubdtype(leaf.dtype, np.floating):
            np.testing.assert_allclose(leaf, leaves_b[key], rtol=LEAF_RTOL, atol=LEAF_ATOL, err_msg=key)
        else:
            np.testing.assert_array_equal(leaf, leaves_b[key], err_msg=key)


def assert_restores_saved_leaves(run_dir, template, step=2):
    """checkpoint.restore through `template` gives back exactly the saved leaves; returns the meta."""
    state, meta = checkpoint.restore(run_dir, step, template)
    restored, saved = checkpoint._to_saveable(state), checkpoint.restore_leaves(run_dir, step)
    assert restored.keys() == saved.keys()
    for key, leaf in restored.items():
        np.testing.assert_array_equal(np.asarray(leaf), saved[key], err_msg=key)
    return meta


def resume_section_2_on_one_device(run_dir, resumed):
    """A copy of `run_dir` cut back to its section-1 checkpoint, resumed by `evoctl train resume=` in a
    one-device process (no simulated devices, no Slurm variables); returns the copy."""
    shutil.copytree(run_dir, resumed, ignore=shutil.ignore_patterns("tb"))
    shutil.rmtree(resumed / "checkpoints" / "2")
    (resumed / "summary.json").unlink()
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS" and not k.startswith("SLURM_")}
    result = subprocess.run(
        [sys.executable, "-m", "evoctl", "train", f"resume={resumed}"],
        cwd=resumed.parent,
        env={**env, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "over 1 device (cpu)" in result.stderr + result.stdout
    return resumed


def report_of(stdout):
    """The JSON a subprocess script printed on its `REPORT ` line."""
    line = next(line for line in stdout.splitlines() if line.startswith("REPORT "))
    return json.loads(line.removeprefix("REPORT "))


def read_rows(run_dir):
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def numeric(rows, phase, column):
    return np.array([float(r[column]) for r in rows if r["phase"] == phase])


@pytest.fixture(scope="module")
def four_and_one(tmp_path_factory):
    """A 4-device smoke run (in-process in a subprocess, instrumented) and the same run on one device
    (through the CLI), same seed."""
    root = tmp_path_factory.mktemp("sharded")
    run4, run1 = root / "four", root / "one"
    script = FOUR_DEVICE_RUN.format(tests=os.path.dirname(__file__), run_dir=str(run4))
    four = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script)],
        env={**os.environ, "JAX_PLATFORMS": "cpu", **FOUR_DEVICES},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    env_one = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    one = subprocess.run(
        [sys.executable, "-m", "evoctl", "train", "budget=smoke", "env=reacher1d", "pgpe.pop_size=8"]
        + [f"hydra.run.dir={run1}"],
        cwd=root,
        env={**env_one, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    out, err = four.communicate(timeout=900)
    assert four.returncode == 0, err[-4000:]
    assert one.returncode == 0, one.stderr[-4000:]
    report = report_of(out)
    (root / "report.json").write_text(json.dumps(report, indent=1))
    return root, run4, run1, report


@pytest.mark.slow
def test_the_four_device_run_splits_the_population_and_the_env_batch(four_and_one):
    _, _, _, report = four_and_one
    assert report["local_devices"] == 4
    assert report["indivisible_error"].startswith("pgpe.pop_size=6 must be divisible by the device count 4")
    # inside pgpe_phase's fitness: population [8, num_params] and fitness [8], 2 rows on each of 4 devices
    population, fitness = report["inside_pgpe_phase"]
    assert population["devices"] == 4 and population["shard_shape"] == [2, population["shape"][1]]
    assert fitness == {"shape": [8], "devices": 4, "shard_shape": [2]}
    assert report["population"]["devices"] == 4 and report["population"]["spec"] == "P('batch',)"
    assert [s[0] for s in report["population"]["shard_shapes"]] == [2, 2, 2, 2]
    # the env batch (16 envs) stays split after every PPO chunk (2 a section): 4 envs a device
    assert len(report["env_batch_after_chunks"]) == 4
    for obs in report["env_batch_after_chunks"]:
        assert obs["devices"] == 4 and not obs["replicated"] and obs["shard_shapes"] == [[4, 7]] * 4
    # and every chunk ran one program: a chunk hands its state back in the placed layout, MJX's empty
    # fields ([16, 0]) included, which a jit returns replicated (when they were placed split, a section's
    # second chunk compiled again)
    assert report["train_chunk_signatures"] == 1
    restored = report["restored"]
    assert restored["obs"]["shard_shapes"] == [[4, 7]] * 4
    assert restored["ll_params"]["replicated"] and restored["ll_params"]["devices"] == 4
    assert restored["pgpe_center"]["replicated"] and restored["pgpe_center"]["devices"] == 4


@pytest.mark.slow
def test_the_four_device_run_equals_the_one_device_run_to_rounding(four_and_one):
    _, run4, run1, report = four_and_one
    configs = [checkpoint.restore(run, 2)[1]["config"] for run in (run4, run1)]
    assert configs[0].pop("devices") == 4 and configs[1].pop("devices") is None
    assert configs[0]["budget"].pop("ppo_chunks") == 2 and configs[1]["budget"].pop("ppo_chunks") == 1
    assert configs[0] == configs[1]  # the CLI's budget=smoke is smoke_config()
    rows4, rows1 = read_rows(run4), read_rows(run1)
    assert [(r["phase"], r["section"]) for r in rows4] == [(r["phase"], r["section"]) for r in rows1]
    for phase, column in [
        ("ppo", "train/return"),
        ("ppo", "train/ppo/value_loss"),
        ("pgpe", "train/pgpe/mean_fitness"),
        ("pgpe", "train/pgpe/max_fitness"),
        ("pgpe", "train/pgpe/center_norm"),
        ("pgpe", "train/pgpe/mean_stdev"),
    ]:
        np.testing.assert_allclose(numeric(rows4, phase, column), numeric(rows1, phase, column), rtol=RTOL)
    assert_close_checkpoints(run4, run1)
    summary4, summary1 = (json.loads((r / "summary.json").read_text()) for r in (run4, run1))
    assert summary4["sim_steps"] == summary1["sim_steps"]
    np.testing.assert_allclose(summary4["eval/return"], summary1["eval/return"], rtol=RTOL)
    # PGPE alone from the same state: the same fitness but for XLA's vectorization of 2 rows against 8
    only4, only1 = report["pgpe_only"]["4"], report["pgpe_only"]["1"]
    np.testing.assert_allclose(only4["fitness"], only1["fitness"], rtol=PGPE_RTOL)
    np.testing.assert_allclose(only4["center"], only1["center"], rtol=PGPE_RTOL, atol=1e-7)


@pytest.mark.slow
def test_a_four_device_checkpoint_restores_and_resumes_on_one_device(four_and_one):
    root, run4, run1, _ = four_and_one
    # restore here, in this one-device process: with a concrete template, and an abstract one (evaluate.py)
    trainer = Trainer(smoke_config())
    assert trainer.mesh.size == 1
    template = sharding.place_train_state(trainer.init(jax.random.PRNGKey(1)), trainer.mesh)
    for tmpl in (template, jax.eval_shape(trainer.init, jax.random.PRNGKey(1))):
        assert assert_restores_saved_leaves(run4, tmpl)["config"]["devices"] == 4
    state, _ = checkpoint.restore(run4, 2, template)
    assert all(
        leaf.sharding == template_leaf.sharding
        for leaf, template_leaf in zip(jax.tree.leaves(state), jax.tree.leaves(template), strict=True)
    )

    # resume the 4-device run's section-1 checkpoint on one device: section 2 matches the one-device run's
    assert_close_checkpoints(resume_section_2_on_one_device(run4, root / "resumed"), run1)


def run_two_slurm_tasks(script):
    """`script` in two processes of 2 CPU devices each, with the variables Slurm gives the tasks of one job
    step; asserts both exit 0 and returns their stdouts."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        coordinator = f"127.0.0.1:{s.getsockname()[1]}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    tasks = [
        subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(script)],
            env={
                **env,
                "JAX_PLATFORMS": "cpu",
                "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
                **{"SLURM_JOB_ID": "4242", "SLURM_STEP_NODELIST": "localhost", "SLURM_NTASKS": "2"},
                **{"SLURM_PROCID": str(i), "SLURM_LOCALID": str(i)},
                # loopback only; else JAX takes the step's first node and binds on every address
                **{"JAX_COORDINATOR_ADDRESS": coordinator, "JAX_COORDINATOR_BIND_ADDRESS": coordinator},
            },
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    try:
        outputs = [task.communicate(timeout=600) for task in tasks]
    finally:  # one task failing leaves the other waiting in a collective: do not leave it behind
        for task in tasks:
            task.kill()
    for task, (_, err) in zip(tasks, outputs, strict=True):
        assert task.returncode == 0, err[-4000:]
    return [out for out, _ in outputs]


TWO_PROCESS_RUN = """
    import json, sys
    import jax
    from evoctl import sharding
    from evoctl.algos.ppo import PPO
    joined = sharding.initialize_distributed()
    meshes = {{}}  # devices= in a job of 2 processes of 2: unset or the global count; not the local one
    for devices in (None, 4, 2):
        try:
            meshes[str(devices)] = sharding.make_mesh(devices).size
        except ValueError as err:
            meshes[str(devices)] = str(err)
    sys.path.insert(0, {tests!r})
    from test_sharding import smoke_config
    from evoctl.train import run_training

    after_chunks, train_chunk = [], PPO.train_chunk  # the env batch's layout after every PPO chunk

    def recording_train_chunk(self, state, num_updates):
        state, metrics = train_chunk(self, state, num_updates)
        after_chunks.append(sharding.describe_sharding(state.env_state.obs))
        return state, metrics

    PPO.train_chunk = recording_train_chunk
    summary = run_training(smoke_config(), {run_dir!r})
    print("REPORT " + json.dumps({{
        "joined": joined, "processes": jax.process_count(), "env_batch_after_chunks": after_chunks,
        "meshes": meshes,
        "summary": summary,
    }}))
"""


@pytest.mark.slow
def test_two_slurm_tasks_join_one_mesh_write_their_run_once_and_it_resumes_in_one_process(four_and_one):
    """run_training in two processes of 2 CPU devices each, with the variables Slurm gives the tasks of one
    job step, both on one run directory: one mesh of 4 devices, the same run as on one device (to rounding),
    metrics.csv written once, and its section-1 checkpoint resumes in a one-device process."""
    root, _, run1, _ = four_and_one
    run2 = root / "two_process"
    outputs = run_two_slurm_tasks(TWO_PROCESS_RUN.format(tests=os.path.dirname(__file__), run_dir=str(run2)))
    reports = [report_of(out) for out in outputs]
    for report in reports:
        assert report["joined"] and report["processes"] == 2
        assert report["meshes"]["None"] == report["meshes"]["4"] == 4
        assert "devices=2: a job of 2 processes shards over all 4 devices" in report["meshes"]["2"]
        # 16 envs over 4 devices of 2 processes, after each of the 2 PPO chunks: each process holds 2 of 4
        assert len(report["env_batch_after_chunks"]) == 2
        for obs in report["env_batch_after_chunks"]:
            assert obs["devices"] == 4 and obs["shard_shapes"] == [[4, 7]] * 2
    summaries = [report["summary"] for report in reports]
    assert summaries[0] == {**summaries[1], "wall_s": summaries[0]["wall_s"]}
    assert json.loads((run2 / "summary.json").read_text())["eval/return"] == summaries[0]["eval/return"]
    rows2, rows1 = read_rows(run2), read_rows(run1)
    assert [(r["phase"], r["iteration"]) for r in rows2] == [(r["phase"], r["iteration"]) for r in rows1]
    np.testing.assert_allclose(
        numeric(rows2, "pgpe", "train/pgpe/mean_fitness"),
        numeric(rows1, "pgpe", "train/pgpe/mean_fitness"),
        rtol=RTOL,
    )
    assert (run2 / "curves.png").is_file() and (run2 / "versions.json").is_file()
    assert_close_checkpoints(run2, run1)
    # evoctl eval's restore (an abstract template): the global arrays come back on this process's device
    trainer = Trainer(smoke_config())
    assert_restores_saved_leaves(run2, jax.eval_shape(trainer.init, jax.random.PRNGKey(0)))

    assert_close_checkpoints(resume_section_2_on_one_device(run2, root / "two_process_resumed"), run1)

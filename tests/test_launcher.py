"""Sweeps through hydra-submitit-launcher: evoctl's launcher configs as submitit receives them (Slurm's sbatch
script rendered without a cluster), and a real sweep through the local executor, one process per job."""

import json
import os
import subprocess
import sys

import pytest
import submitit
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from evoctl import checkpoint
from evoctl.cli import config_dir
from evoctl.config import register_schemas


def compose_with_hydra(overrides):
    register_schemas()
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=True)


def submitted_executor(cfg, monkeypatch):
    """The submitit executor the launcher builds for a sweep of two seeds, caught before it submits."""
    caught = {}

    def map_array(executor, fn, *job_args):
        caught.update(executor=executor, jobs=len(job_args[0]))
        return []

    monkeypatch.setattr(submitit.AutoExecutor, "map_array", map_array)
    launcher = instantiate(cfg.hydra.launcher)
    launcher.setup(hydra_context=None, task_function=None, config=cfg)
    launcher.launch([["seed=0"], ["seed=1"]], initial_job_idx=0)
    assert caught["jobs"] == 2
    return caught["executor"]


def test_slurm_gpu_submits_one_gpu_jobs_with_the_time_limit_and_partition(tmp_path, monkeypatch):
    fake_srun = tmp_path / "bin" / "srun"  # submitit's Slurm executor refuses to start without one
    fake_srun.parent.mkdir()
    fake_srun.write_text("#!/bin/sh\nexit 1\n")
    fake_srun.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake_srun.parent}{os.pathsep}{os.environ['PATH']}")
    cfg = compose_with_hydra(
        [
            "hydra/launcher=slurm_gpu",
            "hydra.launcher.partition=gpu-a100",
            "hydra.launcher.timeout_min=90",
            f"hydra.sweep.dir={tmp_path / 'sweep'}",
        ]
    )
    assert cfg.hydra.launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert OmegaConf.to_container(cfg.hydra.job.env_set) == {
        "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
        "XLA_PYTHON_CLIENT_MEM_FRACTION": "0.9",
    }
    assert cfg.hydra.callbacks.distributed._target_ == "evoctl.sharding.DistributedCallback"

    executor = submitted_executor(cfg, monkeypatch)
    sbatch = executor._executor._make_submission_file_text("python -m submitit.core._submit x", "uid")
    for option in (
        "--partition=gpu-a100",
        "--time=90",
        "--gpus-per-node=1",
        "--nodes=1",
        "--ntasks-per-node=1",
        "--cpus-per-task=8",
        "--mem=32GB",
        "--job-name=train",
    ):
        assert f"#SBATCH {option}\n" in sbatch, option
    assert f"#SBATCH --output={tmp_path / 'sweep'}/.submitit/" in sbatch


def test_local_gpu_gives_each_job_one_gpu_and_a_fifth_of_its_memory(tmp_path, monkeypatch):
    cfg = compose_with_hydra(["hydra/launcher=local_gpu", f"hydra.sweep.dir={tmp_path / 'sweep'}"])
    assert cfg.hydra.launcher._target_.endswith("submitit_launcher.LocalLauncher")
    assert OmegaConf.to_container(cfg.hydra.job.env_set) == {
        "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
        "XLA_PYTHON_CLIENT_MEM_FRACTION": "0.2",
    }
    parameters = submitted_executor(cfg, monkeypatch)._executor.parameters
    assert parameters["gpus_per_node"] == 1 and parameters["timeout_min"] == 240
    assert parameters["tasks_per_node"] == 1


@pytest.mark.slow
def test_a_submitit_local_sweep_runs_each_seed_in_its_own_process(tmp_path):
    sweep = tmp_path / "sweep"
    # Hydra sets env_set in each job's process before the job imports evoctl, and so before JAX starts: the
    # jobs see the 2 CPU devices asked for here (and, on a GPU, the launcher configs' memory settings); each
    # run uses one of them (devices=1) to cost no more than a one-device run.
    command = [
        *("-m", "evoctl", "train", "-m", "hydra/launcher=submitit_local", "seed=0,1"),
        *("budget=smoke", "env=reacher1d", "devices=1", "hydra.launcher.timeout_min=20"),
        "+hydra.job.env_set.XLA_FLAGS='--xla_force_host_platform_device_count=2'",
        f"hydra.sweep.dir={sweep}",
    ]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    sweeper = subprocess.Popen(
        [sys.executable, *command],
        cwd=tmp_path,
        env={**env, "JAX_PLATFORMS": "cpu"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out, err = sweeper.communicate(timeout=900)
    assert sweeper.returncode == 0, err[-4000:]
    runs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert runs == ["reacher1d-mlp-seed0+budget=smoke", "reacher1d-mlp-seed1+budget=smoke"]
    job_ids = set()
    for seed, name in enumerate(runs):
        run = sweep / name
        assert checkpoint.complete_steps(run) == [1, 2]
        summary = json.loads((run / "summary.json").read_text())
        assert summary["seed"] == seed and summary["sim_steps"] > 0
        assert len(json.loads((run / "versions.json").read_text())["devices"]) == 2
        assert "over 1 device (cpu)" in (run / "train.log").read_text()
        job_ids.add(OmegaConf.load(run / ".hydra" / "hydra.yaml").hydra.job.id)
    # submitit's local job id is the pid of the job's own process: two jobs, neither the sweeping process
    assert len(job_ids) == 2 and str(sweeper.pid) not in job_ids
    assert job_ids <= {p.name for p in (sweep / ".submitit").iterdir()}

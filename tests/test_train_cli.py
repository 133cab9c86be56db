"""`evoctl train` end to end through real processes: smoke runs, multirun, bad input, SIGKILL and resume."""

import fcntl
import json
import os
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from evoctl_cli import run_evoctl
from omegaconf import OmegaConf

from evoctl import checkpoint, train
from evoctl.train import LOCK_FILE

SMOKE = ["budget=smoke", "env=reacher1d"]


evoctl = run_evoctl


def assert_same_checkpoint(run_a: Path, run_b: Path, step: int):
    leaves_a, leaves_b = checkpoint.restore_leaves(run_a, step), checkpoint.restore_leaves(run_b, step)
    assert leaves_a.keys() == leaves_b.keys()
    for key in leaves_a:
        np.testing.assert_array_equal(leaves_a[key], leaves_b[key], err_msg=key)


def tensorboard_points(run_dir: Path) -> tuple[list[tuple[str, int]], int]:
    """The (tag, step) points TensorBoard shows of run_dir/tb, and how many the event files hold: read in
    file order, a session START at step s drops the points read before it at steps >= s (its purge)."""
    from tensorboardX.proto.event_pb2 import Event

    shown, written = [], 0
    for path in sorted((run_dir / "tb").glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):  # TFRecords: length (8 bytes), its crc (4), the event, its crc (4)
            (length,) = struct.unpack("<Q", data[at : at + 8])
            event = Event.FromString(data[at + 12 : at + 12 + length])
            at += 16 + length
            if event.HasField("session_log") and event.session_log.status == event.session_log.START:
                shown = [(tag, step) for tag, step in shown if step < event.step]
            for value in event.summary.value:
                shown.append((value.tag, event.step))
                written += 1
    return shown, written


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["lowlevel=fancy"], "lowlevel=fancy: no lowlevel 'fancy'; the lowlevel options: mlp, mlp_error"),
        (["env=antt"], "env=antt: no env 'antt' (did you mean ant?); the env options: ant, halfcheetah"),
        (["-m", "budget=smoke,tiny"], "no budget 'tiny'; the budget options: paper, small, smoke"),
        (
            ["ppo.num_envs=abc"],
            "ppo.num_envs=abc: Value 'abc' of type 'str' could not be converted to Integer",
        ),
        (["seed=1.5"], "seed=1.5: Value '1.5' of type 'float' could not be converted to Integer"),
        (["ppo.hidden_sizes=32"], "ppo.hidden_sizes=32: Invalid value assigned: int is not a ListConfig"),
        (["-m", "seed=0,abc"], "seed=0,abc: Value 'abc' of type 'str' could not be converted to Integer"),
        # a word Hydra's grammar refuses unquoted (a sweep job's directory) does not hide the others
        (
            ["resume=/no/a+b=2", "devices=abc"],
            "devices=abc: Value 'abc' of type 'str' could not be converted to",
        ),
        (
            ["ppo.num_minibatches=3"],
            "ppo.num_envs * ppo.num_steps = 128 is not divisible by ppo.num_minibatches = 3",
        ),
        (["pgpe.pop_size=7"], "pop_size"),
        (["env.obstacle_prob=0.5"], "env 'reacher1d' has no option obstacle_prob"),
        (["anneal.schedule=sideways"], "anneal.schedule='sideways'; valid: linear"),
        (["resume=/nonexistent/run"], "resume=/nonexistent/run: no such directory"),
        (["+budget.x=3"], "+budget.x=3: no config key 'budget.x'; budget has: name, hl_steps, sections"),
        (
            ["ppo.lerning_rate=1e-4"],
            "no config key 'ppo.lerning_rate' (did you mean ppo.learning_rate?); ppo",
        ),
        (["seed.x=1"], "seed.x=1: seed is a value, not a group of keys"),
        (["foo=1"], "foo=1: no config key 'foo'; the config's keys: env, lowlevel, ppo, pgpe, anneal"),
        (["+foo.bar=1"], "+foo.bar=1: no config key 'foo.bar'; the config's keys: env, lowlevel"),
        (["seed=-1"], "seed=-1: must be an integer in [0, 2**32)"),
        # PRNGKey keeps 32 bits: seed 2**32 would train seed 0's run again under another name
        (["seed=4294967296"], "seed=4294967296: must be an integer in [0, 2**32)"),
        (["seed=99999999999999999999"], "must be an integer in [0, 2**32)"),  # was an OverflowError
        (["ppo.learning_rate=inf"], "ppo.learning_rate=inf: must be a finite number"),  # passes "> 0"
        (["env.kp=inf"], "env.kp=inf: must be a finite number"),
        (
            ["lowlevel=null"],
            "lowlevel=null: lowlevel is needed (it cannot be null); the lowlevel options: mlp",
        ),
        (["++resume=/nonexistent/run"], "resume=/nonexistent/run: no such directory"),
        (["lowlevel=pd", "lowlevel.max_delta=0.1"], "lowlevel=pd has no such option (it has none)"),
        (["lowlevel.hidden_sizes=[64,0]"], "lowlevel.hidden_sizes=[64, 0]: must be one or more positive"),
    ],
)
def test_bad_input_fails_early_with_a_clear_message(tmp_path, overrides, message):
    result = evoctl(
        "train", *SMOKE, *overrides, f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path, timeout=120
    )
    assert result.returncode != 0
    assert message in result.stderr + result.stdout
    assert (
        "Traceback" not in result.stderr and "HYDRA_FULL_ERROR" not in result.stderr
    )  # one line, not Hydra's
    assert not (tmp_path / "run").exists()  # nor a directory left that looks like a run


@pytest.mark.parametrize(
    "files, message",
    [
        ({}, "not an evoctl run directory (no config.yaml)"),
        (
            {"config.yaml": "defaults: []\n"},
            "not an evoctl run directory (a config.yaml without versions.json",
        ),
        (  # Orbax would list it as no checkpoint, train a section and fail at its save
            {"config.yaml": "seed: 0\n", "versions.json": "{}", "checkpoints": "a file"},
            "checkpoints is not a directory: a run keeps its checkpoints there (move it aside)",
        ),
        (  # a finished run whose checkpoints were left behind (gpu_results.sh's results.tgz)
            {"config.yaml": "seed: 0\n", "versions.json": "{}", "summary.json": "{}"},
            "the run finished (summary.json) but its checkpoints are gone",
        ),
    ],
)
def test_resume_of_a_directory_that_is_not_a_run(tmp_path, files, message):
    run = tmp_path / "run"
    run.mkdir()
    for name, text in files.items():
        (run / name).write_text(text)
    result = evoctl("train", f"resume={run}", cwd=tmp_path, timeout=120)
    assert result.returncode != 0 and message in result.stderr and "Traceback" not in result.stderr
    assert sorted(p.name for p in run.iterdir()) == sorted(files)  # nothing written into it


@pytest.mark.parametrize("resume", [["resume=auto"], []])
def test_a_finished_run_whose_checkpoints_are_gone_is_not_trained_over(tmp_path, resume):
    """resume=auto (a relaunched sweep), or a fresh run, in a run unpacked from gpu_results.sh's results.tgz:
    not trained again over its results, as resume=<dir> refuses it too."""
    run = tmp_path / "run"
    run.mkdir()
    files = {"config.yaml": "seed: 0\n", "versions.json": "{}", "summary.json": '{"eval/return": 1.0}'}
    for name, text in files.items():
        (run / name).write_text(text)
    result = evoctl("train", *SMOKE, *resume, f"hydra.run.dir={run}", cwd=tmp_path, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert "holds a run that finished (summary.json) but whose checkpoints are gone" in result.stderr
    assert {name: (run / name).read_text() for name in files} == files
    assert not (run / "checkpoints").exists() and not (run / "metrics.csv").exists()


@pytest.mark.parametrize("text", ["", "- a\n- list\n"])
def test_resume_of_a_run_whose_config_is_empty_or_a_list_says_so(tmp_path, text):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(text)
    (run / "versions.json").write_text("{}")
    result = evoctl("train", f"resume={run}", cwd=tmp_path, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert (
        "config.yaml is not a config this evoctl can build (ValueError: empty, or not a mapping"
        in result.stderr
    )
    assert (run / "config.yaml").read_text() == text and not (run / "checkpoints").exists()


def assert_each_phase_compiled_once(result) -> None:
    """JAX_LOG_COMPILES output: train_chunk, pgpe_phase and evaluate compiled once each (or read once from
    the suite's persistent cache: JAX logs a hit as a compilation too), none again on the main thread after
    compiling ahead."""
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stderr + result.stdout
    for phase in ("train_chunk", "pgpe_phase", "evaluate"):
        assert output.count(f"Finished XLA compilation of jit({phase})") == 1, phase
    assert "compiling it again" not in output  # no fallback from the phases compiled ahead


COUNT_COMPILES = {"JAX_LOG_COMPILES": "1"}


@pytest.mark.slow
def test_sigkill_and_resume_ends_bitwise_equal_to_the_uninterrupted_run(tmp_path):
    """A run killed after section 1's PPO phase resumes from checkpoint 1 and ends as the uninterrupted run,
    bit for bit. Both compile each phase once: a jitted chunk returned the state laid out as P() where the
    placed state had P('batch') on a one-device mesh, a new signature, so the second chunk compiled the PPO
    phase again (21 s of a 123 s paper-scale ant run on an H100); here three sections of three chunks of
    one update, a PGPE phase between them, and the PGPE phase and the final evaluation, compiled ahead on a
    worker thread, once each (not again on the main thread), in the run and in its resume."""
    args = [*SMOKE, "lowlevel=mlp", "budget.sections=3", "budget.ppo_chunks=3", "seed=5"]
    full, killed = tmp_path / "full", tmp_path / "killed"
    done = evoctl("train", *args, f"hydra.run.dir={full}", cwd=tmp_path, env_extra=COUNT_COMPILES)
    assert_each_phase_compiled_once(done)

    crashed = evoctl(
        "train",
        *args,
        f"hydra.run.dir={killed}",
        cwd=tmp_path,
        env_extra={"EVOCTL_FAULT_KILL_AFTER_SECTION": "1.ppo"},  # section 1's PPO logged, not saved
    )
    assert crashed.returncode == -9  # SIGKILL
    assert checkpoint.complete_steps(killed) == [1] and not (killed / "summary.json").exists()
    # a save killed half-way leaves a temporary directory: it must be ignored
    shutil.copytree(killed / "checkpoints" / "1", killed / "checkpoints" / "2.orbax-checkpoint-tmp-1234")
    assert checkpoint.latest_step(killed) == 1

    resumed = evoctl("train", f"resume={killed}", cwd=tmp_path, env_extra=COUNT_COMPILES)
    assert_each_phase_compiled_once(resumed)
    assert "resuming" in resumed.stderr + resumed.stdout
    assert checkpoint.complete_steps(killed) == [1, 2, 3]
    assert_same_checkpoint(full, killed, 3)
    summary_full = json.loads((full / "summary.json").read_text())
    summary_resumed = json.loads((killed / "summary.json").read_text())
    assert summary_full["eval/return"] == summary_resumed["eval/return"]
    assert summary_full["sim_steps"] == summary_resumed["sim_steps"]
    # its wall_s: the killed attempt's up to checkpoint 1, then the resume's; it says it was resumed
    assert summary_full["resumed_from"] == [] and summary_resumed["resumed_from"] == [1]
    rows_full = (full / "metrics.csv").read_text().splitlines()
    rows_resumed = (killed / "metrics.csv").read_text().splitlines()
    # steps_per_s, wall_s, includes_compile (the resume compiles again) differ
    strip_timing = lambda rows: [",".join(r.split(",")[:-3]) for r in rows]
    assert strip_timing(rows_full) == strip_timing(rows_resumed)
    # TensorBoard shows the redone updates once: the points the killed attempt logged after checkpoint 1
    # are purged, the event files hold them twice
    shown_full, _ = tensorboard_points(full)
    shown_resumed, written = tensorboard_points(killed)
    assert sorted(shown_resumed) == sorted(shown_full) and written > len(shown_full)


_COUNTS_MAPPINGS = """
from pathlib import Path

from hydra.experimental.callback import Callback


class Mappings(Callback):
    def __init__(self, out):
        self.out = Path(out)

    def on_job_end(self, config, job_return, **kwargs):  # after evoctl's task function has returned
        with self.out.open("a") as f:
            f.write(f"{len(Path('/proc/self/maps').read_text().splitlines())}\\n")
"""


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/maps").is_file(), reason="counts Linux's memory mappings")
def test_a_sweeps_jobs_do_not_pile_up_their_compiled_code(tmp_path):
    """A sweep's jobs share one process; on a CPU each compiled executable holds memory mappings of its own,
    and a sweep of 25 jobs kept every job's (2,400 a job at `small`) until Linux's limit of 65,530 killed it.
    After each job evoctl drops them: the count after the second job is the count after the first."""
    (tmp_path / "counts_mappings.py").write_text(_COUNTS_MAPPINGS)
    counts = tmp_path / "mappings.txt"
    path = os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH")) if p)
    swept = evoctl(
        "train",
        "-m",
        *SMOKE,
        "lowlevel=pd",
        "seed=0,1",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "+hydra.callbacks.mappings._target_=counts_mappings.Mappings",
        f"+hydra.callbacks.mappings.out={counts}",
        cwd=tmp_path,
        env_extra={"PYTHONPATH": path},
    )
    assert swept.returncode == 0, swept.stderr[-3000:]
    after = [int(line) for line in counts.read_text().split()]
    assert len(after) == 2 and after[1] - after[0] < 500, after  # kept: about +2,350 a job here


@pytest.mark.slow
def test_a_stopped_multirun_relaunched_with_resume_auto_ends_with_two_complete_runs(tmp_path):
    sweep = tmp_path / "sweep"
    plain = ["-m", *SMOKE, "lowlevel=pd", "seed=0,1", f"hydra.sweep.dir={sweep}"]
    fault = {"EVOCTL_FAULT_KILL_AFTER_SECTION": "1.saving", "EVOCTL_FAULT_SIGNAL": "INT"}
    stopped = evoctl("train", *plain, cwd=tmp_path, env_extra=fault)
    # Ctrl-C in seed 0's job as its checkpoint 1 starts to be written: raised once it is (Orbax's save
    # threads, interrupted, printed a hundred lines of tracebacks); seed 1 never started
    assert stopped.returncode == 130 and "Traceback" not in stopped.stderr
    assert checkpoint.complete_steps(sweep / "reacher1d-pd-seed0+budget=smoke") == [1]
    assert not (sweep / "reacher1d-pd-seed1+budget=smoke").exists()
    # the message gives the sweep's command with resume=auto (a requeued job's, too: a SIGKILL says nothing)
    hint = next(line for line in stopped.stderr.splitlines() if "relaunch it with resume=auto: " in line)
    command = shlex.split(hint.split("relaunch it with resume=auto: ", 1)[1])
    assert command[:2] == ["evoctl", "train"] and "after checkpoint 1" in hint
    args = command[2:]
    assert args == [*plain[:-1], "resume=auto", f"hydra.sweep.dir={sweep.resolve()}"]  # plain: unquoted

    result = evoctl("train", *args, cwd=tmp_path)  # seed 0 goes on, seed 1 starts
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resuming" in result.stderr + result.stdout
    runs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert runs == ["reacher1d-pd-seed0+budget=smoke", "reacher1d-pd-seed1+budget=smoke"]
    for name in runs:
        run = sweep / name
        assert checkpoint.complete_steps(run) == [1, 2]
        for artefact in (
            "config.yaml",
            "metrics.csv",
            "versions.json",
            "summary.json",
            "train.log",
            "curves.png",
        ):
            assert (run / artefact).is_file(), artefact
        assert list((run / "tb").glob("events.out.tfevents.*"))
        versions = json.loads((run / "versions.json").read_text())
        assert versions["packages"]["jax"] and "git_commit" in versions
        seed = runs.index(name)  # runs: seed 0's, seed 1's
        hydra_files = run / ".hydra"  # written by evoctl, once the job holds the directory
        assert OmegaConf.load(hydra_files / "config.yaml").seed == seed
        assert json.loads((run / "summary.json").read_text())["resumed_from"] == ([1] if seed == 0 else [])
        assert OmegaConf.load(hydra_files / "hydra.yaml").hydra.job.override_dirname == "budget=smoke"
        assert f"seed={seed}" in OmegaConf.load(hydra_files / "overrides.yaml")
    seeds = [json.loads((sweep / n / "summary.json").read_text())["eval/return"] for n in runs]
    assert seeds[0] != seeds[1]
    # the resumed seed 0 has the rows of the uninterrupted seed 1: section 0's once (kept, not redone)
    steps = [[r.split(",")[:3] for r in (sweep / n / "metrics.csv").read_text().splitlines()] for n in runs]
    assert steps[0] == steps[1] and len(steps[0]) > 2

    saved = (sweep / runs[0] / "checkpoints" / "2").stat().st_mtime_ns
    again = evoctl("train", *args, cwd=tmp_path)  # both complete: nothing to do
    assert again.returncode == 0 and (sweep / runs[0] / "checkpoints" / "2").stat().st_mtime_ns == saved
    assert (again.stderr + again.stdout).count("is complete (resume=auto): nothing to do") == 2
    # the same directory, another config (a sweep's job would get its own: its overrides name it): refused,
    # naming what differs
    other = evoctl(
        "train",
        *SMOKE,
        "lowlevel=pd",
        "seed=0",
        "resume=auto",
        "ppo.learning_rate=1e-3",
        f"hydra.run.dir='{sweep / runs[0]}'",  # quoted: the job's directory name holds "=" (Hydra's grammar)
        cwd=tmp_path,
    )
    assert other.returncode != 0 and "ppo.learning_rate=0.001 (saved: 0.0003)" in other.stderr + other.stdout
    fresh = evoctl(
        "train", *SMOKE, "lowlevel=pd", "seed=7", f"hydra.run.dir='{sweep / runs[0]}'", cwd=tmp_path
    )
    assert fresh.returncode != 0 and "already holds a run's checkpoints" in fresh.stderr
    # neither refused job rewrote the run's record of its own overrides
    assert "seed=0" in OmegaConf.load(sweep / runs[0] / ".hydra" / "overrides.yaml")


@pytest.mark.slow
def test_a_corrupt_checkpoint_is_named_and_the_earlier_one_resumes(tmp_path):
    run = tmp_path / "run"
    done = evoctl("train", *SMOKE, "lowlevel=pd", f"hydra.run.dir={run}", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    log = (run / "train.log").read_text()
    other = evoctl("train", *SMOKE, f"hydra.run.dir={run}", cwd=tmp_path, timeout=120)
    assert other.returncode == 1 and f"{run} already holds a run's checkpoints" in other.stderr
    assert (run / "train.log").read_text() == log  # a refused job leaves the run's log alone
    again = evoctl("train", f"resume={run}", cwd=tmp_path, timeout=120)
    assert again.returncode == 0
    assert f"{run} is complete (resume={run}): nothing to do" in again.stderr + again.stdout
    ignored = evoctl("train", f"resume={run}", "ppo.learning_rate=0.1", "seed=5", cwd=tmp_path, timeout=120)
    assert ignored.returncode != 0
    assert "these overrides would be ignored: ppo.learning_rate=0.1 seed=5" in ignored.stderr
    # the config it goes on with: the saved one, with this command's devices= ("job" is --cfg's, no override)
    shown = evoctl("train", f"resume={run}", "devices=1", "--cfg", "job", cwd=tmp_path)
    assert shown.returncode == 0, shown.stderr
    saved, printed = OmegaConf.load(run / "config.yaml"), OmegaConf.create(shown.stdout)
    assert printed.devices == 1 and printed.resume == str(run)
    assert OmegaConf.masked_copy(printed, ["env", "lowlevel", "ppo", "pgpe", "budget", "seed"]) == (
        OmegaConf.masked_copy(saved, ["env", "lowlevel", "ppo", "pgpe", "budget", "seed"])
    )
    package = evoctl("train", f"resume={run}", "--cfg", "job", "-p", "ppo", cwd=tmp_path)
    assert package.returncode == 0 and package.stdout.startswith("# @package ppo\n"), package.stderr
    assert OmegaConf.create(package.stdout) == saved.ppo
    summary = (run / "summary.json").read_text()
    (run / "summary.json").unlink()  # no longer complete: a resume would train, and check its batches
    for bad, message in [
        ("devices=0", "invalid config: devices must be"),
        ("devices=7", "must be divisible by the device count 7"),  # the saved batches, as the resume checks
        ("devices=${oc.env:EVOCTL_UNSET_VAR}", "devices=${oc.env:EVOCTL_UNSET_VAR}: "),
    ]:
        printed = evoctl("train", f"resume={run}", bad, "--cfg", "job", cwd=tmp_path)
        assert printed.returncode == 1 and message in printed.stderr and "Traceback" not in printed.stderr
    data = sorted(p for p in (run / "checkpoints" / "2" / "state").rglob("*") if p.parent.name == "d")
    data[0].write_bytes(data[0].read_bytes()[:100])

    (run / "summary.json").write_text(summary)  # complete, but its result does not read: not "nothing to do"
    complete = evoctl("train", f"resume={run}", cwd=tmp_path)
    assert complete.returncode != 0 and "nothing to do" not in complete.stderr + complete.stdout
    assert f"checkpoint 2 of {run} does not restore (" in complete.stderr
    (run / "summary.json").unlink()
    refused = evoctl("train", f"resume={run}", cwd=tmp_path)
    output = refused.stderr + refused.stdout
    assert refused.returncode != 0
    assert f"checkpoint 2 of {run} does not restore (" in output
    assert f"move {run / 'checkpoints' / '2'} aside to resume from checkpoint 1" in output
    assert "Traceback" not in output and "Event loop is closed" not in output
    assert len(refused.stderr.splitlines()) < 30  # Orbax's own report of it is hundreds of lines

    (run / "checkpoints" / "2").rename(tmp_path / "checkpoint-2-damaged")
    # config.yaml edited since checkpoint 1: resuming with it would change the run midway
    saved_config, versions = ((run / name).read_text() for name in ("config.yaml", "versions.json"))
    edited = OmegaConf.load(run / "config.yaml")
    edited.ppo.hidden_sizes = [16, 16]  # a shape: its restore would fail, as if the checkpoint were damaged
    edited.ppo.learning_rate = 0.01
    OmegaConf.save(edited, run / "config.yaml")
    changed = evoctl("train", f"resume={run}", cwd=tmp_path)
    assert changed.returncode != 0 and "Traceback" not in changed.stderr
    assert (
        f"{run / 'config.yaml'} is not the config checkpoint 1 was trained with (ppo.hidden_sizes=[16, 16] "
        "(checkpoint: [32, 32]), ppo.learning_rate=0.01 (checkpoint: " in changed.stderr
    )
    assert "does not restore" not in changed.stderr
    # nor printed as the config it goes on with
    shown = evoctl("train", f"resume={run}", "--cfg", "job", cwd=tmp_path)
    assert shown.returncode == 1 and "is not the config checkpoint 1 was trained with" in shown.stderr
    assert checkpoint.complete_steps(run) == [1] and (run / "versions.json").read_text() == versions
    (run / "config.yaml").write_text(saved_config)
    resumed = evoctl("train", f"resume={run}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert checkpoint.complete_steps(run) == [1, 2] and (run / "summary.json").is_file()
    # the resumes kept the run's record of how it was launched (theirs composed the defaults)
    assert OmegaConf.load(run / ".hydra" / "overrides.yaml") == [*SMOKE, "lowlevel=pd"]
    assert OmegaConf.load(run / ".hydra" / "config.yaml").lowlevel.name == "pd"

    # Orbax's own record of a save (not its data) damaged: one warning, not an ERROR each time it lists steps
    (run / "checkpoints" / "2" / "_CHECKPOINT_METADATA").write_text("garbage")
    (run / "summary.json").unlink()
    noted = evoctl("train", f"resume={run}", cwd=tmp_path)
    assert noted.returncode == 0 and (run / "summary.json").is_file()
    notices = [line for line in noted.stderr.splitlines() if "_CHECKPOINT_METADATA" in line]
    assert len(notices) == 1 and "is unreadable (Orbax's record of the save, not its data)" in notices[0]
    assert "ERROR" not in noted.stderr


@pytest.mark.parametrize(
    "signum, raised", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, train.Terminated)]
)
def test_a_stop_signal_while_deferred_or_discarded_is_raised_at_the_next_safe_point(signum, raised):
    default = train._StopSignals.DEFAULTS[signum]
    outer = signal.signal(signum, default)  # a pytest worker may hold another
    try:
        with train._StopSignals() as stop:
            with pytest.raises(KeyboardInterrupt) as got:
                with stop.deferred():  # a checkpoint being written
                    os.kill(os.getpid(), signum)
                    time.sleep(0.05)
                    finished = True  # the save goes on to its end
            assert finished and type(got.value) is raised  # Terminated is a KeyboardInterrupt too
        with train._StopSignals() as stop:
            reached = []
            with pytest.raises(KeyboardInterrupt) as got:
                with stop.deferred():
                    os.kill(os.getpid(), signum)
                    time.sleep(0.05)
                    reached.append("first deferred")
                    os.kill(os.getpid(), signum)  # a second one: at once, the save cut short
                    time.sleep(0.05)
                    reached.append("after the second")
            assert reached == ["first deferred"] and type(got.value) is raised
        with train._StopSignals() as stop:
            try:  # discarded, as Python does with one raised inside a callback (JAX's GC callback)
                os.kill(os.getpid(), signum)
                time.sleep(0.05)
            except KeyboardInterrupt:
                pass
            with pytest.raises(KeyboardInterrupt) as got:
                stop.check()
            assert type(got.value) is raised
        assert signal.getsignal(signum) is default  # the default, back
        signal.signal(signum, signal.SIG_IGN)
        with train._StopSignals():  # an ignored one (SIGINT of a job a script started with `&`) stays ignored
            os.kill(os.getpid(), signum)
            time.sleep(0.05)
        launchers = lambda *_: None  # a launcher's own handler (submitit's for SIGTERM) stays
        signal.signal(signum, launchers)
        with train._StopSignals():
            assert signal.getsignal(signum) is launchers
            os.kill(os.getpid(), signum)
            time.sleep(0.05)
    finally:
        signal.signal(signum, outer)


_SPINS_IN_XLA = """
import os, signal, sys, time
import jax, jax.numpy as jnp
from evoctl import train
signal.signal(signal.SIGINT, signal.default_int_handler)  # a background suite's children ignore it
step = lambda c: (c[0] + 1, jnp.sin(c[1]) + 1.0)
spin = jax.jit(lambda x, n: jax.lax.while_loop(lambda c: c[0] < n, step, (0, x))[1])
spin(jnp.ones(8), 1).block_until_ready()
with train._StopSignals(lambda how: f"the stop line: {how}"):
    if "dropped" in sys.argv:  # a first Ctrl-C handled inside a callback, which discarded its raise
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # the handler runs here and raises; the watcher reads the signal
        except KeyboardInterrupt:
            time.sleep(0.2)
    print("spinning", file=sys.stderr, flush=True)
    spin(jnp.ones(8), 2_000_000_000).block_until_ready()  # a minute or more inside one XLA call
print("returned", file=sys.stderr, flush=True)
"""


def test_a_second_ctrl_c_inside_a_long_xla_call_quits_at_once(tmp_path):
    """Python runs no handler while the main thread is inside an XLA call that does not return to it (here a
    loop; in a run, a compilation): the watcher thread says the run stops once XLA returns, and at a second
    Ctrl-C quits the process with the stop line and status 130."""
    child = subprocess.Popen(
        [sys.executable, "-c", _SPINS_IN_XLA],
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = [child.stderr.readline()]
        assert lines == ["spinning\n"], lines
        time.sleep(0.3)
        child.send_signal(signal.SIGINT)
        lines.append(child.stderr.readline())  # after the watcher's grace
        assert "Ctrl-C: the run stops once the call it is in returns (XLA cannot stop" in lines[-1], lines
        second = time.monotonic()
        child.send_signal(signal.SIGINT)
        rest = child.communicate(timeout=60)[1]
    finally:
        child.kill()
    assert child.returncode == 130 and time.monotonic() - second < 2 * train._StopSignals.GRACE_S + 5
    assert rest.splitlines() == ["the stop line: quit at once (a second Ctrl-C)"], rest


def test_a_ctrl_c_after_one_whose_raise_was_discarded_quits_at_once(tmp_path):
    """A first Ctrl-C handled inside a JAX callback (its KeyboardInterrupt discarded) while the main thread
    stays in a compilation: the second, unanswered, quits at once rather than only printing the note (which
    left a third Ctrl-C to quit)."""
    child = subprocess.Popen(
        [sys.executable, "-c", _SPINS_IN_XLA, "dropped"],
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stderr.readline() == "spinning\n"
        time.sleep(0.3)
        second = time.monotonic()
        child.send_signal(signal.SIGINT)
        rest = child.communicate(timeout=60)[1]
    finally:
        child.kill()
    assert child.returncode == 130 and time.monotonic() - second < train._StopSignals.GRACE_S + 5
    assert rest.splitlines() == ["the stop line: quit at once (a second Ctrl-C)"], rest


def test_the_stop_line_names_the_signal_and_the_resume_command(tmp_path):
    """A single run's line (the sweep's: the stopped multirun test); the SIGTERM one end to end below."""
    from evoctl.cli import _interrupted

    run = tmp_path / "run dir"
    run.mkdir()
    go_on = f"go on with: evoctl train resume={shlex.quote(str(run))}"
    assert _interrupted(run, []) == f"evoctl train: interrupted before its first checkpoint; {go_on}"
    stopped = _interrupted(run, [], how="terminated (SIGTERM)")
    assert stopped == f"evoctl train: terminated (SIGTERM) before its first checkpoint; {go_on}"


@pytest.mark.slow
def test_a_sigterm_before_the_first_checkpoint_says_how_to_go_on_and_resume_starts_over(tmp_path):
    # SIGTERM (a scheduler's stop, `kill`) goes the way of a Ctrl-C (the sweep test's), with its own status
    run = tmp_path / "run"
    args = ["train", *SMOKE, "lowlevel=pd", f"hydra.run.dir={run}"]
    fault = {"EVOCTL_FAULT_KILL_AFTER_SECTION": "0.ppo", "EVOCTL_FAULT_SIGNAL": "TERM"}
    stopped = evoctl(*args, cwd=tmp_path, env_extra=fault)
    assert stopped.returncode == 143 and "Traceback" not in stopped.stderr
    hint = f"terminated (SIGTERM) before its first checkpoint; go on with: evoctl train resume={run}"
    assert hint in stopped.stderr
    assert hint in (run / "train.log").read_text().splitlines()[-1]  # the log says how it ended, too
    assert checkpoint.complete_steps(run) == [] and "ppo,0," in (run / "metrics.csv").read_text()
    # TensorBoard's writer closed on the way out: every metric of metrics.csv is on disk
    rows = pd.read_csv(run / "metrics.csv")
    logged = {(key, int(step)) for key in rows if "/" in key for step in rows.sim_steps[rows[key].notna()]}
    assert set(tensorboard_points(run)[0]) == logged and logged

    resumed = evoctl("train", f"resume={run}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "no checkpoint yet: training it from the start" in resumed.stdout + resumed.stderr
    assert checkpoint.complete_steps(run) == [1, 2] and (run / "summary.json").is_file()
    rows = (run / "metrics.csv").read_text().splitlines()[1:]
    iterations = [tuple(r.split(",")[:3]) for r in rows]  # phase, section, iteration
    assert len(iterations) == len(set(iterations)) > 0  # the interrupted attempt's rows are gone
    shown, _ = tensorboard_points(run)
    assert len(shown) == len(set(shown))


def test_a_ctrl_c_while_a_phase_compiles_ahead_exits_with_its_status_not_an_abort(tmp_path):
    """The compiling thread, were the interpreter to finalize under it, would abort the process (status 134,
    "FATAL: exception not rethrown", in one of two runs before the fix): a stopped run leaves at once
    instead, with the Ctrl-C's line."""
    run = tmp_path / "run"
    fault = {
        "EVOCTL_FAULT_KILL_AFTER_SECTION": "compiling the PGPE phase (2 generations a chunk)",
        "EVOCTL_FAULT_SIGNAL": "INT",
    }
    stopped = evoctl("train", *SMOKE, f"hydra.run.dir={run}", cwd=tmp_path, env_extra=fault)
    assert stopped.returncode == 130, stopped.stderr[-3000:]
    assert "FATAL" not in stopped.stderr and "Traceback" not in stopped.stderr
    assert f"interrupted before its first checkpoint; go on with: evoctl train resume={run}" in stopped.stderr
    assert checkpoint.complete_steps(run) == []


@pytest.mark.slow
def test_resume_auto_in_a_new_default_run_directory_says_it_is_a_fresh_run(tmp_path):
    """A single run's default directory has the time in its name, so resume=auto there never finds a run:
    the log says so, and how to go on with one."""
    fresh = evoctl("train", *SMOKE, "lowlevel=pd", "budget.sections=1", "resume=auto", cwd=tmp_path)
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    (run,) = (tmp_path / "runs").iterdir()
    assert checkpoint.complete_steps(run) == [1]
    assert f"named by the time, is new ({run}): this is a fresh run" in fresh.stdout
    assert "give resume=<its directory>" in (run / "train.log").read_text()


def test_a_run_directory_in_use_is_refused_at_once(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text("- the running job's\n")
    with open(run / LOCK_FILE, "w") as lock:  # as a training there holds it
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.write("pid 1234 on elsewhere\n")
        lock.flush()
        refused = evoctl("train", *SMOKE, f"hydra.run.dir={run}", cwd=tmp_path, timeout=120)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert f"{run} is in use by pid 1234 on elsewhere" in refused.stderr
    assert not (run / "checkpoints").exists() and not (run / "config.yaml").exists()
    assert (run / ".hydra" / "overrides.yaml").read_text() == "- the running job's\n"  # its record kept
    assert not (run / "train.log").exists()  # opened at its first line, which a refused job never logs


@pytest.mark.parametrize("key", ["hydra.run.dir", "hydra.sweep.dir"])
def test_an_output_directory_at_a_file_is_refused_in_one_line(tmp_path, key):
    (tmp_path / "notes.txt").write_text("")
    sweep = ["-m"] if key == "hydra.sweep.dir" else []  # the directory Hydra would make
    for value in (tmp_path / "notes.txt", tmp_path / "notes.txt" / "run"):
        result = evoctl("train", *sweep, *SMOKE, f"{key}={value}", cwd=tmp_path, timeout=120)
        assert result.returncode == 1 and "Traceback" not in result.stderr
        assert f"{tmp_path / 'notes.txt'} is a file, not a directory" in result.stderr


def test_a_resume_waits_for_a_lock_held_from_another_host(tmp_path):
    """NFS keeps a crashed node's lock until the node's lease ends: a requeued job (resume=auto) waits for a
    lock held from another host, up to EVOCTL_LOCK_WAIT_S, then trains; or is refused once that is over."""
    run = tmp_path / "run"
    run.mkdir()
    args = ["train", *SMOKE, "lowlevel=pd", "budget.sections=1", "resume=auto", f"hydra.run.dir={run}"]
    lock = open(run / LOCK_FILE, "w")  # noqa: SIM115 (released mid-test, while the second job waits)
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    lock.write(f"pid 1234 on {socket.gethostname()}\n")  # alive: its kernel would have dropped it
    lock.flush()
    here = evoctl(*args, cwd=tmp_path, env_extra={"EVOCTL_LOCK_WAIT_S": "300"}, timeout=120)
    assert here.returncode == 1 and f"in use by pid 1234 on {socket.gethostname()}, training there now;" in (
        here.stderr
    )
    lock.seek(0)
    lock.truncate()
    lock.write("pid 1234 on crashed-node\n")
    lock.flush()
    short = evoctl(*args, cwd=tmp_path, env_extra={"EVOCTL_LOCK_WAIT_S": "3"}, timeout=120)
    assert short.returncode == 1 and "Traceback" not in short.stderr
    assert "in use by pid 1234 on crashed-node, training there now (after waiting 3 s)" in short.stderr
    assert "not on this host: waiting up to 3 s" in (run / "train.log").read_text()
    assert "this is a fresh run" not in short.stdout  # resume=auto in a hydra.run.dir given: no note

    env = {**os.environ, "JAX_PLATFORMS": "cpu", "EVOCTL_LOCK_WAIT_S": "300"}
    with open(tmp_path / "out.txt", "w") as out:
        job = subprocess.Popen(
            [sys.executable, "-m", "evoctl", *args], cwd=tmp_path, env=env, stdout=out, stderr=out
        )
        try:
            for _ in range(600):  # until it waits (its start-up is seconds, more on a loaded machine)
                if "waiting up to 300 s" in (run / "train.log").read_text() or job.poll() is not None:
                    break
                time.sleep(0.2)
            assert job.poll() is None, (tmp_path / "out.txt").read_text()[-3000:]
            assert (
                "waiting up to 300 s" in (run / "train.log").read_text()
            )  # not a start-up slower than 120 s
            lock.close()  # the lease ends
            assert job.wait(timeout=300) == 0, (tmp_path / "out.txt").read_text()[-3000:]
        finally:
            job.kill()
            lock.close()
    assert "lock acquired after" in (run / "train.log").read_text()
    assert checkpoint.complete_steps(run) == [1] and (run / "summary.json").is_file()
    assert (run / LOCK_FILE).read_text().startswith(f"pid {job.pid} on ")


@pytest.mark.slow
def test_a_sweep_over_another_key_gives_each_job_its_own_directory(tmp_path):
    sweep = tmp_path / "sweep"
    args = ["-m", *SMOKE, "lowlevel=pd", "budget.sections=1", "ppo.learning_rate=0.0001,0.0003", "seed=0"]
    result = evoctl("train", *args, "devices=1", f"hydra.sweep.dir={sweep}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert runs == [  # env, lowlevel, seed and devices are not repeated
        "reacher1d-pd-seed0+budget.sections=1+budget=smoke+ppo.learning_rate=0.0001",
        "reacher1d-pd-seed0+budget.sections=1+budget=smoke+ppo.learning_rate=0.0003",
    ]
    for name, rate in zip(runs, (1e-4, 3e-4), strict=True):
        assert checkpoint.complete_steps(sweep / name) == [1]
        assert f"learning_rate: {rate}" in (sweep / name / "config.yaml").read_text()
    # such a directory (with "+" and "=") is what resume= is given, unquoted
    again = evoctl("train", f"resume={sweep / runs[0]}", cwd=tmp_path, timeout=120)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "is complete (resume=" in again.stdout + again.stderr


@pytest.mark.parametrize(
    "value",
    ["/a b/c=d,e", "/x(y)[z]", "/ü", "/it's", "/end\\", "/a\\'b", '/q"q', "/tmp/run_1/a-b.c", "/1e3", "/"],
)
def test_hydra_quoting_gives_back_any_directory_name(value):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from evoctl.cli import _hydra_quoted

    override = OverridesParser.create().parse_override(f"hydra.sweep.dir={_hydra_quoted(value)}")
    assert override.value() == value


def test_resume_of_a_run_cannot_be_swept(tmp_path):
    swept = evoctl("train", "-m", "seed=0,1", f"resume={tmp_path}", cwd=tmp_path, timeout=120)
    assert swept.returncode != 0 and "cannot be swept" in swept.stderr and "resume=auto" in swept.stderr
    assert "Traceback" not in swept.stderr


def test_a_diverging_run_is_warned_of_and_its_summary_stays_strict_json(tmp_path):
    """A learning rate of 1e30 passes every range check and turns PPO's losses into NaN: one warning naming
    the section and phase, another at the end; summary.json has null where JSON has no NaN."""
    run = tmp_path / "run"
    result = evoctl(
        "train", *SMOKE, "lowlevel=pd", "ppo.learning_rate=1e30", f"hydra.run.dir={run}", cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stderr + result.stdout
    assert output.count("training has diverged") == 1
    assert "train/ppo/policy_loss, train/ppo/value_loss went non-finite in section 1/2's ppo phase" in output
    assert "the final evaluation's return is nan" in output

    def no_constants(name):
        raise AssertionError(f"summary.json holds {name}, which is not JSON")

    summary = json.loads((run / "summary.json").read_text(), parse_constant=no_constants)
    assert summary["eval/return"] is None and summary["eval/episodes"] == 4
    # the NaN physics is reset and counted per update: at most one reset per env and high-level step of it
    # (16 envs x 8 steps), where each row held its chunk's total (4 updates' worth) before
    resets = pd.read_csv(run / "metrics.csv").query("phase == 'ppo'")["train/nan_resets"]
    assert resets.sum() > 0 and resets.max() <= 16 * 8


def test_a_budget_that_rounds_far_from_its_hl_steps_says_what_it_trains(tmp_path):
    """Whole PPO updates, at least one a section: budget.hl_steps=1 trains 2 x 128 high-level steps."""
    result = evoctl("train", *SMOKE, "lowlevel=pd", "budget.hl_steps=1", f"hydra.run.dir={tmp_path / 'r'}")
    assert result.returncode == 0, result.stderr[-3000:]
    said = "budget.hl_steps=1 trains 256 high-level steps: whole PPO updates of ppo.num_envs x ppo.num_steps"
    assert f"{said} = 128, at least one a section (2 sections)" in result.stderr + result.stdout
    plain = (tmp_path / "r" / "train.log").read_text()
    assert plain.count("budget.hl_steps=") == 1

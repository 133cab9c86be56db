"""scripts/gpu_results.sh, dry-run on the CPU: the device call it is written for has no second chance.

What must hold there: runs train, the eval's time is kept for it (runs still going when the reserve for the
runs started comes due are stopped), eval scores what was trained, and $OUT holds at most 8 files (all the
device machine returns), the logs and run directories packed without their checkpoints. And
scripts/determinism.py, which asks the card whether an env's physics agrees bit for bit between processes:
on the CPU it must.
"""

import json
import re
import tarfile

from evoctl_cli import SCRIPTS, run_gpu_script, run_python


def test_gpu_results_trains_keeps_the_eval_time_and_returns_few_files(tmp_path):
    out = tmp_path / "out"
    # Trainings far longer than the budget (a section every 512 high-level steps, 2000 of them): run 1 starts
    # with 250 - 90 - 20 = 140 s, run 2 with 120 s; once both run the eval needs 90 + 2 x 20 s, so run 1 is
    # stopped at about 120 s rather than at its own 140 s timeout, and the eval gets about 130 s. (On a
    # loaded 2-core machine a run's first checkpoint came later than 80 s after its start.)
    proc = run_gpu_script(
        "gpu_results.sh",
        tmp_path,
        timeout=600,
        ENVS="reacher1d",
        METHODS="torque pd",
        JOBS="2",
        SEEDS="0",
        TRAIN_ARGS="budget=smoke budget.hl_steps=1024000 budget.sections=2000",
        EPISODES="4",
        RUN_S="5",
        EVAL_S="90",
        EVAL_RUN_S="20",
        BUDGET_S="250",
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "stopping the runs still going at" in proc.stdout, proc.stdout
    assert "the eval of 2 runs needs 130 s" in proc.stdout, proc.stdout
    assert "reacher1d-torque-seed0: rc 143" in proc.stdout, proc.stdout  # stopped, not its timeout's 124
    # its timeout, or the stop: obeyed (143), or killed 15 s after it on a loaded machine (137, seen when
    # the gpu_bench dry run ran beside this one)
    assert re.search(r"reacher1d-pd-seed0: rc (124|137|143) ", proc.stdout), proc.stdout
    assert "eval: rc 0" in proc.stdout, proc.stdout
    returned = sorted(p.name for p in out.iterdir())
    assert returned == [
        "aggregate.csv",
        "curves.png",
        "differences.csv",
        "episodes.csv",
        "results.tgz",
        "scores.png",
        "summary.csv",
        "table.md",
    ]
    assert "| reacher1d |" in (out / "table.md").read_text()
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0].split(",")[4] == "n_unfinished"
    assert sorted(row.split(",")[:5] for row in summary[1:]) == [  # both scored, by their latest checkpoints
        ["reacher1d", method, "1", "1", "1"] for method in ("pd", "torque")
    ]
    with tarfile.open(out / "results.tgz") as tgz:
        names = tgz.getnames()
    assert "./runs/reacher1d-torque-seed0/.hydra/config.yaml" in names
    assert "./reacher1d-torque-seed0.log" in names and "./eval.log" in names
    assert not any("checkpoints" in name for name in names)


def test_gpu_results_returns_no_earlier_table_when_its_eval_fails(tmp_path):
    """A kept WORK holds an earlier call's table and two complete runs, one in the eval's cache; this call
    starts neither the one of its seed nor the other (too little time), and its eval fails: $OUT gets
    results.tgz but no table, and the script's exit status is the eval's."""
    stale = tmp_path / "work" / "eval"
    stale.mkdir(parents=True)
    (stale / "table.md").write_text("| an earlier call's table |\n")
    cache = "kept,/w/runs/reacher1d-pd-seed1,\n"  # an earlier eval rolled out that run
    (stale / "episode_cache.csv").write_text(cache)
    for name in ("reacher1d-torque-seed0", "reacher1d-pd-seed1"):
        complete = tmp_path / "work" / "runs" / name
        complete.mkdir(parents=True)
        (complete / "summary.json").write_text("{}\n")
    proc = run_gpu_script(
        "gpu_results.sh", tmp_path, timeout=300, ENVS="reacher1d", METHODS="torque pd", SEEDS="0",
        RUN_S="100000", EPISODES="oops", BUDGET_S="200",
    )  # fmt: skip
    assert proc.returncode != 0 and "reacher1d-pd-seed0: not started" in proc.stdout, proc.stdout
    assert "reacher1d-torque-seed0: complete in WORK, not started" in proc.stdout, proc.stdout
    # the reserve counts the cached one at 3 s and the other at EVAL_RUN_S
    assert "runs already in WORK: 2, 1 of them in the eval's cache" in proc.stdout, proc.stdout
    assert not (tmp_path / "work" / "reacher1d-torque-seed0.log").exists()  # no training was run for it
    assert "an earlier call's table" not in proc.stdout
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["results.tgz"]
    assert not (stale / "table.md").exists() and (stale / "episode_cache.csv").read_text() == cache
    with tarfile.open(tmp_path / "out" / "results.tgz") as tgz:
        assert "./eval.log" in tgz.getnames()


def test_determinism_script_finds_the_cpu_reproducible():
    proc = run_python(
        str(SCRIPTS / "determinism.py"),
        *("--env", "reacher1d", "--batch", "8", "--steps", "20", "--processes", "2"),
        "--xla-flags=--xla_gpu_deterministic_ops=true",  # a GPU flag; the CPU's XLA accepts and ignores it
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    checksums = {line.split("'checksum': ")[1].split(",")[0] for line in lines if line.startswith("process ")}
    assert len(checksums) == 1 and len(lines) == 3, proc.stdout
    verdict = "--xla_gpu_deterministic_ops=true': the same in every process and call"
    assert lines[-1].endswith(verdict), proc.stdout


def test_step_ops_counts_the_ops_a_substep_adds_and_the_lean_carry_removes(tmp_path):
    """scripts/step_ops.py on reacher1d: the bi-level substep compiles to more ops than the raw step (its
    whole state carried and written out), and BiLevelEnv.lean_carry to fewer than the plain substep."""
    out = tmp_path / "ops.json"
    proc = run_python(str(SCRIPTS / "step_ops.py"), "--env", "reacher1d", "--batch", "8", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    assert "| **all** |" in proc.stdout, proc.stdout
    record = json.loads(out.read_text())
    raw, plain, lean = (
        sum(record[k].values()) for k in ("raw_step", "bilevel_substep", "bilevel_substep_lean_carry")
    )
    assert 0 < raw < plain and lean < plain, (raw, plain, lean)

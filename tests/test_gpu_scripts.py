"""scripts/gpu_results.sh, dry-run on the CPU: the device call it is written for has no second chance.

What must hold there: runs train, eval scores what finished, and $OUT holds at most 8 files (all the device
machine returns), the logs and run directories packed without their checkpoints.
"""

import tarfile

from evoctl_cli import run_gpu_script


def test_gpu_results_trains_evaluates_and_returns_few_files(tmp_path):
    out = tmp_path / "out"
    proc = run_gpu_script(
        "gpu_results.sh",
        tmp_path,
        timeout=600,
        ENVS="reacher1d",
        METHODS="torque pd",
        JOBS="2",
        SEEDS="0",
        TRAIN_ARGS="budget=smoke",
        EPISODES="4",
        RUN_S="5",
        EVAL_S="200",
        BUDGET_S="500",
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for name in ("reacher1d-torque-seed0", "reacher1d-pd-seed0"):  # JOBS=2
        assert f"{name}: rc 0" in proc.stdout, proc.stdout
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
    assert (out / "summary.csv").read_text().count("reacher1d,") == 2
    with tarfile.open(out / "results.tgz") as tgz:
        names = tgz.getnames()
    assert "./runs/reacher1d-torque-seed0/summary.json" in names
    assert "./reacher1d-torque-seed0.log" in names and "./eval.log" in names
    assert not any("checkpoints" in name for name in names)

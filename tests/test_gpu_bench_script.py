"""scripts/gpu_bench.sh, dry-run on the CPU at test sizes: the device call it is written for is scarce, so
every step must run there the first time, and $OUT must hold at most the 8 files the device machine returns.
Its first step is `scripts/bench.py --smoke`, whose figures are checked here too (one run of the bench, not
two).

Its own file: `make test` hands files to its two workers, and this one takes minutes.
"""

import json
import tarfile

from evoctl_cli import run_gpu_script


def _check_bench(result: dict, table: str) -> None:
    """bench.py's JSON and table of the smoke sizes: every figure reported, the ratios and shares sane."""
    assert result["env"] == "reacher1d"
    assert result["environment"]["packages"]["jax"] == result["jax"]
    assert result["environment"]["packages"]["mujoco-mjx"]
    for name in ("raw_pgpe_batch", "pgpe_phase", "raw_ppo_batch", "ppo_rollouts", "ppo_phase"):
        assert result[name]["sim_steps_per_s"] > 0 and result[name]["compile_s"] > 0, name
    assert result["pgpe_phase"]["batch"] == result["raw_pgpe_batch"]["batch"] == 32
    assert 0 < result["pgpe_ratio"] and 0 < result["ppo_ratio"]
    # The rollouts are part of the PPO phase, so they take a share of its time (with timing noise around 1).
    # (a chunk that compiled on every call, its state handed back in another layout, made it 0.1%)
    assert 0.05 < result["ppo_rollout_share"] < 1.5
    assert "PGPE / raw" in table and "PPO / raw" in table and "| PGPE phase | 32 |" in table
    assert "| PPO rollouts alone | 32 |" in table
    # reacher1d's episodes (63 high-level steps) outlast the smoke's 2 rollouts of 10: no auto-reset
    assert result["ppo_rollouts"]["dones_per_hl_step"] == result["ppo_rollouts"]["hl_steps_with_a_done"] == 0
    # reacher1d's one unlimited hinge has no constraint rows: no note that its raw rate depends on the states
    assert result["solver"] == {"iterations": 100, "ls_iterations": 50, "constraint_rows": 0}
    assert "solver iterates" not in table


def test_gpu_bench_runs_every_step_and_returns_few_files(tmp_path):
    """Every step of scripts/gpu_bench.sh at test sizes (the triton step needs a GPU and is skipped)."""
    out = tmp_path / "out"
    proc = run_gpu_script(
        "gpu_bench.sh",
        tmp_path,
        timeout=1000,
        ENV="reacher1d",
        BENCH_ARGS="--smoke",
        TRAIN_ARGS="budget=smoke",
        DET_ARGS="--batch 8 --steps 20",
        # not the default's (no start pool, the full carry, unroll 4): minutes of CPU compile; unroll 2's PPO
        # programs are the unroll=2 variant's, lean_carry=true's (the default) the plain one's, from the cache
        PPO_VARIANTS="substep_unroll=2 lean_carry=true",
        BUDGET_S="900",
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for step in ("bench", "train_cold", "determinism", "determinism_ops", "bench_variants", "bench_pd"):
        assert f"{step}: rc 0" in proc.stdout, proc.stdout
    assert "train_warm: rc 0" in proc.stdout
    assert not any(f"bench_{flag}" in proc.stdout for flag in ("triton", "detops", "cmdbuf")), proc.stdout
    returned = sorted(p.name for p in out.iterdir())
    assert len(returned) <= 8 and "gpu_bench.tgz" in returned, returned
    assert "bench_reacher1d_profile.md" in returned and "bench_reacher1d_variants.md" in returned
    steps = (out / "steps.txt").read_text()
    assert "bench: rc 0" in steps and "train_warm: rc 0" in steps and '"wall_s"' in steps
    # determinism.py's verdicts come back in steps.txt, not only in the .tgz
    assert steps.count("the same in every process and call") == 2, steps
    with tarfile.open(out / "gpu_bench.tgz") as tgz:
        names = tgz.getnames()
        bench, variants = (
            json.load(tgz.extractfile(f"./bench_reacher1d{suffix}.json")) for suffix in ("", "_variants")
        )
    assert "./runs/reacher1d-mlp-seed0/summary.json" in names
    assert not any("checkpoints" in name or "_trace" in name for name in names)
    _check_bench(bench, (out / "bench_reacher1d.md").read_text())
    # the A/B step: both phases with the scan unrolled and with the lean carry, the PPO phase with a PPO
    # variant, beside the plain ones
    table = (out / "bench_reacher1d_variants.md").read_text()
    assert variants["raw_ppo_batch"] is None and variants["pgpe_phase"]["sim_steps_per_s"] > 0  # --no-raw
    for variant in ("unroll=2", "lean_carry", "substep_unroll=2", "lean_carry=true"):
        assert variants["ppo_variants"][variant]["ppo_phase"]["sim_steps_per_s"] > 0, variant
        assert f"| PPO phase, {variant} | 32 |" in table, table
    # the unroll is the bi-level step's, shared by PGPE: its PGPE phase is timed too (pop 8 x 4 rollouts)
    assert variants["ppo_variants"]["unroll=2"]["pgpe_phase"]["sim_steps_per_s"] > 0
    assert "| PGPE phase, unroll=2 | 32 |" in table and "| PGPE phase, lean_carry | 32 |" in table, table
    assert variants["ppo_variants"]["substep_unroll=2"]["pgpe_phase"] is None  # a PPO variant: PPO alone


def test_gpu_bench_steps_runs_only_the_steps_named(tmp_path):
    """STEPS picks steps by name (a short call for what an earlier one did not reach); the rest do not run."""
    proc = run_gpu_script(
        "gpu_bench.sh",
        tmp_path,
        timeout=300,
        ENV="reacher1d",
        STEPS="determinism",
        DET_ARGS="--batch 8 --steps 20",
        BUDGET_S="200",
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    steps = (tmp_path / "out" / "steps.txt").read_text()
    assert steps.startswith("determinism: rc 0") and steps.count(": rc ") == 1, steps
    assert "the same in every process and call" in steps, steps

"""scripts/bench.py --smoke: the performance harness runs end to end on the CPU and reports every figure."""

import json

from evoctl_cli import SCRIPTS, run_python


def test_bench_smoke_writes_rates_ratios_and_compile_times(tmp_path):
    out = tmp_path / "bench"
    proc = run_python(
        str(SCRIPTS / "bench.py"), "--smoke", "--ppo-variant", "start_pool=false", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.with_suffix(".json").read_text())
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
    table = out.with_suffix(".md").read_text()
    assert "PGPE / raw" in table and "PPO / raw" in table and "| PGPE phase | 32 |" in table
    assert "| PPO rollouts alone | 32 |" in table
    # reacher1d's episodes (63 high-level steps) outlast the smoke's 2 rollouts of 10: no auto-reset
    assert result["ppo_rollouts"]["dones_per_hl_step"] == result["ppo_rollouts"]["hl_steps_with_a_done"] == 0
    variant = result["ppo_variants"]["start_pool=false"]
    assert variant["ppo_phase"]["sim_steps_per_s"] > 0 and "| PPO phase, start_pool=false | 32 |" in table
    assert "PPO / raw with start_pool=false" in table

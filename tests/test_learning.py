"""Learning probes: a small budget must clearly beat the random reference (numbers in docs/results.md)."""

import json

import pytest
from evoctl_cli import run_evoctl

from evoctl.config import EnvConfig
from evoctl.evaluate import compute_random_return

EPISODES = 64


@pytest.mark.slow
def test_ppo_with_pd_learns_reacher1d_at_budget_small(tmp_path):
    run = tmp_path / "run"
    result = run_evoctl(
        "train",
        "env=reacher1d",
        "lowlevel=pd",
        "budget=small",
        f"budget.eval_episodes={EPISODES}",
        f"hydra.run.dir={run}",
        timeout=1200,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    trained = json.loads((run / "summary.json").read_text())["eval/return"]
    random_return, _ = compute_random_return(EnvConfig(name="reacher1d"), seed=0, episodes=EPISODES)
    # measured 2026-12-14 (CPU): trained -189.9 against random -252.8 over 64 episodes
    assert trained > random_return + 30.0, (trained, random_return)

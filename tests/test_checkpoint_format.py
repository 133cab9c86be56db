"""Runs saved by an older evoctl (checkpoint format 1, before PPO's reward normalization) still restore,
evaluate and resume as they ran."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from evoctl import checkpoint, sharding  # noqa: E402
from evoctl.config import TrainConfig, to_dict, to_train_config, upgrade_saved_config  # noqa: E402
from evoctl.train import Trainer, restore_train_state  # noqa: E402


def test_a_config_saved_before_a_key_existed_gets_the_value_it_ran_with():
    saved = to_dict(TrainConfig())
    del saved["ppo"]["normalize_reward"]
    assert to_train_config(upgrade_saved_config(saved)).ppo.normalize_reward is False
    assert "normalize_reward" not in saved["ppo"]  # not modified in place
    current = to_dict(TrainConfig())
    assert to_train_config(upgrade_saved_config(current)).ppo.normalize_reward is True


def test_a_format_1_checkpoint_restores_with_the_reward_statistics_from_the_template(tmp_path, monkeypatch):
    cfg = TrainConfig()
    trainer = Trainer(cfg)
    state = trainer.init(jax.random.PRNGKey(3))
    legacy = state.replace(ppo=state.ppo.replace(return_normalizer=None, return_trace=None))
    monkeypatch.setattr(checkpoint, "FORMAT", 1)
    saver = checkpoint.RunCheckpointer(tmp_path)
    saver.save(1, sharding.to_host(legacy), {"counters": {}})
    saver.close()
    monkeypatch.undo()

    _, meta = checkpoint.restore(tmp_path, 1)
    assert checkpoint.format_of(meta) == 1
    template = trainer.init(jax.random.PRNGKey(0))
    restored, _ = restore_train_state(tmp_path, 1, template)
    for got, want in zip(
        jax.tree.leaves(restored.ppo.params), jax.tree.leaves(state.ppo.params), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(restored.ppo.env_state.obs, state.ppo.env_state.obs)
    np.testing.assert_array_equal(restored.ppo.return_trace, template.ppo.return_trace)
    assert restored.ppo.return_normalizer.var.shape == (1,)

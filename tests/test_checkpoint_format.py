"""Runs saved by an older evoctl (checkpoint format 1, before PPO's reward normalization) still restore,
evaluate and resume as they ran."""

import dataclasses
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import orbax.checkpoint as ocp  # noqa: E402
import pytest  # noqa: E402

from evoctl import checkpoint, sharding  # noqa: E402
from evoctl.config import (  # noqa: E402
    TrainConfig,
    keys_added_since,
    to_dict,
    to_train_config,
    upgrade_saved_config,
)
from evoctl.train import Trainer, _check_same_run, _checked_meta, restore_train_state  # noqa: E402


@pytest.mark.parametrize(
    "group, key, ours, ran_with",
    [
        ("ppo", "normalize_reward", True, False),
        ("ppo", "start_pool", True, False),
        ("budget", "pgpe_chunks", 2, 1),
        ("ppo", "lean_carry", True, False),
        ("anneal", "end", 0.875, 1.0),  # an older run's schedule ended with training
    ],
)
def test_a_config_saved_before_a_key_existed_gets_the_value_it_ran_with(group, key, ours, ran_with):
    current = to_dict(TrainConfig())
    current[group][key] = ours  # today's value (a default, or budget=small's pgpe_chunks)
    saved = {**current, group: {k: v for k, v in current[group].items() if k != key}}
    assert getattr(getattr(to_train_config(upgrade_saved_config(saved)), group), key) == ran_with
    assert key not in saved[group]  # not modified in place
    assert getattr(getattr(to_train_config(upgrade_saved_config(current)), group), key) == ours
    assert keys_added_since(saved) == {f"{group}.{key}"} and keys_added_since(current) == set()


def test_a_format_2_run_restores_without_a_start_pool(tmp_path):
    """Format 2 predates ppo.start_pool: its config upgrades to start_pool=false, whose env state (and so
    the template) has no pool, the state format 2 saved."""
    saved = to_dict(TrainConfig())
    del saved["ppo"]["start_pool"]
    trainer = Trainer(to_train_config(upgrade_saved_config(saved)))
    state = trainer.init(jax.random.PRNGKey(3))
    assert state.ppo.env_state.starts is None and state.ppo.env_state.starts_used is None
    ckpt = checkpoint.RunCheckpointer(tmp_path)
    ckpt.save(1, sharding.to_host(state), {"counters": {}})
    ckpt.close()
    # the meta as format 2 wrote it
    restored, _ = restore_train_state(tmp_path, 1, trainer.init(jax.random.PRNGKey(0)), {"format": 2})
    np.testing.assert_array_equal(restored.ppo.env_state.obs, state.ppo.env_state.obs)
    assert restored.ppo.env_state.starts is None


@pytest.mark.parametrize("key", ["normalize_reward", "start_pool"])
def test_resume_auto_takes_an_older_run_for_the_same_config(tmp_path, key):
    """A sweep relaunched with resume=auto after the upgrade: today's default (true) is not a difference
    from a run that could not have saved the key; a key it did save still is."""
    saved = to_dict(TrainConfig())
    del saved["ppo"][key]
    old_run = to_train_config(upgrade_saved_config(saved))
    _check_same_run(TrainConfig(), old_run, tmp_path, keys_added_since(saved))
    with pytest.raises(SystemExit, match=f"ppo.{key}=True"):
        _check_same_run(TrainConfig(), old_run, tmp_path, set())


def test_resume_auto_refuses_an_older_run_an_added_key_is_asked_away_from_its_default_for(tmp_path):
    """`anneal.end=0.875` on the command line over a run saved before the key: the run ended its anneal
    with training (1), so going on would drop the request silently; at the default it resumes."""
    saved = to_dict(TrainConfig())
    del saved["anneal"]["end"]
    old_run, added = to_train_config(upgrade_saved_config(saved)), keys_added_since(saved)
    _check_same_run(TrainConfig(), old_run, tmp_path, added)
    asked = dataclasses.replace(TrainConfig(), anneal=dataclasses.replace(TrainConfig().anneal, end=0.875))
    with pytest.raises(SystemExit, match=r"anneal.end=0.875 \(saved: 1.0\)"):
        _check_same_run(asked, old_run, tmp_path, added)
    # lean_carry, whose default (true) is not what an older run ran with (false): at the default, resumed
    del saved["ppo"]["lean_carry"]
    old_run, added = to_train_config(upgrade_saved_config(saved)), keys_added_since(saved)
    _check_same_run(TrainConfig(), old_run, tmp_path, added)


def test_resume_auto_takes_a_run_split_into_other_chunks_and_goes_on_with_its_own(tmp_path):
    """ppo_chunks and pgpe_chunks change only where a run reports (bit for bit: test_evocontrol), so a sweep
    relaunched after budget=small's ppo_chunks changed from 2 to 3 still resumes; other budget keys do not."""
    saved = TrainConfig()
    ours = dataclasses.replace(saved, budget=dataclasses.replace(saved.budget, ppo_chunks=3, pgpe_chunks=2))
    _check_same_run(ours, saved, tmp_path, set())
    other = dataclasses.replace(ours, budget=dataclasses.replace(ours.budget, sections=4))
    with pytest.raises(SystemExit, match=r"\(budget.sections=4 \(saved: 8\)\);"):
        _check_same_run(other, saved, tmp_path, set())


def test_a_format_1_checkpoint_restores_with_the_reward_statistics_from_the_template(tmp_path):
    cfg = TrainConfig()
    trainer = Trainer(cfg)
    state = trainer.init(jax.random.PRNGKey(3))
    legacy = state.replace(ppo=state.ppo.replace(return_normalizer=None, return_trace=None))
    # As evoctl before formats wrote it: the state's leaves by position, and a meta without "format".
    saveable = checkpoint._to_saveable(sharding.to_host(legacy))
    args = ocp.args.Composite(state=ocp.args.StandardSave(saveable), meta=ocp.args.JsonSave({"counters": {}}))
    with ocp.CheckpointManager((tmp_path / checkpoint.CHECKPOINT_DIR).resolve()) as manager:
        manager.save(1, args=args)
        manager.wait_until_finished()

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


def test_a_checkpoint_of_a_newer_format_is_refused(tmp_path):
    with pytest.raises(ValueError, match="written by a newer evoctl"):
        restore_train_state(tmp_path, 1, None, {"format": checkpoint.FORMAT + 1})
    # a resume says so before reading the meta's other keys (a newer one may have renamed them)
    meta = {"format": checkpoint.FORMAT + 1, "config": to_dict(TrainConfig())}
    args = ocp.args.Composite(state=ocp.args.StandardSave({"x": np.zeros(2)}), meta=ocp.args.JsonSave(meta))
    with ocp.CheckpointManager((tmp_path / checkpoint.CHECKPOINT_DIR).resolve()) as manager:
        manager.save(1, args=args)
        manager.wait_until_finished()
    with pytest.raises(SystemExit, match=f"checkpoint 1 of {tmp_path} was written by a newer evoctl"):
        _checked_meta(TrainConfig(), tmp_path, 1)


def test_a_meta_without_its_counters_is_refused_with_the_earlier_checkpoint_named(tmp_path):
    """A meta that reads but lacks the counters a resume goes on from (`{}`, written over by hand): one line
    naming it, not a KeyError out of the training loop."""
    meta = {"format": checkpoint.FORMAT, "config": to_dict(TrainConfig())}
    with ocp.CheckpointManager((tmp_path / checkpoint.CHECKPOINT_DIR).resolve()) as manager:
        for step, step_meta in ((1, {**meta, "counters": {"sim_steps": 1}}), (2, meta)):
            args = ocp.args.Composite(
                state=ocp.args.StandardSave({"x": np.zeros(2)}), meta=ocp.args.JsonSave(step_meta)
            )
            manager.save(step, args=args)
        manager.wait_until_finished()
    refusal = "checkpoint 2 of .* does not restore .*its meta has no counters"
    with pytest.raises(SystemExit, match=refusal) as err:
        _checked_meta(TrainConfig(), tmp_path, 2)
    assert "resume from checkpoint 1" in str(err.value)
    with pytest.raises(SystemExit, match="its meta has no counters ppo_steps, ppo_sim_steps, pgpe_sim_steps"):
        _checked_meta(TrainConfig(), tmp_path, 1)


def test_a_checkpoint_of_another_batch_is_refused_naming_the_leaf(tmp_path):
    """Orbax restores a leaf at the shape it was saved with, whatever the template says: a checkpoint of
    another `ppo.num_envs` (its meta edited, or config.yaml's) must stop at the restore, in one line naming
    the leaf, not later inside a jitted step."""
    cfg = TrainConfig()
    state = Trainer(cfg).init(jax.random.PRNGKey(0))
    saver = checkpoint.RunCheckpointer(tmp_path)
    saver.save(1, sharding.to_host(state), {"counters": {}})
    saver.close()
    wider = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=2 * cfg.ppo.num_envs))
    template = jax.eval_shape(Trainer(wider).init, jax.random.PRNGKey(0))
    n = cfg.ppo.num_envs
    refusal = rf"its leaf \.ppo\.\S+ has shape \({n},\S* where this config has \({2 * n},"
    with pytest.raises(ValueError, match=refusal):
        restore_train_state(tmp_path, 1, template)
    restored, _ = restore_train_state(tmp_path, 1, jax.eval_shape(Trainer(cfg).init, jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(restored.ppo.env_state.obs, state.ppo.env_state.obs)

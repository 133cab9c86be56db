"""The bi-level step (Algorithm 1), the episode split, auto-reset and NaN handling."""

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoctl.controllers import make_controller
from evoctl.envs import make_env
from evoctl.envs.bilevel import BiLevelEnv, VecBiLevelEnv, _is_nan_state, rollout_returns


@pytest.fixture(scope="module")
def env():
    return make_env("reacher1d")


@functools.cache
def pendulum_bilevel() -> BiLevelEnv:
    """inverted_pendulum under raw torques, which falls within a few high-level steps at full torque."""
    env = make_env("inverted_pendulum")
    return BiLevelEnv(env, make_controller("torque", env))


@functools.cache
def pendulum_vec(start_pool: bool) -> tuple[Callable, Callable]:
    """The jitted reset and step of four pendulum envs, compiled once for the tests that share them."""
    vec = VecBiLevelEnv(pendulum_bilevel(), num_envs=4, start_pool=start_pool)
    return jax.jit(vec.reset), jax.jit(vec.step)


def test_torque_is_16_repeated_torques_and_the_reward_their_sum(env):
    bilevel = BiLevelEnv(env, make_controller("torque", env))
    action = jnp.array([0.7])

    @jax.jit
    def both(key):
        sim = env.reset(key)
        stepped, reward = bilevel.hl_step(sim, action, {}, jnp.float32(1.0))

        def step(state, _):  # a loop, as in the high-level step: one simulator step traced, not 16
            state = env.step(state, action)
            return state, state.reward

        manual, rewards = jax.lax.scan(step, sim, length=16)
        return stepped, reward, manual, rewards

    stepped, reward, manual, rewards = both(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(stepped.pipeline_state.q, manual.pipeline_state.q)
    np.testing.assert_array_equal(stepped.pipeline_state.qd, manual.pipeline_state.qd)
    assert int(stepped.info["steps"]) == 16
    np.testing.assert_allclose(reward, rewards.sum(), rtol=1e-6)


def test_the_unrolled_substep_scan_steps_as_the_plain_one():
    """`ppo.substep_unroll` (BiLevelEnv.unroll) is a speed knob of the PPO rollouts: the trainer builds their
    bi-level step with it (PGPE's stays plain), that step gives the same trajectory to float rounding (XLA
    fuses the unrolled body anew, so not bit for bit), and an evaluation compiles the plain one and counts
    runs that differ only there as one method."""
    from evoctl.algos.configs import PPOConfig
    from evoctl.config import EnvConfig, TrainConfig
    from evoctl.evaluate import _evaluation_config, _training_keys
    from evoctl.train import Trainer

    cfg = TrainConfig(env=EnvConfig(name="reacher1d"), ppo=PPOConfig(substep_unroll=4))
    trainer = Trainer(cfg)
    assert trainer.vec_env.bilevel.unroll == 4 and trainer.bilevel.unroll == 1
    assert _evaluation_config(cfg).ppo.substep_unroll == 1
    assert _training_keys(cfg) == _training_keys(TrainConfig(env=EnvConfig(name="reacher1d")))
    # ppo.lean_carry (on by default) is the same kind of knob: the PPO rollouts' alone, one method
    assert trainer.vec_env.bilevel.lean_carry and not trainer.bilevel.lean_carry
    full = TrainConfig(env=EnvConfig(name="reacher1d"), ppo=PPOConfig(lean_carry=False))
    assert not Trainer(full).vec_env.bilevel.lean_carry
    assert _training_keys(full) == _training_keys(TrainConfig(env=EnvConfig(name="reacher1d")))
    plain = trainer.bilevel
    params = trainer.bilevel.controller.init(jax.random.PRNGKey(1))

    def episode_start(bilevel):
        @jax.jit
        def run(key):
            sim = bilevel.env.reset(key)
            for action in (0.9, -0.4, 0.2):  # three high-level steps under the MLP's share 0.5
                sim, reward = bilevel.hl_step(sim, jnp.array([action]), params, jnp.float32(0.5))
            return sim.pipeline_state.q, sim.pipeline_state.qd, reward

        return run(jax.random.PRNGKey(0))

    for got, want in zip(episode_start(trainer.vec_env.bilevel), episode_start(plain), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_the_lean_carry_carries_only_what_a_step_reads_and_steps_as_the_full_one(env):
    """BiLevelEnv.lean_carry: of the MJX state's leaves the scan carries the few a step reads (qpos, qvel, the
    warm start... not the derived fields it recomputes), and three high-level steps end where the full carry's
    do, to float rounding (another fusion); the leaves it reads are the ones it carries."""
    import dataclasses

    full = BiLevelEnv(env, make_controller("mlp", env))
    lean = dataclasses.replace(full, lean_carry=True)
    sim = env.reset(jax.random.PRNGKey(0))
    carried = lean._read_leaves(sim)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(sim.pipeline_state)[0]]
    kept = {p for p, c in zip(paths, carried, strict=True) if c}
    assert {".qpos", ".qvel", ".q", ".qd"} <= kept and ".xpos" not in kept and len(kept) < len(paths) / 4
    params = full.controller.init(jax.random.PRNGKey(1))

    def three_steps(bilevel):
        @jax.jit
        def run(sim):
            for action in (0.9, -0.4, 0.2):
                sim, reward = bilevel.hl_step(sim, jnp.array([action]), params, jnp.float32(0.5))
            return sim.obs, sim.pipeline_state.q, sim.pipeline_state.qd, reward

        return run(sim)

    for got, want in zip(three_steps(lean), three_steps(full), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_the_lean_carry_without_jaxs_dce_carries_every_leaf(env, monkeypatch):
    """Where a JAX lacks the private dce_jaxpr (`_private_dce_jaxpr` gives None), lean_carry carries every
    leaf and steps as the plain carry does, bit for bit."""
    import dataclasses

    from evoctl.envs import bilevel as bilevel_module

    monkeypatch.setattr(bilevel_module, "_private_dce_jaxpr", lambda: None)
    full = BiLevelEnv(env, make_controller("pd", env))
    lean = dataclasses.replace(full, lean_carry=True)
    sim = env.reset(jax.random.PRNGKey(0))
    assert all(lean._read_leaves(sim))
    step = lambda b: jax.jit(b.hl_step)(sim, jnp.array([0.5]), {}, jnp.float32(1.0))
    for got, want in zip(jax.tree.leaves(step(lean)), jax.tree.leaves(step(full)), strict=True):
        np.testing.assert_array_equal(got, want)


def test_a_trainer_with_bilevel_options_compiles_its_own_phases():
    """Trainer(cfg, bilevel_options=...) (bench.py's A/B of the bi-level step) is not equal to Trainer(cfg):
    the jitted phases take the Trainer as a static argument, and an equal one would be handed the plain
    program (bench.py's lean_carry PGPE phase once timed the plain one so, compiling in 0 s)."""
    from evoctl.config import EnvConfig, TrainConfig
    from evoctl.train import Trainer

    cfg = TrainConfig(env=EnvConfig(name="reacher1d"))
    plain, lean = Trainer(cfg), Trainer(cfg, bilevel_options=(("lean_carry", True),))
    assert plain != lean and hash(plain) != hash(lean)
    assert lean.bilevel.lean_carry and lean.vec_env.bilevel.lean_carry and not plain.bilevel.lean_carry
    state = plain.init(jax.random.PRNGKey(0))
    args = (state.pgpe, state.ppo, jnp.float32(0.5))
    hlo = [type(t).pgpe_phase.lower(t, *args, generations=1).as_text() for t in (plain, lean)]
    assert hlo[0] != hlo[1]


@pytest.mark.parametrize("controller", ["pd", "torque_500hz"])
def test_an_episode_is_exactly_1000_simulator_steps(env, controller):
    bilevel = BiLevelEnv(env, make_controller(controller, env))
    assert bilevel.hl_steps_per_episode == (63 if controller == "pd" else 1000)
    policy = lambda obs: jnp.zeros(bilevel.hl_action_size)
    result = jax.jit(lambda keys: rollout_returns(bilevel, policy, {}, jnp.float32(1.0), keys))(
        jax.random.split(jax.random.PRNGKey(1), 3)
    )
    np.testing.assert_array_equal(result["length"], [1000, 1000, 1000])
    assert np.isfinite(result["return"]).all() and (result["return"] < 0).all()


def test_task_termination_ends_the_bilevel_episode_early():
    # inverted_pendulum falls under a constant torque; its Brax step returns Python floats (reward)
    bilevel = pendulum_bilevel()
    policy = lambda obs: jnp.ones(1)
    result = jax.jit(lambda keys: rollout_returns(bilevel, policy, {}, jnp.float32(1.0), keys))(
        jax.random.split(jax.random.PRNGKey(1), 2)
    )
    assert (result["length"] < 1000).all() and (result["length"] > 0).all()
    np.testing.assert_allclose(
        result["return"], result["length"].astype(np.float32)
    )  # reward 1 per step alive


def test_nan_physics_is_reset_counted_and_does_not_poison_the_batch(env):
    vec = VecBiLevelEnv(BiLevelEnv(env, make_controller("pd", env)), num_envs=4)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    sim = state.sim
    poisoned = sim.pipeline_state.replace(qvel=sim.pipeline_state.qvel.at[2].set(jnp.nan))
    state = state.replace(sim=sim.replace(pipeline_state=poisoned))
    state = jax.jit(vec.step)(state, jnp.zeros((4, 1)))
    np.testing.assert_array_equal(state.info["nan"], [0, 0, 1, 0])
    np.testing.assert_array_equal(state.done, [0, 0, 1, 0])
    assert float(state.nan_resets) == 1.0 and float(state.reward[2]) == 0.0
    assert np.isfinite(np.asarray(state.obs)).all() and np.isfinite(np.asarray(state.reward)).all()
    assert float(state.info["truncation"][2]) == 0.0  # a NaN is a termination: no bootstrapping from it
    # an infinite obs, reward or physics (an exploding state, before it turns NaN) is caught the same way
    sim = state.sim
    obs, reward = sim.obs.at[0, 0].set(jnp.inf), sim.reward.at[1].set(-jnp.inf)
    qpos = sim.pipeline_state.q.at[3, 0].set(jnp.inf)
    exploded = sim.replace(obs=obs, pipeline_state=sim.pipeline_state.replace(q=qpos))
    np.testing.assert_array_equal(_is_nan_state(exploded, reward), [True, True, False, True])


def test_past_the_episode_end_what_callers_read_stays_frozen():
    bilevel = pendulum_bilevel()
    step = jax.jit(lambda sim: bilevel.hl_step(sim, jnp.ones(1), {}, jnp.float32(1.0)))
    sim = bilevel.env.reset(jax.random.PRNGKey(3))  # jitted: EvoEnv.reset
    for _ in range(20):
        sim, _ = step(sim)
        if float(sim.done):
            break
    assert float(sim.done) == 1.0
    after, reward = step(sim)
    assert float(reward) == 0.0 and float(after.done) == 1.0
    np.testing.assert_array_equal(after.obs, sim.obs)
    assert int(after.info["steps"]) == int(sim.info["steps"]) < 1000
    for name in sim.metrics:
        np.testing.assert_array_equal(after.metrics[name], sim.metrics[name])


@pytest.mark.parametrize("start_pool", [False, True])
def test_auto_reset_restarts_only_the_envs_that_ended(start_pool):
    reset, step = pendulum_vec(start_pool)
    # two envs push hard (they fall), two hold still (they stay up)
    action = jnp.array([[1.0], [0.0], [1.0], [0.0]])
    state = reset(jax.random.PRNGKey(0))
    state = step(state, action)
    np.testing.assert_array_equal(state.done, 0.0)  # no env done yet: every env simply goes on
    np.testing.assert_array_equal(state.sim.info["steps"], 16)
    while not float(state.done.sum()):
        before = state
        state = step(state, action)
    done = np.asarray(state.done) > 0
    assert done[[0, 2]].any() and not done[[1, 3]].any()
    steps = np.asarray(state.sim.info["steps"])
    np.testing.assert_array_equal(steps[done], 0)  # a fresh episode
    np.testing.assert_array_equal(steps[~done], np.asarray(before.sim.info["steps"])[~done] + 16)
    np.testing.assert_array_equal(np.asarray(state.episode_return)[done], 0.0)
    assert (np.asarray(state.info["episode_return"])[done] > 0).all()
    # PPO bootstraps from the obs at the end, not from the reset's
    assert not np.allclose(np.asarray(state.info["final_obs"])[done], np.asarray(state.obs)[done])


def test_the_start_pool_gives_each_episode_its_own_start_and_is_drawn_only_when_one_is_reused():
    (reset_pooled, step_pooled), (reset_plain, step_plain) = pendulum_vec(True), pendulum_vec(False)
    # pushes of different strengths: the envs fall at different high-level steps, again and again
    action = jnp.array([[1.0], [0.6], [-0.8], [0.3]])
    state, reference = reset_pooled(jax.random.PRNGKey(0)), reset_plain(jax.random.PRNGKey(0))
    used = np.ones(4, bool)  # the pool starts empty
    draws, any_done_yet = 0, False
    starts_seen = []
    for _ in range(40):
        before = state
        state = step_pooled(state, action)
        done = np.asarray(state.done) > 0
        drawn = not np.array_equal(state.starts.obs, before.starts.obs)
        assert drawn == bool((done & used).any())  # drawn exactly when a done env's start is spent
        used = np.zeros(4, bool) if drawn else used
        used |= done
        draws += drawn
        starts_seen += [tuple(np.round(np.asarray(state.obs)[i], 6)) for i in np.flatnonzero(done)]
        if not any_done_yet:  # up to the first done step the two envs are the same, resets included
            reference = step_plain(reference, action)
            np.testing.assert_array_equal(state.obs, reference.obs)
            any_done_yet = bool(done.any())
        np.testing.assert_array_equal(np.asarray(state.sim.info["steps"])[done], 0)
    episodes_ended = len(starts_seen)
    assert episodes_ended > 12 and 2 <= draws < episodes_ended
    assert len(set(starts_seen)) == len(starts_seen)  # no start used twice

"""The bi-level step (Algorithm 1), the episode split, auto-reset and NaN handling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoctl.controllers import make_controller
from evoctl.envs import make_env
from evoctl.envs.bilevel import BiLevelEnv, VecBiLevelEnv, rollout_returns


@pytest.fixture(scope="module")
def env():
    return make_env("reacher1d")


def test_torque_is_16_repeated_torques_and_the_reward_their_sum(env):
    bilevel = BiLevelEnv(env, make_controller("torque", env))
    action = jnp.array([0.7])

    @jax.jit
    def both(key):
        sim = env.reset(key)
        stepped, reward = bilevel.hl_step(sim, action, {}, jnp.float32(1.0))
        manual, rewards = sim, []
        for _ in range(16):
            manual = env.step(manual, action)
            rewards.append(manual.reward)
        return stepped, reward, manual, jnp.stack(rewards)

    stepped, reward, manual, rewards = both(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(stepped.pipeline_state.q, manual.pipeline_state.q)
    np.testing.assert_array_equal(stepped.pipeline_state.qd, manual.pipeline_state.qd)
    assert int(stepped.info["steps"]) == 16
    np.testing.assert_allclose(reward, rewards.sum(), rtol=1e-6)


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
    env = make_env("inverted_pendulum")
    bilevel = BiLevelEnv(env, make_controller("torque", env))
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

"""PPO: GAE and the normalizer against plain references, config validation, a learning probe, determinism."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from flax import struct  # noqa: E402

from evoctl.algos.normalizer import init_normalizer, normalize, update_normalizer  # noqa: E402
from evoctl.algos.ppo import PPO, PPOConfig, PPOState, compute_gae, discounted_returns  # noqa: E402

EPISODE_LENGTH = 50
POINT_SPEED = 0.1


@struct.dataclass
class PointEnvState:
    """A 1-D point that must reach a target. Batched: every field is [num_envs, ...] except key [2]."""

    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict
    x: jax.Array
    target: jax.Array
    t: jax.Array
    running_return: jax.Array
    key: jax.Array


def make_point_env(num_envs: int):
    """Auto-resetting point env: obs = (x, target), x += 0.1 * action, reward = -|x - target|, 50-step limit.

    Start times are staggered so that episodes end in every rollout, not all in the same one.
    """

    def sample_episode(key):
        key_x, key_target = jax.random.split(key)
        x = jax.random.uniform(key_x, (num_envs,), minval=-1.0, maxval=1.0)
        target = jax.random.uniform(key_target, (num_envs,), minval=-1.0, maxval=1.0)
        return x, target

    def reset_fn(key):
        key, key_episode, key_t = jax.random.split(key, 3)
        x, target = sample_episode(key_episode)
        obs = jnp.stack([x, target], axis=-1)
        zeros = jnp.zeros((num_envs,), jnp.float32)
        return PointEnvState(
            obs=obs,
            reward=zeros,
            done=zeros,
            info={"truncation": zeros, "final_obs": obs, "episode_return": zeros},
            x=x,
            target=target,
            t=jax.random.randint(key_t, (num_envs,), 0, EPISODE_LENGTH),
            running_return=zeros,
            key=key,
        )

    def step_fn(state, action):
        x = jnp.clip(state.x + POINT_SPEED * action[:, 0], -2.0, 2.0)
        reward = -jnp.abs(x - state.target)
        t = state.t + 1
        running_return = state.running_return + reward
        done = t >= EPISODE_LENGTH
        final_obs = jnp.stack([x, state.target], axis=-1)
        key, key_episode = jax.random.split(state.key)
        x_new, target_new = sample_episode(key_episode)
        x = jnp.where(done, x_new, x)
        target = jnp.where(done, target_new, state.target)
        done_f = done.astype(jnp.float32)
        return PointEnvState(
            obs=jnp.stack([x, target], axis=-1),
            reward=reward,
            done=done_f,
            # Every end here is a time limit, so truncation == done.
            info={"truncation": done_f, "final_obs": final_obs, "episode_return": running_return},
            x=x,
            target=target,
            t=jnp.where(done, 0, t),
            running_return=jnp.where(done, 0.0, running_return),
            key=key,
        )

    return reset_fn, step_fn


def make_point_ppo(cfg: PPOConfig) -> PPO:
    reset_fn, step_fn = make_point_env(cfg.num_envs)
    return PPO(cfg=cfg, reset_fn=reset_fn, step_fn=step_fn, obs_size=2, action_size=1)


def mean_episode_return(action_fn, num_envs: int, num_episodes: int, seed: int) -> float:
    """Mean return over the first full episodes of the point env. action_fn(obs [N, 2], key) -> [N, 1]."""
    reset_fn, step_fn = make_point_env(num_envs)

    @jax.jit
    def run(key):
        key_reset, key_actions = jax.random.split(key)

        def eval_step(state, key_step):
            state = step_fn(state, action_fn(state.obs, key_step))
            return state, (state.info["episode_return"], state.done)

        steps = (num_episodes + 1) * EPISODE_LENGTH
        _, (returns, dones) = jax.lax.scan(
            eval_step, reset_fn(key_reset), jax.random.split(key_actions, steps)
        )
        # The first episode of each env is shortened by the staggered start: skip it.
        full = dones * (jnp.cumsum(dones, axis=0) > 1)
        return jnp.sum(returns * full) / jnp.sum(full)

    return float(run(jax.random.PRNGKey(seed)))


def random_action(obs, key):
    return jax.random.uniform(key, (obs.shape[0], 1), minval=-1.0, maxval=1.0)


def python_gae(rewards, values, next_values, dones, truncations, gamma, lam):
    """Reference GAE, one env and one step at a time."""
    num_steps, num_envs = rewards.shape
    advantages = np.zeros_like(rewards)
    for n in range(num_envs):
        advantage_next = 0.0
        for t in reversed(range(num_steps)):
            terminated = dones[t, n] and not truncations[t, n]
            bootstrap = 0.0 if terminated else gamma * next_values[t, n]
            delta = rewards[t, n] + bootstrap - values[t, n]
            trace = 0.0 if dones[t, n] else gamma * lam * advantage_next
            advantages[t, n] = delta + trace
            advantage_next = advantages[t, n]
    return advantages, advantages + values


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    num_steps, num_envs = 17, 5
    rewards = rng.normal(size=(num_steps, num_envs)).astype(np.float32)
    values = rng.normal(size=(num_steps, num_envs)).astype(np.float32)
    next_values = rng.normal(size=(num_steps, num_envs)).astype(np.float32)
    dones = (rng.uniform(size=(num_steps, num_envs)) < 0.25).astype(np.float32)
    truncations = dones * (rng.uniform(size=(num_steps, num_envs)) < 0.5).astype(np.float32)
    assert 0 < truncations.sum() < dones.sum(), "the draw must mix terminations and truncations"

    advantages, returns = jax.jit(compute_gae, static_argnums=(5, 6))(
        rewards, values, next_values, dones, truncations, 0.99, 0.95
    )
    expected_advantages, expected_returns = python_gae(
        rewards, values, next_values, dones, truncations, 0.99, 0.95
    )
    np.testing.assert_allclose(advantages, expected_advantages, atol=1e-5, rtol=0)
    np.testing.assert_allclose(returns, expected_returns, atol=1e-5, rtol=0)


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(1)
    batches = [
        rng.normal(loc=3.0, scale=[0.5, 2.0, 7.0], size=(n, 3)).astype(np.float32) for n in (5, 64, 1, 300)
    ]
    state = init_normalizer(3)
    np.testing.assert_allclose(normalize(state, batches[0]), batches[0], rtol=1e-6)

    for i, batch in enumerate(batches):
        state = update_normalizer(state, jnp.asarray(batch))
        seen = np.concatenate(batches[: i + 1]).astype(np.float64)
        np.testing.assert_allclose(state.mean, seen.mean(axis=0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(state.var, seen.var(axis=0), rtol=1e-4)
        assert float(state.count) == len(seen)

    obs = np.array([[3.0, 3.0, 3.0], [1e6, -1e6, 3.0]], np.float32)
    expected = np.clip((obs - seen.mean(axis=0)) / np.sqrt(seen.var(axis=0) + 1e-8), -10.0, 10.0)
    np.testing.assert_allclose(normalize(state, obs), expected, rtol=1e-4, atol=1e-4)
    assert np.abs(np.asarray(normalize(state, obs))).max() == 10.0


def test_config_validation():
    with pytest.raises(ValueError) as error:
        PPOConfig(num_envs=100, num_steps=10, num_minibatches=3)
    assert (
        str(error.value) == "ppo.num_envs * ppo.num_steps = 1000 is not divisible by ppo.num_minibatches = 3"
    )
    with pytest.raises(ValueError, match="ppo.clip_eps"):
        PPOConfig(clip_eps=0.0)
    with pytest.raises(ValueError, match="ppo.num_envs"):
        PPOConfig(num_envs=0)

    cfg = PPOConfig(hidden_sizes=[32, 32])
    assert cfg.hidden_sizes == (32, 32)
    assert hash(cfg) == hash(PPOConfig(hidden_sizes=(32, 32)))
    assert (cfg.batch_size, cfg.minibatch_size) == (10240, 1280)


def test_the_annealed_learning_rate_steps_down_once_per_update_as_purejaxrl():
    """ppo.anneal_lr: lr (1 - u / total_updates) for every SGD step of update u (PureJaxRL's schedule), so
    Adam's steps under a constant gradient (each about the learning rate long) fall by lr / 3 per update."""
    cfg = PPOConfig(num_envs=4, num_steps=2, num_minibatches=2, update_epochs=2, anneal_lr=True)
    reset_fn, step_fn = make_point_env(cfg.num_envs)
    ppo = PPO(cfg=cfg, reset_fn=reset_fn, step_fn=step_fn, obs_size=2, action_size=1, total_updates=3)
    optimizer, params = ppo.optimizer, jnp.zeros(1)
    opt_state, steps = optimizer.init(params), []
    for _ in range(12):  # 3 updates of 2 epochs x 2 minibatches
        update, opt_state = optimizer.update(jnp.ones(1), opt_state, params)
        steps.append(-float(update[0]))
    expected = cfg.learning_rate * np.repeat([1.0, 2 / 3, 1 / 3], 4)
    np.testing.assert_allclose(steps, expected, rtol=1e-3)
    with pytest.raises(ValueError, match="ppo.anneal_lr needs a positive total_updates"):
        PPO(cfg=cfg, reset_fn=reset_fn, step_fn=step_fn, obs_size=2, action_size=1)


def test_learning_probe_beats_random():
    """300 updates of 64 envs x 10 steps at the default learning rate, on CPU.

    Measured (seeds 0-3): uniform-random actions score -34 to -38 per episode, the untrained greedy policy
    about -35; after training, train/return (stochastic policy) is about -5 and the greedy policy -4.3 to
    -5.5, against about -3.5 for optimal play. The asserted margins (20 and 25) leave room for other seeds
    and CPUs; flipping the advantage sign makes the probe fail (train/return about -100).
    """
    cfg = PPOConfig(num_envs=64, num_steps=10, num_minibatches=4, hidden_sizes=(64, 64))
    ppo = make_point_ppo(cfg)
    state = ppo.init(jax.random.PRNGKey(0))

    def greedy_return(state):
        action_fn = lambda obs, key: ppo.policy_action(state.params, state.normalizer, obs)
        return mean_episode_return(action_fn, num_envs=64, num_episodes=4, seed=1)

    random_return = mean_episode_return(random_action, num_envs=64, num_episodes=4, seed=1)
    untrained_return = greedy_return(state)
    for _ in range(6):
        state, metrics = ppo.train_chunk(state, 50)
    episodes = np.asarray(metrics["train/episodes"])
    train_return = float((np.asarray(metrics["train/return"]) * episodes).sum() / episodes.sum())
    trained_return = greedy_return(state)
    print(f"random {random_return:.2f}, untrained {untrained_return:.2f}, ", end="")
    print(f"last 50 updates' train/return {train_return:.2f}, trained greedy {trained_return:.2f}")

    assert untrained_return < random_return + 10.0, "the task must not be solved by the initial policy"
    assert train_return > random_return + 20.0
    assert trained_return > random_return + 25.0


def test_same_seed_same_params():
    cfg = PPOConfig(num_envs=16, num_steps=5, num_minibatches=2, hidden_sizes=(16,))
    ppo = make_point_ppo(cfg)

    def train(seed):
        state, metrics = ppo.train_chunk(ppo.init(jax.random.PRNGKey(seed)), 3)
        return state, metrics

    state_a, metrics_a = train(0)
    state_b, _ = train(0)
    state_c, _ = train(1)

    assert isinstance(state_a, PPOState)
    assert state_a.key.dtype == jnp.uint32 and state_a.key.shape == (2,)
    assert int(state_a.update_step) == 3
    assert all(np.shape(m) == (3,) for m in metrics_a.values())
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(state_a))

    def flat(state):
        return np.concatenate([np.ravel(x) for x in jax.tree.leaves(state.params)])

    np.testing.assert_array_equal(flat(state_a), flat(state_b))
    assert not np.array_equal(flat(state_a), flat(state_c))
    np.testing.assert_array_equal(state_a.normalizer.mean, state_b.normalizer.mean)


def test_discounted_returns_match_python_loop():
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(7, 3)).astype(np.float32)
    dones = (rng.random((7, 3)) < 0.3).astype(np.float32)
    trace = rng.normal(size=3).astype(np.float32)
    returns, carried = discounted_returns(jnp.asarray(trace), jnp.asarray(rewards), jnp.asarray(dones), 0.9)

    expected = np.zeros_like(rewards)
    g = trace.copy()
    for t in range(7):
        g = rewards[t] + 0.9 * g
        expected[t] = g
        g = np.where(dones[t] > 0, 0.0, g)
    np.testing.assert_allclose(returns, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(carried, g, rtol=1e-5, atol=1e-6)


def scaled_point_ppo(cfg: PPOConfig, reward_scale: float) -> PPO:
    reset_fn, step_fn = make_point_env(cfg.num_envs)

    def scaled_step(state, action):
        state = step_fn(state, action)
        return state.replace(reward=state.reward * reward_scale)

    return PPO(cfg=cfg, reset_fn=reset_fn, step_fn=scaled_step, obs_size=2, action_size=1)


@pytest.mark.parametrize("normalize_reward", [True, False])
def test_reward_normalization_lets_the_critic_follow_large_returns(normalize_reward):
    """The value loss clips each value's move to clip_eps (0.2) per update, in the critic's own units.

    With reward normalization (the default) the critic learns unit-scale targets, and multiplying every
    reward by 1000 leaves learning unchanged up to float rounding. Its value loss falls to about 5% of the
    first update's within 30 updates (measured: 0.71 to 0.033 at either scale).

    Without it, at scale 1000 the critic is held back. Measured: the loss is still 69% of the first after 30
    updates (1.08e7 to 7.5e6).
    """
    cfg = PPOConfig(
        num_envs=32, num_steps=10, num_minibatches=2, hidden_sizes=(16,), normalize_reward=normalize_reward
    )

    def train(scale):
        ppo = scaled_point_ppo(cfg, scale)
        state, metrics = ppo.train_chunk(ppo.init(jax.random.PRNGKey(0)), 30)
        flat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(state.params)])
        return flat, {k: np.asarray(v) for k, v in metrics.items()}

    large, metrics = train(1000.0)
    value_loss = metrics["train/ppo/value_loss"]
    if normalize_reward:
        small, metrics_small = train(1.0)
        assert np.max(np.abs(small - large)) < 1e-3 * np.max(np.abs(small))
        np.testing.assert_allclose(
            metrics["train/ppo/reward_scale"], 1000.0 * metrics_small["train/ppo/reward_scale"], rtol=1e-4
        )
        assert value_loss[-1] < 0.1 * value_loss[0]
    else:
        np.testing.assert_array_equal(metrics["train/ppo/reward_scale"], 1.0)
        assert value_loss[-1] > 0.5 * value_loss[0]

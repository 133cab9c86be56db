"""Proximal Policy Optimization, the high-level learner.

Schulman et al. 2017, "Proximal Policy Optimization Algorithms" (arXiv:1707.06347): one `PPO.update` is one
iteration of Algorithm 1 -- roll out `num_steps` steps in `num_envs` parallel envs, estimate advantages with
GAE (Schulman et al. 2016, arXiv:1506.02438, eq. 16), then `update_epochs` passes of shuffled minibatch SGD on
the clipped surrogate (eq. 7) plus a value loss and an entropy bonus (eq. 9). Defaults and implementation
details (clipped value loss, per-minibatch advantage normalization, Adam eps 1e-5, global-norm clipping)
follow PureJaxRL (Lu et al. 2022, "Discovered Policy Optimisation") and Huang et al. 2022, "The 37
implementation details of PPO".

Env interface. The caller supplies functions that are already batched over `num_envs` and auto-reset:

    reset_fn(key [2] uint32) -> env_state
    step_fn(env_state, action [num_envs, action_size] in [-1, 1]) -> env_state

`env_state` is any pytree of arrays with these attributes, all read after `step_fn`:

    obs [num_envs, obs_size]   observation to act from next (already reset where done)
    reward [num_envs]          reward of the step just taken
    done [num_envs]            1.0 where the episode ended at this step (termination or time limit)
    info["truncation"] [num_envs]      1.0 where it ended by the time limit (implies done)
    info["final_obs"] [num_envs, obs_size]   observation before the auto-reset (equal to obs where not done)
    info["episode_return"] [num_envs]  undiscounted return of the episode that just ended (read where done)

Advantages bootstrap on truncation (from V(final_obs)) and not on termination, as in Brax's envs.
"""

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax import lax

from evoctl.algos.configs import PPOConfig
from evoctl.algos.networks import ActorCritic, gaussian_entropy, gaussian_log_prob
from evoctl.algos.normalizer import VAR_EPS, NormalizerState, init_normalizer, normalize, update_normalizer

EnvState = Any
Metrics = dict[str, jax.Array]

_ADV_EPS = 1e-8


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    dones: jax.Array,
    truncations: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimates (Schulman et al. 2016, eq. 16) over a rollout. All inputs [T, N].

    rewards[t], dones[t], truncations[t] describe step t (after action t); values[t] = V(obs_t);
    next_values[t] = V(obs after step t, before any auto-reset). A time-limit end (truncations[t] = 1, which
    implies dones[t] = 1) bootstraps from next_values[t]; a true termination (done without truncation) does
    not. Either kind of end cuts the lambda-trace, since step t+1 belongs to a new episode:

        delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
        A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}

    Returns (advantages [T, N], returns = advantages + values [T, N]), the latter the value targets.
    """
    terminations = dones * (1.0 - truncations)
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values

    def gae_step(advantage_next, step):
        delta, done = step
        advantage = delta + gamma * lam * (1.0 - done) * advantage_next
        return advantage, advantage

    _, advantages = lax.scan(gae_step, jnp.zeros_like(values[-1]), (deltas, dones), reverse=True)
    return advantages, advantages + values


def discounted_returns(
    trace: jax.Array, rewards: jax.Array, dones: jax.Array, gamma: float
) -> tuple[jax.Array, jax.Array]:
    """Each env's discounted return so far in its episode, G_t = r_t + gamma * G_{t-1}, restarting at 0 after
    an episode ends. trace: [N], G before the rollout; rewards, dones: [T, N]. Returns (G [T, N], the trace
    to carry into the next rollout [N])."""

    def step(trace, step):
        reward, done = step
        value = reward + gamma * trace
        return value * (1.0 - done), value

    trace, returns = lax.scan(step, trace, (rewards, dones))
    return returns, trace


def reward_scale(return_normalizer: NormalizerState) -> jax.Array:
    """The divisor of the rewards: the standard deviation of the discounted returns seen so far, []."""
    return jnp.sqrt(return_normalizer.var[0] + VAR_EPS)


@struct.dataclass
class PPOState:
    """Everything `update` carries. All leaves are arrays, so Orbax saves and restores it exactly.

    params: ActorCritic variables; opt_state: optax state; normalizer: observation statistics;
    return_normalizer: statistics of the discounted returns (size 1; its var scales the rewards);
    return_trace: [num_envs] each env's discounted return so far in its episode; env_state: the batched env
    pytree; key: [2] uint32 raw PRNG key; update_step: [] int32.
    """

    params: Any
    opt_state: optax.OptState
    normalizer: NormalizerState
    return_normalizer: NormalizerState
    return_trace: jax.Array
    env_state: EnvState
    key: jax.Array
    update_step: jax.Array


@struct.dataclass
class Transition:
    """One rollout step of every env, [num_envs, ...]; the rollout scan stacks it to [num_steps, ...].

    obs is the observation the action was taken from; action is the unclipped Gaussian sample and log_prob
    its log density under the behaviour policy.
    """

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    final_obs: jax.Array
    episode_return: jax.Array


@struct.dataclass
class Batch:
    """Flattened training data: [batch_size, ...], or [minibatch_size, ...] once split."""

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    advantage: jax.Array
    target: jax.Array


@dataclasses.dataclass(frozen=True)
class PPO:
    """PPO against one batched env. Static and hashable: it is the `self` of jitted methods.

    total_updates is needed only with cfg.anneal_lr, to decay the learning rate linearly to 0 over the run.
    state_layout: state -> the sharding of each of its leaves (`sharding.ppo_state_shardings` on a mesh):
    `train_chunk` hands its state back laid out so, which makes it the next chunk's signature again.
    """

    cfg: PPOConfig
    reset_fn: Callable[[jax.Array], EnvState]
    step_fn: Callable[[EnvState, jax.Array], EnvState]
    obs_size: int
    action_size: int
    total_updates: int | None = None
    state_layout: Callable[[PPOState], Any] | None = None

    def __post_init__(self):
        if self.cfg.anneal_lr and not (self.total_updates and self.total_updates > 0):
            raise ValueError(f"ppo.anneal_lr needs a positive total_updates, got {self.total_updates!r}")

    @property
    def network(self) -> ActorCritic:
        return ActorCritic(action_size=self.action_size, hidden_sizes=self.cfg.hidden_sizes)

    @property
    def optimizer(self) -> optax.GradientTransformation:
        cfg = self.cfg
        learning_rate = cfg.learning_rate
        if cfg.anneal_lr:  # as PureJaxRL: one step down per update (not per SGD step), to 0 after the last
            per_update = cfg.update_epochs * cfg.num_minibatches
            total, lr = self.total_updates, cfg.learning_rate
            learning_rate = lambda count: lr * (1.0 - (count // per_update) / total)
        return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(learning_rate, eps=1e-5))

    @functools.partial(jax.jit, static_argnums=0)
    def init(self, key: jax.Array) -> PPOState:
        """Resets the envs and initialises the networks and optimizer. key: [2] uint32 (or a typed key).

        Jitted so that every leaf is its own buffer, as `train_chunk`'s donation requires; an eager reset may
        alias leaves (say `info["final_obs"]` and `obs`).
        """
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        key, key_params, key_reset = jax.random.split(key, 3)
        params = self.network.init(key_params, jnp.zeros((1, self.obs_size), jnp.float32))
        env_state = self.reset_fn(key_reset)
        return PPOState(
            params=params,
            opt_state=self.optimizer.init(params),
            normalizer=init_normalizer(self.obs_size),
            return_normalizer=init_normalizer(1),
            return_trace=jnp.zeros_like(env_state.reward),
            env_state=env_state,
            key=key,
            update_step=jnp.zeros((), jnp.int32),
        )

    def policy_action(
        self, params: Any, normalizer: NormalizerState, obs: jax.Array, key: jax.Array | None = None
    ) -> jax.Array:
        """Action in [-1, 1]: the Gaussian mean if key is None, else a sample. obs: [..., obs_size]."""
        mean, log_std = self._policy(params, normalizer, obs)
        if key is not None:
            mean = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return jnp.clip(mean, -1.0, 1.0)

    def update(self, state: PPOState) -> tuple[PPOState, Metrics]:
        """One PPO iteration: rollout, GAE, SGD epochs, normalizer. Pure: jit it, or use train_chunk."""
        cfg, state_in = self.cfg, state
        key, key_rollout, key_sgd = jax.random.split(state.key, 3)
        env_state, traj = self.rollout(state, key_rollout)
        returns, return_trace = discounted_returns(state.return_trace, traj.reward, traj.done, cfg.gamma)
        return_normalizer = state.return_normalizer
        rewards = traj.reward
        if cfg.normalize_reward:
            # Statistics first, then the scaling, so the first rollout is already scaled by its own spread.
            # PureJaxRL's NormalizeVecReward does the same per env step and resets the trace before adding
            # an episode's last reward; here it is once per rollout, and the last reward counts.
            return_normalizer = update_normalizer(return_normalizer, returns.reshape(-1, 1))
            rewards = rewards / reward_scale(return_normalizer)
        batch = self._make_batch(state, traj, rewards, env_state.obs)
        state, sgd_metrics = self._learn(state, batch, key_sgd)
        normalizer = state.normalizer
        if cfg.normalize_obs:
            # After the SGD, not before: the losses then see the same normalization the behaviour policy saw,
            # so ratios start at exactly 1 and the stored values match the value targets.
            normalizer = update_normalizer(normalizer, traj.obs.reshape(-1, self.obs_size))
        state = state.replace(
            normalizer=normalizer,
            return_normalizer=return_normalizer,
            return_trace=return_trace,
            env_state=env_state,
            key=key,
            update_step=state.update_step + 1,
        )
        metrics = {**sgd_metrics, **self._rollout_metrics(traj)}
        if hasattr(env_state, "nan_resets"):  # the bi-level env's running count: this update's share of it
            metrics["train/nan_resets"] = env_state.nan_resets - state_in.env_state.nan_resets
        return state, {**metrics, "train/ppo/reward_scale": reward_scale(return_normalizer)}

    @functools.partial(jax.jit, static_argnums=(0, 2), donate_argnums=(1,))
    def train_chunk(self, state: PPOState, num_updates: int) -> tuple[PPOState, Metrics]:
        """num_updates PPO iterations in one jitted scan. Donates `state`; metrics are [num_updates] each."""

        def update_step(state, _):
            return self.update(state)

        state, metrics = lax.scan(update_step, state, None, length=num_updates)
        if self.state_layout is not None:
            state = lax.with_sharding_constraint(state, self.state_layout(state))
        return state, metrics

    def _normalize(self, normalizer: NormalizerState, obs: jax.Array) -> jax.Array:
        return normalize(normalizer, obs) if self.cfg.normalize_obs else obs

    def _policy(self, params, normalizer, obs) -> tuple[jax.Array, jax.Array]:
        """obs: [..., obs_size] -> (mean, log_std), both [..., action_size]."""
        return self.network.apply(params, self._normalize(normalizer, obs), method=ActorCritic.policy)

    def _value(self, params, normalizer, obs) -> jax.Array:
        """obs: [..., obs_size] -> value [...]."""
        return self.network.apply(params, self._normalize(normalizer, obs), method=ActorCritic.value)

    def rollout(self, state: PPOState, key: jax.Array) -> tuple[EnvState, Transition]:
        """num_steps steps of the current policy -> (last env_state, trajectory [num_steps, num_envs])."""

        def rollout_step(env_state, key_step):
            obs = env_state.obs
            mean, log_std = self._policy(state.params, state.normalizer, obs)
            action = mean + jnp.exp(log_std) * jax.random.normal(key_step, mean.shape)
            # The env sees the clipped action; the log-prob is of the unclipped sample (CleanRL), which keeps
            # the density exact at the cost of a small bias near the bounds.
            env_state = self.step_fn(env_state, jnp.clip(action, -1.0, 1.0))
            transition = Transition(
                obs=obs,
                action=action,
                log_prob=gaussian_log_prob(mean, log_std, action),
                reward=env_state.reward,
                done=env_state.done,
                truncation=env_state.info["truncation"],
                final_obs=env_state.info["final_obs"],
                episode_return=env_state.info["episode_return"],
            )
            return env_state, transition

        return lax.scan(rollout_step, state.env_state, jax.random.split(key, self.cfg.num_steps))

    def _make_batch(
        self, state: PPOState, traj: Transition, rewards: jax.Array, last_obs: jax.Array
    ) -> Batch:
        """Values and GAE for a [T, N] trajectory, flattened to [T * N]. rewards: [T, N], traj.reward as the
        critic learns it (scaled where cfg.normalize_reward); last_obs: [N, obs_size]."""
        values = self._value(state.params, state.normalizer, traj.obs)
        # The next row of `values` is V(next obs) except across an episode boundary, where the next obs is a
        # fresh episode's; there the pre-reset obs is the one to bootstrap from (it matters on truncation).
        next_values = jnp.concatenate(
            [values[1:], self._value(state.params, state.normalizer, last_obs)[None]]
        )
        final_values = self._value(state.params, state.normalizer, traj.final_obs)
        next_values = jnp.where(traj.done > 0, final_values, next_values)
        advantages, targets = compute_gae(
            rewards, values, next_values, traj.done, traj.truncation, self.cfg.gamma, self.cfg.gae_lambda
        )
        batch = Batch(traj.obs, traj.action, traj.log_prob, values, advantages, targets)
        return jax.tree.map(lambda x: x.reshape(self.cfg.batch_size, *x.shape[2:]), batch)

    def _loss(self, params, normalizer: NormalizerState, batch: Batch) -> tuple[jax.Array, Metrics]:
        """Clipped surrogate + clipped value loss - entropy bonus on one [minibatch_size] batch."""
        cfg = self.cfg
        mean, log_std, value = self.network.apply(params, self._normalize(normalizer, batch.obs))
        log_ratio = gaussian_log_prob(mean, log_std, batch.action) - batch.log_prob
        ratio = jnp.exp(log_ratio)
        advantage = (batch.advantage - batch.advantage.mean()) / (batch.advantage.std() + _ADV_EPS)
        clipped_ratio = jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps)
        policy_loss = -jnp.mean(jnp.minimum(ratio * advantage, clipped_ratio * advantage))

        value_clipped = batch.value + jnp.clip(value - batch.value, -cfg.clip_eps, cfg.clip_eps)
        value_errors = jnp.maximum((value - batch.target) ** 2, (value_clipped - batch.target) ** 2)
        value_loss = 0.5 * jnp.mean(value_errors)
        entropy = jnp.mean(gaussian_entropy(log_std))

        loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
        metrics = {
            "train/ppo/policy_loss": policy_loss,
            "train/ppo/value_loss": value_loss,
            "train/ppo/entropy": entropy,
            # The low-variance estimator of KL(old || new), Schulman's "k3".
            "train/ppo/approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
            "train/ppo/clip_frac": jnp.mean(jnp.abs(ratio - 1.0) > cfg.clip_eps),
        }
        return loss, metrics

    def _learn(self, state: PPOState, batch: Batch, key: jax.Array) -> tuple[PPOState, Metrics]:
        """update_epochs x num_minibatches SGD steps on shuffled minibatches; metrics are their means."""
        cfg = self.cfg
        optimizer = self.optimizer

        def minibatch_step(state, minibatch):
            grads, metrics = jax.grad(self._loss, has_aux=True)(state.params, state.normalizer, minibatch)
            updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
            return state.replace(
                params=optax.apply_updates(state.params, updates), opt_state=opt_state
            ), metrics

        def epoch_step(state, key_epoch):
            permutation = jax.random.permutation(key_epoch, cfg.batch_size)
            minibatches = jax.tree.map(
                lambda x: x[permutation].reshape(cfg.num_minibatches, cfg.minibatch_size, *x.shape[1:]), batch
            )
            return lax.scan(minibatch_step, state, minibatches)

        state, metrics = lax.scan(epoch_step, state, jax.random.split(key, cfg.update_epochs))
        return state, jax.tree.map(jnp.mean, metrics)

    @staticmethod
    def _rollout_metrics(traj: Transition) -> Metrics:
        episodes = jnp.sum(traj.done)
        return {
            "train/return": jnp.sum(traj.episode_return * traj.done) / jnp.maximum(episodes, 1.0),
            "train/episodes": episodes,
            "train/reward": jnp.mean(traj.reward),
        }

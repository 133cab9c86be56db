"""Actor-critic networks for continuous actions (PPO, Schulman et al. 2017, with the implementation choices
of Andrychowicz et al. 2021, "What matters in on-policy RL", and Huang et al. 2022, "The 37 implementation
details of PPO"): separate tanh MLPs for actor and critic, orthogonal initialisation, a small final actor
layer so the initial policy is near zero-mean, and a state-independent log standard deviation.
"""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


class MLP(nn.Module):
    """tanh MLP with orthogonal init. [..., in] -> [..., out_size]."""

    hidden_sizes: tuple[int, ...]
    out_size: int
    out_scale: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for size in self.hidden_sizes:
            x = nn.Dense(size, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)))(x)
            x = nn.tanh(x)
        return nn.Dense(self.out_size, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class ActorCritic(nn.Module):
    """Diagonal-Gaussian actor and value critic with no shared layers.

    Parameters: `actor` (MLP), `critic` (MLP), `log_std` [action_size] (initialised at 0, i.e. std 1).
    """

    action_size: int
    hidden_sizes: tuple[int, ...] = (256, 256)

    def setup(self):
        self.actor = MLP(self.hidden_sizes, self.action_size, out_scale=0.01)
        self.critic = MLP(self.hidden_sizes, 1, out_scale=1.0)
        self.log_std = self.param("log_std", nn.initializers.zeros, (self.action_size,))

    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """obs: [..., obs_size] -> (mean [..., action_size], log_std [..., action_size], value [...])."""
        mean, log_std = self.policy(obs)
        return mean, log_std, self.value(obs)

    def policy(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs: [..., obs_size] -> (mean, log_std), both [..., action_size]."""
        mean = self.actor(obs)
        return mean, jnp.broadcast_to(self.log_std, mean.shape)

    def value(self, obs: jax.Array) -> jax.Array:
        """obs: [..., obs_size] -> value [...]."""
        return self.critic(obs)[..., 0]


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian. mean, log_std, action: [..., action_size] -> [...]."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian. log_std: [..., action_size] -> [...]."""
    return jnp.sum(log_std + 0.5 * (_LOG_2PI + 1.0), axis=-1)

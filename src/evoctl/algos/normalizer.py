"""Running observation normalizer.

Keeps the mean and variance of every observation seen so far and merges a new batch in one step with the
parallel update of Chan, Golub & LeVeque (1979), "Updating formulae and a pairwise algorithm for computing
sample variances". Merging is exact: after any sequence of batches the state equals the population mean and
variance of their concatenation (up to float32 rounding).
"""

import jax
import jax.numpy as jnp
from flax import struct

CLIP = 10.0
VAR_EPS = 1e-8


@struct.dataclass
class NormalizerState:
    """Population statistics of every observation seen so far.

    mean: [obs_size]; var: [obs_size] (population variance, ddof=0); count: [] float32.
    """

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def init_normalizer(obs_size: int) -> NormalizerState:
    """Empty statistics. var starts at 1 so that `normalize` is the identity before any update."""
    return NormalizerState(
        mean=jnp.zeros((obs_size,), jnp.float32),
        var=jnp.ones((obs_size,), jnp.float32),
        count=jnp.zeros((), jnp.float32),
    )


def update_normalizer(state: NormalizerState, obs_batch: jax.Array) -> NormalizerState:
    """Merges a batch into the statistics. obs_batch: [N, obs_size], N > 0."""
    obs_batch = obs_batch.astype(jnp.float32)
    batch_count = jnp.asarray(obs_batch.shape[0], jnp.float32)
    batch_mean = jnp.mean(obs_batch, axis=0)
    batch_var = jnp.var(obs_batch, axis=0)

    total = state.count + batch_count
    delta = batch_mean - state.mean
    mean = state.mean + delta * (batch_count / total)
    # Sums of squared deviations (m2 = var * count) add, plus the spread between the two means. The initial
    # var of 1 carries weight count = 0, so it vanishes at the first update.
    m2 = state.var * state.count + batch_var * batch_count + delta**2 * (state.count * batch_count / total)
    return NormalizerState(mean=mean, var=m2 / total, count=total)


def normalize(state: NormalizerState, obs: jax.Array) -> jax.Array:
    """Standardizes and clips to [-10, 10]. obs: [..., obs_size] -> [..., obs_size]."""
    standardized = (obs - state.mean) / jnp.sqrt(state.var + VAR_EPS)
    return jnp.clip(standardized, -CLIP, CLIP)

"""PGPE (Sehnke et al., 2010) as a pure, jittable state: the low-level optimiser of EvoControl.

The paper trains the fast low-level controller with evojax's PGPE (symmetric sampling, centred ranks, Adam
on the centre, clipped stdev updates). evojax's `PGPE` class mutates `self` in `ask()`/`tell()`, so it
cannot be the body of a `lax.scan` over generations. This module carries the same algorithm in a
`PGPEState` and calls evojax's own jitted functions (`ask_func`, `process_scores`,
`compute_reinforce_update`, `update_stdev`, and the `jax.example_libraries.optimizers` / evojax `clipup`
triples). Only the glue evojax keeps inside `__init__` and its methods is rewritten here; `ask`/`tell`
reproduce the evojax object's populations and centre to the last ulp, but for one departure: a generation
whose fitness is all one value leaves the search where it was (`tell`).

Fitness is *maximised* (higher is better), as in evojax. The sign flip lives in one place: `_update_center`.
"""

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.flatten_util
import jax.numpy as jnp
from evojax.algo import pgpe as evojax_pgpe
from jax.example_libraries import optimizers

from evoctl.algos.configs import PGPEConfig

# evojax's pgpe.py imports the same module (falling back to `jax.experimental.optimizers`, long gone); under
# jax 0.10 `jax.example_libraries.optimizers` still exists, so evojax 0.2.17 imports cleanly.

OptimizerTriple = tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]
FitnessFn = Callable[[jax.Array, jax.Array], jax.Array]


@flax.struct.dataclass
class PGPEState:
    """Everything PGPE carries between generations; every leaf is a jax array (Orbax-restorable).

    center: [num_params] mean of the search distribution (the solution being trained).
    stdev: [num_params] per-parameter standard deviation.
    opt_state: the centre optimizer's state without its copy of the centre (Adam: (m [num_params],
        v [num_params]); ClipUp: (velocity [num_params],); SGD: ()).
    key: [2] uint32 raw key (`jax.random.PRNGKey`); typed keys do not restore from Orbax.
    generation: [] int32, number of completed `tell`s.
    """

    center: jax.Array
    stdev: jax.Array
    opt_state: tuple[jax.Array, ...]
    key: jax.Array
    generation: jax.Array


@flax.struct.dataclass
class PGPEAux:
    """What `tell` needs from the matching `ask`.

    scaled_noises: [pop_size // 2, num_params] noise times stdev; population row 2i is
        center + scaled_noises[i], row 2i + 1 is center - scaled_noises[i].
    """

    scaled_noises: jax.Array


def _make_adam(cfg: PGPEConfig, step_size: Callable[[jax.Array], jax.Array]) -> OptimizerTriple:
    return optimizers.adam(step_size, b1=cfg.adam_beta1, b2=cfg.adam_beta2, eps=cfg.adam_epsilon)


def _make_clipup(cfg: PGPEConfig, step_size: Callable[[jax.Array], jax.Array]) -> OptimizerTriple:
    return evojax_pgpe.clipup(
        step_size,
        momentum=cfg.clipup_momentum,
        max_speed=cfg.clipup_max_speed,
        fix_gradient_size=cfg.clipup_fix_gradient_size,
    )


def _make_sgd(cfg: PGPEConfig, step_size: Callable[[jax.Array], jax.Array]) -> OptimizerTriple:
    return optimizers.sgd(step_size)


# evojax selects with optimizer in {"adam", "clipup", None}; "sgd" is this registry's name for None.
CENTER_OPTIMIZERS: dict[str, Callable[[PGPEConfig, Callable[[jax.Array], jax.Array]], OptimizerTriple]] = {
    "adam": _make_adam,
    "clipup": _make_clipup,
    "sgd": _make_sgd,
}


def make_center_optimizer(cfg: PGPEConfig) -> OptimizerTriple:
    """The (init, update, get_params) triple evojax's `PGPE.__init__` builds (only available there inline)."""
    step_size = lambda step: cfg.center_lr * jnp.power(cfg.center_lr_decay_coef, step)
    return CENTER_OPTIMIZERS[cfg.optimizer](cfg, step_size)


def _pack_opt_state(cfg: PGPEConfig, center: jax.Array, opt_state: tuple[jax.Array, ...]) -> Any:
    """Rebuild the `optimizers.OptimizerState` from the centre and the stored moments.

    The optimizer's own copy of the parameters is its first leaf (x of (x, m, v)); the state keeps only one
    centre so that `state.replace(center=...)` cannot be silently overwritten by a stale optimizer copy.
    """
    opt_init, _, get_params = make_center_optimizer(cfg)
    treedef = jax.tree.structure(jax.eval_shape(opt_init, center))
    packed = jax.tree.unflatten(treedef, (center, *opt_state))
    if get_params(packed) is not center:
        raise AssertionError(f"optimizer {cfg.optimizer!r} does not keep its parameters as its first leaf")
    return packed


def _unpack_opt_state(packed: Any) -> tuple[jax.Array, ...]:
    return tuple(jax.tree.leaves(packed)[1:])


def init(cfg: PGPEConfig, init_params_flat: jax.Array, key: jax.Array) -> PGPEState:
    """Start PGPE at `init_params_flat`.

    init_params_flat: [num_params] initial centre.
    key: [2] uint32 raw key, e.g. `jax.random.PRNGKey(seed)` (evojax's `PGPE(seed=seed)` uses exactly that).
    """
    center = jnp.asarray(init_params_flat)
    if center.ndim != 1:
        raise ValueError(
            f"init_params_flat has shape {center.shape}; expected [num_params] (see flatten_params)"
        )
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        raise ValueError("key is a typed PRNG key; pass jax.random.PRNGKey(seed) or jax.random.key_data(key)")
    opt_init, _, _ = make_center_optimizer(cfg)
    return PGPEState(
        center=center,
        stdev=jnp.full(center.shape, cfg.init_stdev, center.dtype),
        opt_state=_unpack_opt_state(opt_init(center)),
        key=jnp.asarray(key, jnp.uint32),
        generation=jnp.zeros((), jnp.int32),
    )


def ask(cfg: PGPEConfig, state: PGPEState) -> tuple[PGPEState, jax.Array, PGPEAux]:
    """Sample a symmetric population around the centre.

    Returns (state with the key advanced, population [pop_size, num_params], aux for `tell`).
    """
    key, scaled_noises, population = evojax_pgpe.ask_func(
        state.key, state.stdev, state.center, cfg.num_directions, state.center.size
    )
    return state.replace(key=key), population, PGPEAux(scaled_noises=scaled_noises)


def sanitize_fitness(fitness: jax.Array) -> jax.Array:
    """Replace non-finite fitness by the population's worst finite fitness (0 if none is finite).

    A diverged rollout (MJX NaN state) must not become the best-ranked candidate: argsort puts NaN last, and
    centred ranking would then pull the centre towards it. Finite fitness passes through unchanged.
    fitness: [pop_size] -> [pop_size]
    """
    finite = jnp.isfinite(fitness)
    worst = jnp.where(jnp.any(finite), jnp.min(jnp.where(finite, fitness, jnp.inf)), 0.0)
    return jnp.where(finite, fitness, worst.astype(fitness.dtype))


def _update_center(cfg: PGPEConfig, state: PGPEState, grad_center: jax.Array) -> PGPEState:
    _, opt_update, get_params = make_center_optimizer(cfg)
    # evojax passes t // center_lr_decay_steps as the optimizer step, so Adam's bias correction stays at
    # step 0 for the first 1000 generations; kept because the paper's runs used exactly this rule.
    step = state.generation // cfg.center_lr_decay_steps
    # The only sign flip: the optimizers minimise, the fitness gradient points uphill.
    packed = opt_update(step, -grad_center, _pack_opt_state(cfg, state.center, state.opt_state))
    return state.replace(center=get_params(packed), opt_state=_unpack_opt_state(packed))


def tell(
    cfg: PGPEConfig, state: PGPEState, aux: PGPEAux, fitness: jax.Array
) -> tuple[PGPEState, dict[str, jax.Array]]:
    """Update centre and stdev from the fitness of the population `ask` returned with `aux`.

    fitness: [pop_size], higher is better. Returns (state, metrics of [] float arrays).
    """
    fitness = sanitize_fitness(fitness)
    scores = evojax_pgpe.process_scores(fitness, cfg.solution_ranking)
    grad_center, grad_stdev = evojax_pgpe.compute_reinforce_update(
        fitness_scores=scores, scaled_noises=aux.scaled_noises, stdev=state.stdev
    )
    updated = _update_center(cfg, state, grad_center)
    updated = updated.replace(
        stdev=evojax_pgpe.update_stdev(
            stdev=state.stdev, lr=cfg.stdev_lr, grad=grad_stdev, max_change=cfg.stdev_max_change
        )
    )
    # A generation whose fitness is all one value (every individual diverged, or the low level's output is
    # weighted by 1 - alpha = 0) says nothing about the centre, but centred ranks break the tie by index and
    # would move it in a random direction (evojax does): such a generation leaves centre, stdev and the
    # optimizer's moments as they were, and counts as run.
    informative = jnp.max(fitness) > jnp.min(fitness)
    state = jax.tree.map(lambda new, old: jnp.where(informative, new, old), updated, state)
    state = state.replace(generation=state.generation + 1)
    metrics = {
        "train/pgpe/mean_fitness": jnp.mean(fitness),
        "train/pgpe/max_fitness": jnp.max(fitness),
        "train/pgpe/center_norm": jnp.linalg.norm(state.center),
        "train/pgpe/mean_stdev": jnp.mean(state.stdev),
    }
    return state, metrics


def generation_step(
    cfg: PGPEConfig, fitness_fn: FitnessFn, state: PGPEState
) -> tuple[PGPEState, dict[str, jax.Array]]:
    """One generation, ask -> fitness_fn -> tell; a `lax.scan` body once cfg and fitness_fn are bound.

    The fitness key is split off the state's key first, and `ask` then draws from the rest the way evojax's
    own `ask` does; so `ask` and `tell` alone match evojax's, but a run of generations here samples other
    populations than `evojax.algo.PGPE(seed)` would (its key chain has no fitness split).
    """
    key, key_fitness = jax.random.split(state.key)
    state, population, aux = ask(cfg, state.replace(key=key))
    return tell(cfg, state, aux, fitness_fn(population, key_fitness))


@jax.jit(static_argnames=("cfg", "fitness_fn", "num_generations"))
def run_generations(
    cfg: PGPEConfig, state: PGPEState, fitness_fn: FitnessFn, num_generations: int
) -> tuple[PGPEState, dict[str, jax.Array]]:
    """Run `num_generations` generations in one `lax.scan`.

    fitness_fn(population [pop_size, num_params], key [2] uint32) -> fitness [pop_size], pure; it is a static
    argument, so pass the same function object each call to avoid recompiling.
    Returns (state, metrics with each value stacked to [num_generations]).
    """
    body = lambda carry, _: generation_step(cfg, fitness_fn, carry)
    return jax.lax.scan(body, state, length=num_generations)


def flatten_params(params: Any) -> tuple[jax.Array, Callable[[jax.Array], Any]]:
    """Params pytree -> (flat [num_params], unravel: [num_params] -> params pytree)."""
    return jax.flatten_util.ravel_pytree(params)


def unflatten_population(unravel: Callable[[jax.Array], Any], population: jax.Array) -> Any:
    """population [pop_size, num_params] -> params pytree whose leaves have a leading [pop_size] axis."""
    return jax.vmap(unravel)(population)

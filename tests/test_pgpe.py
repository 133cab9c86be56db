"""PGPE against evojax's stateful class, on a sphere, through an Orbax checkpoint; its config contract."""

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from evojax.algo.pgpe import PGPE

from evoctl.algos import pgpe
from evoctl.algos.configs import CENTER_OPTIMIZER_NAMES

NUM_PARAMS = 10
X_STAR = jnp.linspace(-1.5, 1.5, NUM_PARAMS) + 0.25  # |X_STAR| = 3.13


def sphere_fitness(population, key):
    del key
    return -jnp.sum((population - X_STAR) ** 2, axis=-1)


def noisy_sphere_fitness(population, key):
    return sphere_fitness(population, key) + 0.1 * jax.random.normal(key, population.shape[:1])


def norm_fitness(population, key):
    del key
    return jnp.sum(population**2, axis=-1)


def test_the_center_optimizers_are_the_ones_the_config_accepts():
    assert tuple(pgpe.CENTER_OPTIMIZERS) == CENTER_OPTIMIZER_NAMES  # pgpe.optimizer=, checked before JAX


@pytest.mark.parametrize(
    "optimizer, evojax_optimizer", [("adam", "adam"), ("clipup", "clipup"), ("sgd", None)]
)
def test_matches_evojax_pgpe_object(optimizer, evojax_optimizer):
    cfg = pgpe.PGPEConfig(pop_size=16, center_lr=0.05, stdev_lr=0.1, init_stdev=0.1, optimizer=optimizer)
    seed = 42
    center0 = jnp.linspace(-0.3, 0.4, NUM_PARAMS, dtype=jnp.float32)
    reference = PGPE(
        pop_size=cfg.pop_size,
        param_size=NUM_PARAMS,
        init_params=center0,
        optimizer=evojax_optimizer,
        center_learning_rate=cfg.center_lr,
        stdev_learning_rate=cfg.stdev_lr,
        init_stdev=cfg.init_stdev,
        stdev_max_change=cfg.stdev_max_change,
        solution_ranking=cfg.solution_ranking,
        seed=seed,
    )
    ask = jax.jit(pgpe.ask, static_argnums=0)
    tell = jax.jit(pgpe.tell, static_argnums=0)
    state = pgpe.init(cfg, center0, jax.random.PRNGKey(seed))
    for generation in range(3):
        state, population, aux = ask(cfg, state)
        reference_population = reference.ask()
        # Same key chain and same ask_func: generation 0 is bitwise equal; later ones inherit the centre's
        # last-ulp differences (measured <= 3e-8: jit fuses Adam's update differently from evojax's own jit).
        np.testing.assert_allclose(
            population, reference_population, rtol=0, atol=1e-6, err_msg=f"{generation}"
        )
        if generation == 0:
            np.testing.assert_array_equal(population, reference_population)
        state, _ = tell(cfg, state, aux, sphere_fitness(population, None))
        reference.tell(sphere_fitness(reference_population, None))
    assert int(state.generation) == 3
    np.testing.assert_allclose(state.center, reference.best_params, rtol=0, atol=1e-6)
    np.testing.assert_allclose(state.stdev, reference._stdev, rtol=0, atol=1e-7)
    # The centre moved >1000x the tolerance (measured: sgd 3.5e-3, adam 0.19, clipup 0.14): not vacuous.
    assert float(jnp.max(jnp.abs(state.center - center0))) > 1e-3


def test_maximises_sphere_fitness():
    cfg = pgpe.PGPEConfig(pop_size=64)
    state = pgpe.init(cfg, jnp.zeros(NUM_PARAMS), jax.random.PRNGKey(0))
    state, metrics = pgpe.run_generations(cfg, state, sphere_fitness, 100)
    assert metrics["train/pgpe/mean_fitness"].shape == (100,)
    assert int(state.generation) == 100
    distance = float(jnp.linalg.norm(state.center - X_STAR))
    # Measured over seeds 0-4: distance 3.13 -> 0.009..0.019 (0.3-0.6% of |X_STAR|) after 100 generations.
    assert distance < 0.02 * float(jnp.linalg.norm(X_STAR))
    # Measured: mean fitness -9.89 -> -0.019 (the floor is the population's own spread around the centre).
    assert float(metrics["train/pgpe/mean_fitness"][-1]) > 0.01 * float(metrics["train/pgpe/mean_fitness"][0])


def test_sign_higher_fitness_is_better():
    cfg = pgpe.PGPEConfig(pop_size=64)
    center0 = jnp.full((NUM_PARAMS,), 0.5)
    state = pgpe.init(cfg, center0, jax.random.PRNGKey(0))
    state, metrics = pgpe.run_generations(cfg, state, norm_fitness, 20)
    # Measured over seeds 0-4: |center| 1.58 -> 6.79..6.98 after 20 generations; a flipped sign shrinks it.
    assert float(jnp.linalg.norm(state.center)) > 3.0 * float(jnp.linalg.norm(center0))
    np.testing.assert_allclose(
        metrics["train/pgpe/center_norm"][-1], jnp.linalg.norm(state.center), rtol=1e-6
    )


def test_orbax_round_trip_is_bitwise_and_resumes_exactly(tmp_path):
    cfg = pgpe.PGPEConfig(pop_size=16)
    state = pgpe.init(cfg, jnp.zeros(NUM_PARAMS), jax.random.PRNGKey(7))
    state, _ = pgpe.run_generations(cfg, state, noisy_sphere_fitness, 5)

    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(tmp_path / "pgpe", state)
    checkpointer.wait_until_finished()
    abstract_state = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    restored = checkpointer.restore(tmp_path / "pgpe", abstract_state)

    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for original_leaf, restored_leaf in zip(jax.tree.leaves(state), jax.tree.leaves(restored), strict=True):
        assert restored_leaf.dtype == original_leaf.dtype
        np.testing.assert_array_equal(restored_leaf, original_leaf)
    assert restored.key.dtype == jnp.uint32

    # The noisy fitness draws from the carried key, so this also checks the key chain survives the restore.
    continued, continued_metrics = pgpe.run_generations(cfg, state, noisy_sphere_fitness, 3)
    resumed, resumed_metrics = pgpe.run_generations(cfg, restored, noisy_sphere_fitness, 3)
    for continued_leaf, resumed_leaf in zip(
        jax.tree.leaves((continued, continued_metrics)),
        jax.tree.leaves((resumed, resumed_metrics)),
        strict=True,
    ):
        np.testing.assert_array_equal(resumed_leaf, continued_leaf)
    assert not np.array_equal(continued.center, state.center)


@pytest.mark.parametrize(
    "field, value",
    [
        ("pop_size", 7),
        ("pop_size", 0),
        ("pop_size", -2),
        ("center_lr", 0.0),
        ("stdev_lr", -0.1),
        ("adam_beta1", 5.0),
        ("adam_beta2", 1.0),
        ("clipup_momentum", -0.1),
        ("adam_epsilon", 0.0),
        ("clipup_max_speed", -1.0),
        ("center_lr_decay_coef", -1.0),
        ("stdev_max_change", 0.0),  # >= 1 is refused for a new run: test_evocontrol
    ],
)
def test_config_rejects_invalid_values(field, value):
    with pytest.raises(ValueError, match=rf"pgpe.{field}={value!r}: must be"):
        pgpe.PGPEConfig(**{field: value})


def test_config_rejects_unknown_optimizer_and_lists_valid_ones():
    with pytest.raises(ValueError, match=r"'adam', 'clipup', 'sgd'"):
        pgpe.PGPEConfig(optimizer="rmsprop")


def test_nonfinite_fitness_ranks_worst():
    fitness = jnp.array([1.0, jnp.nan, 3.0, jnp.inf, -2.0, 0.0])
    np.testing.assert_array_equal(pgpe.sanitize_fitness(fitness), [1.0, -2.0, 3.0, -2.0, -2.0, 0.0])

    cfg = pgpe.PGPEConfig(pop_size=6)
    state = pgpe.init(cfg, jnp.zeros(3), jax.random.PRNGKey(0))
    state, population, aux = pgpe.ask(cfg, state)
    state, metrics = pgpe.tell(cfg, state, aux, fitness)
    assert bool(jnp.all(jnp.isfinite(state.center))) and bool(jnp.all(jnp.isfinite(state.stdev)))
    assert float(metrics["train/pgpe/max_fitness"]) == 3.0


@pytest.mark.parametrize("tied", [jnp.full(6, 2.5), jnp.full(6, jnp.nan)], ids=["one value", "all nan"])
def test_a_generation_of_tied_fitness_leaves_the_search_where_it_was(tied):
    """Centred ranks would break the tie by index and move the centre at random (evojax's PGPE does)."""
    cfg = pgpe.PGPEConfig(pop_size=6)
    state = pgpe.init(cfg, jnp.linspace(-1.0, 1.0, 3), jax.random.PRNGKey(0))
    state, population, aux = pgpe.ask(cfg, state)
    state, _ = pgpe.tell(cfg, state, aux, jnp.array([3.0, 1.0, 4.0, 1.5, 5.0, 9.0]))
    moved = state  # one informative generation first: Adam's moments are not zero
    state, population, aux = pgpe.ask(cfg, state)
    state, _ = pgpe.tell(cfg, state, aux, tied)
    assert int(state.generation) == 2
    for before, after in zip(
        jax.tree.leaves((moved.center, moved.stdev, moved.opt_state)),
        jax.tree.leaves((state.center, state.stdev, state.opt_state)),
        strict=True,
    ):
        np.testing.assert_array_equal(after, before)
    # the next informative generation moves it again
    state, population, aux = pgpe.ask(cfg, state)
    state, _ = pgpe.tell(cfg, state, aux, jnp.arange(6.0))
    assert float(jnp.max(jnp.abs(state.center - moved.center))) > 1e-4


def test_flatten_and_unflatten_population():
    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.array([7.0, 8.0])}
    flat, unravel = pgpe.flatten_params(params)
    assert flat.shape == (8,)
    population = jnp.stack([flat, 2 * flat])
    batched = pgpe.unflatten_population(unravel, population)
    assert batched["w"].shape == (2, 2, 3) and batched["b"].shape == (2, 2)
    np.testing.assert_array_equal(batched["w"][1], 2 * params["w"])
    np.testing.assert_array_equal(unravel(flat)["b"], params["b"])

"""EvoControl's sectioned loop (Algorithm 2) in-process on reacher1d: PGPE improves the low level, alpha
anneals to 0, and the checkpoint holds both policies and the PGPE state."""

import csv
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from evoctl import checkpoint
from evoctl.algos import pgpe
from evoctl.algos.pgpe import PGPEConfig
from evoctl.algos.ppo import PPOConfig
from evoctl.cli import config_dir
from evoctl.config import (
    AnnealConfig,
    BudgetConfig,
    EnvConfig,
    LowLevelConfig,
    TrainConfig,
    register_schemas,
    to_train_config,
)
from evoctl.train import (
    Trainer,
    _abstract,
    _CompiledAhead,
    check_new_run,
    long_on_cpu_warning,
    run_training,
)


def tiny_config(lowlevel="mlp", anneal="linear", **pgpe_kwargs):
    return TrainConfig(
        env=EnvConfig(name="reacher1d"),
        lowlevel=LowLevelConfig(name=lowlevel),
        ppo=PPOConfig(num_envs=16, num_steps=8, num_minibatches=2, update_epochs=2, hidden_sizes=(32, 32)),
        pgpe=PGPEConfig(**{"pop_size": 16, "rollouts": 8, "generations": 10, **pgpe_kwargs}),
        anneal=AnnealConfig(schedule=anneal),
        budget=BudgetConfig(name="test", hl_steps=1024, sections=2, ppo_chunks=1, eval_episodes=4),
        seed=3,
    )


@pytest.fixture(scope="module")
def evocontrol_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("evocontrol")
    cfg = tiny_config()
    summary = run_training(cfg, run_dir)
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    return cfg, run_dir, summary, rows


def test_alpha_follows_the_schedule_and_ends_at_zero(evocontrol_run):
    _, _, summary, rows = evocontrol_run
    alphas = {(r["phase"], int(r["section"])): float(r["alpha"]) for r in rows}
    # PPO of section k at alpha(k/K), PGPE at alpha((k+1)/K), K = 2, linear
    assert alphas == {("ppo", 0): 1.0, ("pgpe", 0): 0.5, ("ppo", 1): 0.5, ("pgpe", 1): 0.0}
    assert summary["final_alpha"] == 0.0
    # each phase's first call compiles it (PGPE's maybe ahead, while PPO ran): its rows' steps_per_s say so
    flags = {}
    for r in rows:
        flags.setdefault((r["phase"], int(r["section"])), set()).add(r["includes_compile"])
    assert flags[("ppo", 0)] == {"1"} and flags[("ppo", 1)] == {"0"} and flags[("pgpe", 1)] == {"0"}
    assert flags[("pgpe", 0)] in ({"0"}, {"1"})


def test_a_section_at_alpha_1_has_no_pgpe_phase(tmp_path, caplog):
    """anneal=step with one step over 2 sections: section 0's PGPE would run at alpha 1, where the MLP has no
    share of the action and every individual scores as the centre; it is left out, of the plan's steps too."""
    cfg = tiny_config(pop_size=4, rollouts=2, generations=2)
    cfg = dataclasses.replace(cfg, anneal=AnnealConfig(schedule="step", steps=1))
    trainer = Trainer(cfg)
    assert trainer.pgpe_sections == (1,)
    with caplog.at_level("INFO"):
        summary = run_training(cfg, tmp_path)
    assert "(none in section 1: alpha 1 there)" in caplog.text  # counted from 1, as the log does
    with (tmp_path / "metrics.csv").open() as f:
        pgpe_rows = [(r["section"], r["alpha"]) for r in csv.DictReader(f) if r["phase"] == "pgpe"]
    assert pgpe_rows == [("1", "0.0")] * 2
    assert summary["sim_steps"] == trainer.total_sim_steps()
    assert summary["pgpe_sim_steps"] == trainer.pgpe_sim_steps_per_section()
    fixed = dataclasses.replace(cfg, anneal=AnnealConfig(schedule="fixed", value=1.0))
    assert Trainer(fixed).pgpe_sections == () and Trainer(fixed).total_sim_steps() < trainer.total_sim_steps()


def test_a_new_run_is_refused_a_stdev_max_change_a_saved_one_resumes_with(tmp_path):
    """pgpe.stdev_max_change >= 1 lets a stdev reach 0 in one generation: refused for a new run, before it
    writes a file; the config itself still builds, so a run saved with it resumes and evaluates."""
    cfg = tiny_config(stdev_max_change=1.0)
    with pytest.raises(SystemExit, match=r"pgpe.stdev_max_change=1.0: must be < 1 for a new run"):
        run_training(cfg, tmp_path / "new")
    assert not (tmp_path / "new" / "config.yaml").exists()
    check_new_run(tiny_config(stdev_max_change=0.999))


COS_FIFTH = 0.5 * (1 + math.cos(math.pi / 5))  # cosine at p = 0.2


@pytest.mark.parametrize(
    "preset, expected",
    [  # alpha at p = 0, 0.2, 0.5, 0.8, 1, each schedule as conf/anneal/ composes it (step: 4 plateaus)
        ("linear", [1.0, 0.8, 0.5, 0.2, 0.0]),
        ("cosine", [1.0, COS_FIFTH, 0.5, 1 - COS_FIFTH, 0.0]),
        ("step", [1.0, 1.0, 0.5, 0.25, 0.0]),
        ("none", [0.0] * 5),
        ("fixed", [0.5] * 5),
    ],
)
def test_each_anneal_preset_gives_its_schedule(preset, expected):
    """The smoke budget's K = 2 samples alpha at 0, 0.5 and 1 only, where linear, cosine and step agree:
    the schedules themselves are checked here, from the presets through TrainConfig to the Trainer."""
    register_schemas()
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = to_train_config(compose("config", overrides=[f"anneal={preset}", "env=reacher1d"]))
    trainer = Trainer(cfg)
    np.testing.assert_allclose([trainer.alpha(p) for p in (0.0, 0.2, 0.5, 0.8, 1.0)], expected, atol=1e-12)
    pd = Trainer(dataclasses.replace(cfg, lowlevel=LowLevelConfig(name="pd")))
    assert [pd.alpha(p) for p in (0.0, 0.5, 1.0)] == [1.0] * 3  # a baseline runs its PD alone


def test_an_anneal_that_ends_early_gives_the_last_sections_the_mlp_alone():
    """anneal.end = (K - 1) / K: alpha reaches 0 one section early, so the last section's PPO phase trains
    the high level against the MLP alone (SPEC's schedule, end 1, never does); each schedule that anneals
    reads p as p / end; none and fixed do not read it, and a new run is refused one set there."""
    k = 8
    linear = AnnealConfig(end=(k - 1) / k)
    ppo_alphas = [linear.alpha(i / k) for i in range(k)]  # section i's PPO phase
    np.testing.assert_allclose(ppo_alphas, [1 - i / (k - 1) for i in range(k)], atol=1e-12)
    assert ppo_alphas[-1] == 0.0 and linear.alpha(1.0) == 0.0
    assert AnnealConfig().alpha((k - 1) / k) == 1 / k  # the default: the last PPO phase at 1/K
    cosine = AnnealConfig(schedule="cosine", end=0.5)
    assert cosine.alpha(0.25) == pytest.approx(0.5) and cosine.alpha(0.5) == cosine.alpha(0.9) == 0.0
    step = AnnealConfig(schedule="step", steps=2, end=0.5)
    assert [step.alpha(p) for p in (0.0, 0.2, 0.25, 0.5, 1.0)] == [1.0, 1.0, 0.5, 0.0, 0.0]
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=r"anneal.end must be in \(0, 1\]"):
            AnnealConfig(end=bad)
    with pytest.raises(ValueError, match=r"anneal.end=0.875 is read by anneal=linear/cosine/step alone"):
        check_new_run(dataclasses.replace(tiny_config(), anneal=AnnealConfig(schedule="none", end=0.875)))
    check_new_run(dataclasses.replace(tiny_config(), anneal=AnnealConfig(schedule="cosine", end=0.875)))


def test_the_step_schedule_lands_on_its_plateaus_at_every_section():
    """alpha(k / K) of `step` is 1 − floor(k·steps / K) / steps exactly: in floats, (k / K)·steps can fall
    just below a whole number (k = 15, K = steps = 22), which missed a plateau for one section."""
    for sections in range(1, 33):
        for steps in range(1, 33):
            anneal = AnnealConfig(schedule="step", steps=steps)
            got = [anneal.alpha(k / sections) for k in range(sections + 1)]
            want = [1.0 - (k * steps // sections) / steps for k in range(sections + 1)]
            assert got == want, (sections, steps)


def test_pgpe_improves_the_low_level_fitness(evocontrol_run):
    _, _, _, rows = evocontrol_run
    fitness = [
        float(r["train/pgpe/mean_fitness"]) for r in rows if r["phase"] == "pgpe" and r["section"] == "1"
    ]
    assert len(fitness) == 10
    # pure MLP (alpha 0) starting near zero torque: the population's mean return must rise
    assert np.mean(fitness[-3:]) > np.mean(fitness[:3]) + 1.0, fitness


def test_checkpoint_holds_both_policies_and_the_pgpe_state(evocontrol_run):
    cfg, run_dir, _, _ = evocontrol_run
    assert checkpoint.complete_steps(run_dir) == [1, 2]
    trainer = Trainer(cfg)
    template = trainer.init(jax.random.PRNGKey(0))
    state, meta = checkpoint.restore(run_dir, 2, template)
    assert meta["section"] == 2 and meta["config"]["lowlevel"]["name"] == "mlp"
    assert int(state.pgpe.generation) == 2 * cfg.pgpe.generations
    unravel = pgpe.flatten_params(template.ppo.env_state.ll_params)[1]
    # the low level that runs is the PGPE center
    for a, b in zip(
        jax.tree.leaves(unravel(state.pgpe.center)),
        jax.tree.leaves(state.ppo.env_state.ll_params),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert float(state.ppo.env_state.alpha) == 0.5  # the alpha of the last PPO phase
    assert int(state.ppo.update_step) == 2 * trainer.updates_per_section
    initial = pgpe.flatten_params(template.ppo.env_state.ll_params)[0]
    assert np.abs(np.asarray(state.pgpe.center) - np.asarray(initial)).max() > 1e-3  # PGPE moved it


@pytest.mark.parametrize(
    "lowlevel, budget, expected",
    [
        ("mlp", {"name": "paper"}, [3, 3, 3, 3]),  # 12 updates a section
        ("torque_500hz", {"name": "paper"}, [65, 65, 65]),  # 195: equal chunks, one compilation
        ("mlp", {"name": "t", "hl_steps": 8 * 10240 * 7, "ppo_chunks": 4}, [2, 2, 2, 1]),  # 7 is prime
    ],
)
def test_ppo_chunks_are_equal_where_they_can_be(lowlevel, budget, expected):
    cfg = TrainConfig(
        env=EnvConfig(name="reacher1d"), lowlevel=LowLevelConfig(name=lowlevel), budget=BudgetConfig(**budget)
    )
    trainer = Trainer(cfg)
    assert trainer.chunk_sizes == expected and sum(expected) == trainer.updates_per_section


@pytest.mark.parametrize(
    "generations, chunks, expected", [(8, 1, [8]), (8, 3, [4, 4]), (10, 4, [5, 5]), (7, 4, [2, 2, 2, 1])]
)
def test_pgpe_chunks_are_equal_where_they_can_be(generations, chunks, expected):
    cfg = tiny_config(generations=generations)
    cfg = dataclasses.replace(cfg, budget=dataclasses.replace(cfg.budget, pgpe_chunks=chunks))
    assert Trainer(cfg).pgpe_chunk_sizes == expected


def test_pgpe_chunks_report_progress_and_run_the_same_generations_bit_for_bit(
    evocontrol_run, tmp_path, caplog
):
    """budget.pgpe_chunks=10 runs each section's 10 generations as 10 jitted scans of one (a scan XLA may
    inline), compiled ahead once, a progress line after each; the run ends in the checkpoint and the PGPE
    rows of the run in one chunk, bit for bit."""
    cfg, run_dir, _, rows = evocontrol_run
    chunked = dataclasses.replace(cfg, budget=dataclasses.replace(cfg.budget, pgpe_chunks=10))
    assert Trainer(chunked).pgpe_chunk_sizes == [1] * 10
    with caplog.at_level("INFO"):
        run_training(chunked, tmp_path / "chunked")
    assert sum(" pgpe s" in r.getMessage() for r in caplog.records) == 2 * 10  # 2 sections x 10 chunks
    assert "compiling it again" not in caplog.text  # the chunk compiled ahead ran every chunk
    ours, theirs = checkpoint.restore_leaves(tmp_path / "chunked", 2), checkpoint.restore_leaves(run_dir, 2)
    assert ours.keys() == theirs.keys()
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
    with (tmp_path / "chunked" / "metrics.csv").open() as f:
        chunked_rows = list(csv.DictReader(f))
    timing = ("steps_per_s", "wall_s", "includes_compile")
    same = lambda table: [
        {k: v for k, v in r.items() if k not in timing} for r in table if r["phase"] == "pgpe"
    ]
    assert same(chunked_rows) == same(rows) and len(same(rows)) == 2 * 10


@pytest.mark.parametrize(
    "lowlevel, budget, total, warned",
    [
        # 8 sections x (12 updates x 1024 envs x 10 steps x 16 substeps + 512 x 16 x 1000 steps x 8 gens)
        ("mlp", "paper", 8 * (12 * 10240 * 16 + 512 * 16 * 1000 * 8), True),
        ("pd", "paper", 8 * 12 * 10240 * 16, False),  # no PGPE phase: 15.7 M
        ("mlp", "small", 8 * (15 * 2560 * 16 + 64 * 4 * 1000 * 4), False),  # the demo's: 13.1 M
    ],
)
def test_the_paper_budget_on_a_cpu_is_warned_of(lowlevel, budget, total, warned):
    """The run's simulator steps, as its plan line in the log gives them; above 100 M on a CPU, a warning."""
    register_schemas()
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        raw = compose("config", overrides=["env=reacher1d", f"lowlevel={lowlevel}", f"budget={budget}"])
    assert Trainer(to_train_config(raw)).total_sim_steps() == total
    warning = long_on_cpu_warning(total, "cpu")
    assert (warning is not None) == warned and long_on_cpu_warning(total, "gpu") is None
    if warned:
        assert "steps the simulator 540 M times" in warning and "budget=small" in warning


def test_a_phase_compiled_ahead_runs_what_it_compiled_and_falls_back_where_it_cannot(caplog):
    phase = jax.jit(lambda x: x * 2.0)
    fallback_calls = []

    def fallback(x):
        fallback_calls.append(x.shape)
        return phase(x)

    x = jnp.arange(3.0)
    ahead = _CompiledAhead()
    doubling = ahead.add("doubling", lambda: phase.lower(_abstract(x)), fallback)
    failing = ahead.add("failing", lambda: (_ for _ in ()).throw(RuntimeError("boom")), fallback)
    ahead.close()
    np.testing.assert_array_equal(doubling(x), [0.0, 2.0, 4.0])
    assert fallback_calls == []  # the executable compiled ahead ran
    with caplog.at_level("WARNING", logger="evoctl.train"):
        np.testing.assert_array_equal(doubling(jnp.arange(4.0)), [0.0, 2.0, 4.0, 6.0])
        assert "doubling: compiled ahead for other arguments" in caplog.text
        np.testing.assert_array_equal(doubling(x), [0.0, 2.0, 4.0])  # the jitted phase from then on
        assert fallback_calls == [(4,), (3,)]
        np.testing.assert_array_equal(failing(x), [0.0, 2.0, 4.0])  # a failed compilation: the jitted phase
        assert "failing: compiling ahead failed (boom)" in caplog.text
    ahead._thread.join(timeout=30)
    assert not ahead._thread.is_alive()  # closed: the thread ends once its phases are compiled


def test_baselines_skip_the_pgpe_phase_and_the_ppo_chunks_split_the_same_updates_bit_for_bit(tmp_path):
    """A baseline (pd) trains PPO only, at alpha 1. budget.ppo_chunks only splits a section's PPO updates
    between progress reports (eval pools runs that differ in it as seeds of one method): 1 chunk of 4
    updates and 2 of 2 end in the same checkpoint."""
    runs = []
    for chunks in (1, 2):
        cfg = tiny_config(lowlevel="pd")
        cfg = dataclasses.replace(cfg, budget=dataclasses.replace(cfg.budget, ppo_chunks=chunks))
        assert Trainer(cfg).chunk_sizes == [4 // chunks] * chunks
        summary = run_training(cfg, tmp_path / f"chunks{chunks}")
        with (tmp_path / f"chunks{chunks}" / "metrics.csv").open() as f:
            phases = {r["phase"] for r in csv.DictReader(f)}
        assert phases == {"ppo"} and summary["pgpe_sim_steps"] == 0 and summary["final_alpha"] == 1.0
        runs.append(checkpoint.restore_leaves(tmp_path / f"chunks{chunks}", 2))
    assert runs[0].keys() == runs[1].keys()
    for key in runs[0]:
        np.testing.assert_array_equal(runs[0][key], runs[1][key], err_msg=key)

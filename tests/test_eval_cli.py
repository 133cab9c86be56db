"""`evoctl eval` end to end through real processes, on a budget=smoke sweep of two baselines and EvoControl;
plus its command line and run discovery in-process."""

import dataclasses
import json
import os
import shutil
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from evoctl_cli import run_evoctl

from evoctl import checkpoint, evaluate, scores
from evoctl.config import AnnealConfig, BudgetConfig, EnvConfig, LowLevelConfig, TrainConfig
from evoctl.envs import make_env, make_options
from evoctl.episode_cache import EpisodeCache, cache_key, environment_fingerprint
from evoctl.eval_args import UsageError, find_runs, parse_args
from evoctl.evaluate import (
    RANDOM_TORQUE_STREAM,
    RunError,
    _training_identity,
    env_label,
    env_options,
    episode_keys,
    make_random_rollout,
    method_labels,
    method_name,
    reference_origin,
    restore_run,
    variant_configs,
)

EPISODES = 8
# the sweep's job directories: env, low level, seed, then the job's other overrides
RUNS = tuple(f"reacher1d-{method}-seed0+budget=smoke" for method in ("mlp", "pd", "torque"))
PD_RUN = RUNS[1]


evoctl = run_evoctl


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eval")
    sweep = root / "sweep"
    result = evoctl(
        "train",
        "-m",
        "budget=smoke",
        "env=reacher1d",
        "lowlevel=pd,torque,mlp",
        "seed=0",
        f"hydra.sweep.dir={sweep}",
        cwd=root,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(p.name for p in sweep.iterdir() if (p / "config.yaml").is_file()) == list(RUNS)
    return sweep


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/maps").is_file(), reason="counts Linux's memory mappings")
def test_an_evaluation_holds_the_compiled_code_of_a_few_configs_only(sweep, monkeypatch):
    """On a CPU each config's compiled evaluation holds memory mappings of its own (about 420 on reacher1d):
    kept them all, Table 3's 140 configs in one process would come near Linux's 65,530. Past HELD_CONFIGS
    they are released, and a config evaluated again after its release scores the same."""
    monkeypatch.setattr(evaluate, "HELD_CONFIGS", 1)
    mappings = lambda: len(Path("/proc/self/maps").read_text().splitlines())
    after, returns = [], []
    for name in (*RUNS, RUNS[0]):
        run = restore_run(sweep / name)
        returns.append(evaluate.evaluate_run(run, EPISODES, seed=0)["return"].to_numpy())
        after.append(mappings())
        assert len(evaluate._HELD) == 1
    assert after[2] - after[0] < 300, after  # kept: about +840 for two more configs
    np.testing.assert_array_equal(returns[3], returns[0])
    evaluate.release_compiled()


def test_a_configs_runs_are_evaluated_together_whatever_their_paths(tmp_path):
    """Sorted by path a sweep's variants interleave (`mlp-seed0`, `mlp-seed0+<variant>`, `mlp-seed1`): the
    evaluation takes each config's runs together, so one config's compiled code is held at a time."""
    from omegaconf import OmegaConf

    from evoctl.config import to_dict
    from evoctl.evaluate import _evaluation_order

    base = TrainConfig(budget=BudgetConfig(name="smoke"))
    variant = dataclasses.replace(base, pgpe=dataclasses.replace(base.pgpe, generations=3))
    runs = []
    for seed in (0, 1):
        for suffix, cfg in (("", base), ("+pgpe.generations=3", variant)):
            run = tmp_path / f"mlp-seed{seed}{suffix}"
            run.mkdir()
            saved = OmegaConf.create(to_dict(dataclasses.replace(cfg, seed=seed)))
            OmegaConf.save(saved, run / "config.yaml")
            runs.append(run)
    (tmp_path / "unreadable").mkdir()
    (tmp_path / "unreadable" / "config.yaml").write_text("ppo: [")
    runs = sorted([*runs, tmp_path / "unreadable"])
    assert [p.name for p in runs] == [
        "mlp-seed0",
        "mlp-seed0+pgpe.generations=3",
        "mlp-seed1",
        "mlp-seed1+pgpe.generations=3",
        "unreadable",
    ]
    assert [p.name for p in _evaluation_order(runs)] == [
        "mlp-seed0",
        "mlp-seed1",
        "mlp-seed0+pgpe.generations=3",
        "mlp-seed1+pgpe.generations=3",
        "unreadable",
    ]


def damage_state(run: Path, step: int) -> None:
    """Truncates the array data files of checkpoint `step`'s state, as a copy cut short leaves them."""
    data = [p for p in (run / "checkpoints" / str(step) / "state").rglob("*") if p.is_file()]
    data = [p for p in data if "/d/" in str(p)]
    assert data
    for path in data:
        path.write_bytes(path.read_bytes()[:10])


def make_bad_runs(sweep: Path, broken: Path) -> None:
    """A corrupt checkpoint, one of a config this version cannot build, and a run without checkpoints."""
    corrupt = broken / "corrupt-pd"
    shutil.copytree(sweep / PD_RUN, corrupt)
    step = checkpoint.latest_step(corrupt)
    damage_state(corrupt, step)
    incompatible = broken / "incompatible-torque"
    shutil.copytree(sweep / RUNS[2], incompatible)
    meta_file = incompatible / "checkpoints" / str(step) / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["config"]["ppo"]["future_option"] = 1
    meta_file.write_text(json.dumps(meta))
    (broken / "no-checkpoint").mkdir()  # as a run killed before its first checkpoint leaves it
    for name in ("config.yaml", "versions.json"):
        shutil.copy(sweep / PD_RUN / name, broken / "no-checkpoint" / name)
    copy = broken / "copy-of-pd"  # the same training (config and seed), stopped one checkpoint earlier
    shutil.copytree(sweep / PD_RUN, copy)
    shutil.rmtree(copy / "checkpoints" / str(step))
    conf = broken / "conf"  # Hydra's config folder of a source tree: a config.yaml, not a run
    conf.mkdir()
    shutil.copy(sweep / PD_RUN / "config.yaml", conf / "config.yaml")


@pytest.fixture(scope="module")
def evaluated(sweep):
    """The sweep, bad runs and an empty directory, evaluated twice into out_a and out_b."""
    root = sweep.parent
    make_bad_runs(sweep, root / "broken")
    (root / "empty").mkdir()
    results = {}
    for name in ("out_a", "out_b"):
        results[name] = evoctl(
            "eval",
            f"runs={sweep},{root / 'broken'}",
            f"runs={root / 'empty'}",
            f"episodes={EPISODES}",
            f"out={root / name}",
            cwd=root,
        )
        assert results[name].returncode == 0, results[name].stderr[-3000:]
    return root, results


@pytest.mark.slow
def test_outputs_have_exactly_the_listed_columns(evaluated):
    root, _ = evaluated
    out = root / "out_a"
    episodes = pd.read_csv(out / "episodes.csv")
    assert tuple(episodes.columns) == scores.EPISODE_COLUMNS
    summary = pd.read_csv(out / "summary.csv")
    assert tuple(summary.columns) == scores.SUMMARY_COLUMNS
    aggregate = pd.read_csv(out / "aggregate.csv")  # one env: each method's aggregate is its score there
    assert tuple(aggregate.columns) == scores.AGGREGATE_COLUMNS and (aggregate["n_envs"] == 1).all()
    np.testing.assert_allclose(
        aggregate["iqm_score"], summary.set_index("method").loc[aggregate["method"]]["normalized_score"]
    )
    differences = pd.read_csv(out / "differences.csv")  # the two others against the best baseline, one seed
    assert tuple(differences.columns) == scores.DIFFERENCE_COLUMNS and len(differences) == 2
    best = summary["best_baseline_method"].iloc[0]
    assert (differences["baseline"] == best).all() and best not in set(differences["method"])
    assert differences["return_diff_ci_low"].notna().all() and differences["seed_p_value"].isna().all()
    # one env: the probability of improvement over envs is the env's; the best baseline's own is 0.5
    improvement = aggregate.set_index("method")["prob_improvement"]
    assert improvement[best] == 0.5 and aggregate["prob_improvement_ci_low"].isna().all()  # one seed
    np.testing.assert_array_equal(improvement[differences["method"]], differences["prob_improvement"])
    assert len(episodes) == len(RUNS) * EPISODES
    for _, run in episodes.groupby("run_dir"):
        assert list(run["episode"]) == list(range(EPISODES))
        assert (run["checkpoint_step"] == 2).all() and (run["seed"] == 0).all()
        assert (run["budget_sections"] == 2).all()  # finished: no run of the table is marked
    assert sorted(Path(p).name for p in episodes["run_dir"].unique()) == list(RUNS)
    table = (out / "table.md").read_text().splitlines()
    assert "| Environment | pd | torque | mlp |" in table
    assert any(line.startswith("| reacher1d | ") and " ± " in line for line in table)
    assert not any(scores.UNFINISHED_MARK in line for line in table)
    curves = pd.read_csv(out / "curves.csv")  # the training curves of the scored runs
    assert tuple(curves.columns) == scores.CURVE_COLUMNS
    assert set(curves["method"]) == {"pd", "torque", "mlp"} and (curves["n_runs"] == 1).all()
    for _, curve in curves.groupby("method"):
        assert curve["sim_steps"].is_monotonic_increasing and curve["mean_return"].notna().all()
        assert curve["ppo_sim_steps"].is_monotonic_increasing and curve["ppo_sim_steps"].notna().all()
    # PPO's share of the simulator steps: all of a baseline's, less than all of EvoControl's (PGPE's)
    ends = curves.groupby("method")[["ppo_sim_steps", "sim_steps"]].max()
    assert ends.loc["pd", "ppo_sim_steps"] == ends.loc["pd", "sim_steps"]
    assert ends.loc["mlp", "ppo_sim_steps"] < ends.loc["mlp", "sim_steps"]
    for name in ("scores.png", "curves.png", "curves_sim_steps.png"):
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000, name
    record = json.loads((out / "eval.json").read_text())  # the call's provenance
    assert record["args"]["episodes"] == EPISODES and record["args"]["seed"] == 0
    assert record["args"]["reference"] is None and not any("reference=" in line for line in table)
    assert record["runs_scored"] == sorted(episodes["run_dir"].unique())
    assert len(record["not_evaluated"]) == 5  # the broken/ runs and empty/ (test_bad_runs_...)
    assert record["budget_mismatches"] == []  # one budget
    assert record["environment"]["packages"]["jax"] and "git_commit" in record["environment"]


@pytest.mark.slow
def test_best_baseline_scores_100_random_scores_0_and_cis_contain_means(evaluated):
    root, _ = evaluated
    summary = pd.read_csv(root / "out_a" / "summary.csv").set_index("method")
    assert list(summary.index) == ["pd", "torque", "mlp"]
    assert (summary["n_seeds"] == 1).all() and (summary["n_episodes"] == EPISODES).all()
    assert (summary["n_unfinished"] == 0).all()
    best = summary["best_baseline_method"].iloc[0]
    assert (summary["best_baseline_method"] == best).all() and best in ("pd", "torque")
    assert summary.loc[best, "mean_return"] == summary.loc[["pd", "torque"], "mean_return"].max()
    assert summary.loc[best, "normalized_score"] == 100.0
    j_random = summary["random_return"].iloc[0]
    assert scores.compute_normalized(j_random, j_random, summary.loc[best, "best_baseline_return"]) == 0.0
    cached = pd.read_csv(root / "out_a" / "random_reference.csv")
    assert list(cached["episodes"]) == [EPISODES] and list(cached["seed"]) == [0]
    assert cached["mean_return"].iloc[0] == j_random
    assert j_random < summary.loc[best, "mean_return"]  # a trained baseline beats random torques
    for low, mean, high in (
        ("return_ci_low", "mean_return", "return_ci_high"),
        ("score_ci_low", "normalized_score", "score_ci_high"),
    ):
        assert (summary[low] < summary[mean]).all() and (summary[mean] < summary[high]).all()
    episodes = pd.read_csv(root / "out_a" / "episodes.csv")
    means = episodes.groupby("method")["return"].mean()
    pd.testing.assert_series_equal(means.loc[summary.index], summary["mean_return"], check_names=False)


@pytest.mark.slow
def test_the_same_seed_gives_the_same_csvs(evaluated):
    root, _ = evaluated
    for name in (
        "episodes.csv",
        "summary.csv",
        "aggregate.csv",
        "differences.csv",
        "random_reference.csv",
        "table.md",
        "curves.csv",
    ):
        assert (root / "out_a" / name).read_bytes() == (root / "out_b" / name).read_bytes(), name


@pytest.mark.slow
def test_bad_runs_are_reported_by_name_and_skipped(evaluated):
    root, results = evaluated
    stderr = results["out_a"].stderr
    broken = root / "broken"
    lines = [line for line in stderr.splitlines() if "skipped" in line]
    corrupt = broken / "corrupt-pd"
    assert any(
        f"{corrupt}: checkpoint 2 is partial or corrupt" in line
        and f"move {corrupt / 'checkpoints' / '2'} aside to evaluate checkpoint 1 instead (or pass "
        "checkpoint=1: every run's)"
        in line
        for line in lines
    )
    assert any(
        f"{broken / 'copy-of-pd'}: the same config and seed as {root / 'sweep' / PD_RUN} "
        "(checkpoint 2; this one's: 1), which is scored instead" in line
        for line in lines
    )
    assert any(
        f"{broken / 'incompatible-torque'}: checkpoint 2 has an incompatible config" in line
        and "future_option" in line
        for line in lines
    )
    assert any(f"{broken / 'no-checkpoint'}: no complete checkpoint" in line for line in lines)
    assert f"{root / 'empty'}: no evoctl run here" in stderr
    assert "3 of 7 run(s) evaluated, 4 skipped" in stderr
    assert str(broken / "conf") not in stderr  # not taken for a run
    assert "Traceback" not in stderr and "Event loop is closed" not in stderr


@pytest.mark.slow
def test_an_eval_into_an_out_another_eval_is_writing_is_refused(evaluated):
    """Two evaluations into one out would each rewrite the episode cache from the copy it read: the second
    is refused while the first holds out/.evoctl-eval.lock, and writes nothing there."""
    import fcntl

    root, _ = evaluated
    out = root / "out_locked"
    out.mkdir()
    with open(out / evaluate.EVAL_LOCK_FILE, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running evaluation holds it
        refused = evoctl("eval", f"runs={root / 'sweep' / PD_RUN}", f"out={out}", cwd=root, timeout=120)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert f"out={out} is in use by another evoctl eval" in refused.stderr
    assert [p.name for p in out.iterdir()] == [evaluate.EVAL_LOCK_FILE]


@pytest.mark.slow
def test_existing_outputs_are_kept_unless_overwrite(evaluated):
    root, _ = evaluated
    out = root / "out_c"
    shutil.copytree(root / "out_a", out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    refused = evoctl("eval", f"runs={root / 'sweep'}", f"out={out}", cwd=root, timeout=120)
    assert refused.returncode != 0
    held = "already holds episodes.csv, summary.csv, aggregate.csv, differences.csv, table.md"
    assert held in refused.stderr
    assert "overwrite=true" in refused.stderr and "Traceback" not in refused.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    pd_run = root / "sweep" / PD_RUN
    into_run = evoctl("eval", f"runs={pd_run}", f"out={pd_run}", "overwrite=true", cwd=root, timeout=120)
    assert into_run.returncode != 0 and "Traceback" not in into_run.stderr
    assert f"out={pd_run} is a training run's directory" in into_run.stderr
    under_file = evoctl(
        "eval", f"runs={pd_run}", f"out={pd_run / 'config.yaml' / 'x'}", cwd=root, timeout=120
    )
    assert under_file.returncode != 0 and "Traceback" not in under_file.stderr
    assert f"out={pd_run / 'config.yaml' / 'x'}: {pd_run / 'config.yaml'} is a file, not a directory" in (
        under_file.stderr
    )

    replaced = evoctl(
        "eval", f"runs={pd_run}", f"episodes={EPISODES}", f"out={out}", "overwrite=true", cwd=root
    )
    assert replaced.returncode == 0, replaced.stderr[-3000:]
    assert "random reference reacher1d: J_random" in replaced.stderr and "(cached in" in replaced.stderr
    episodes = pd.read_csv(out / "episodes.csv")
    assert set(episodes["method"]) == {"pd"} and len(episodes) == EPISODES
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["method"]) == ["pd"] and summary["normalized_score"].iloc[0] == 100.0
    old = pd.read_csv(root / "out_a" / "summary.csv")
    assert summary["random_return"].iloc[0] == old["random_return"].iloc[0]
    assert (out / "random_reference.csv").read_bytes() == before["random_reference.csv"]

    copy = root / "zz-copies" / "pd"  # a whole copy of the run, after it by path: skipped before its rollouts
    shutil.copytree(pd_run, copy)
    once = evoctl("eval", f"runs={pd_run},{copy}", f"episodes={EPISODES}", f"out={root / 'out_e'}", cwd=root)
    assert once.returncode == 0, once.stderr[-3000:]
    assert f"[2/2] skipped {copy}: the same config and seed as {pd_run} (checkpoint 2; this one's: 2)" in (
        once.stderr
    )
    assert once.stderr.count(": return ") == 1  # one evaluation's rollouts, not two
    assert pd.read_csv(root / "out_e" / "episodes.csv")["run_dir"].unique().tolist() == [str(pd_run)]


@pytest.mark.slow
def test_a_checkpoint_already_rolled_out_into_out_is_read_from_its_cache(evaluated):
    """A call killed part way, or called again, reuses out/episode_cache.csv: the same rows, bit for bit,
    without the rollouts; a checkpoint whose files changed since is rolled out again."""
    root, _ = evaluated
    out = root / "out_cache"
    shutil.copytree(root / "out_a", out)  # holds the cache of out_a's call
    mlp_run = root / "sweep" / RUNS[0]
    state_file = next(p for p in (mlp_run / "checkpoints" / "2").rglob("*") if p.is_file())
    stat = state_file.stat()
    os.utime(state_file, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))  # another file there now
    again = evoctl("eval", f"runs={root / 'sweep'}", f"episodes={EPISODES}", f"out={out}", "overwrite=true")
    assert again.returncode == 0, again.stderr[-3000:]
    log = [line for line in again.stderr.splitlines() if ": return " in line]
    assert len(log) == 3, again.stderr
    for line in log:
        assert (f"(cached in {out / 'episode_cache.csv'})" in line) == (RUNS[0] not in line), line
    before = pd.read_csv(root / "out_a" / "episodes.csv")
    after = pd.read_csv(out / "episodes.csv")
    pd.testing.assert_frame_equal(
        after, before[before["run_dir"].isin(set(after["run_dir"]))].reset_index(drop=True)
    )
    cache = pd.read_csv(out / "episode_cache.csv")
    assert cache.groupby("cache_key").size().tolist() == [EPISODES] * cache["cache_key"].nunique()
    # out_a's four rolled out (the sweep's three, and broken/copy-of-pd, outdone after its rollouts), and the
    # mlp checkpoint with its new file
    assert cache["cache_key"].nunique() == 5


def test_the_episode_cache_round_trips_and_a_bad_one_costs_only_itself(tmp_path, caplog):
    rows = pd.DataFrame(
        {
            "env": "reacher1d",
            "method": "pd",
            "seed": 0,
            "run_dir": "runs/a",
            "checkpoint_step": 2,
            "budget_sections": 2,
            "budget_hl_steps": 1024,
            "episode": [0, 1, 2],
            "return": [-1 / 3, float("nan"), 2.0**-40],
            "violations": 0.0,
        },
        columns=list(scores.EPISODE_COLUMNS),
    )
    cache = EpisodeCache(tmp_path)
    cache.put("k1", rows)
    again = EpisodeCache(tmp_path)  # read back from the file
    pd.testing.assert_frame_equal(again.get("k1", Path("elsewhere/a"), 3), rows.assign(run_dir="elsewhere/a"))
    assert again.get("k1", Path("runs/a"), 4) is None and again.get("k2", Path("runs/a"), 3) is None
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temporary file, renamed
    (tmp_path / "episode_cache.csv").write_text('cache_key,env\n"unterminated')
    with caplog.at_level("WARNING"):
        bad = EpisodeCache(tmp_path)
    assert "episode_cache.csv does not read" in caplog.text and bad.get("k1", Path("runs/a"), 3) is None
    bad.put("k1", rows)  # starts it anew
    assert EpisodeCache(tmp_path).get("k1", Path("runs/a"), 3) is not None
    (tmp_path / "episode_cache.csv").unlink()
    (tmp_path / "episode_cache.csv").mkdir()  # a write that fails: warned of once, the call goes on
    caplog.clear()
    with caplog.at_level("WARNING"):
        blocked = EpisodeCache(tmp_path)
        blocked.put("k1", rows)
        blocked.put("k2", rows)
    assert caplog.text.count("this evaluation goes on without caching its rollouts") == 1, caplog.text
    assert blocked.get("k2", Path("runs/a"), 3) is not None  # kept in memory for this call


def test_a_cache_key_changes_with_the_checkpoints_files_and_the_xla_flags(tmp_path, monkeypatch):
    step_dir = tmp_path / "run" / "checkpoints" / "2"
    step_dir.mkdir(parents=True)
    (step_dir / "state").write_bytes(b"1234")
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    key, environment = cache_key(tmp_path / "run", 2, 8, 0), environment_fingerprint()
    assert cache_key(tmp_path / "run", 2, 8, 0) == key
    assert len({key, cache_key(tmp_path / "run", 2, 16, 0), cache_key(tmp_path / "run", 2, 8, 1)}) == 3
    monkeypatch.setenv("EVOCTL_COMPILATION_CACHE", str(tmp_path / "elsewhere"))  # changes no number
    monkeypatch.setenv("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # nor does a memory setting
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)  # nor naming the platform: the key has the devices
    assert cache_key(tmp_path / "run", 2, 8, 0) == key and environment_fingerprint() == environment
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")  # may change a GPU's
    assert cache_key(tmp_path / "run", 2, 8, 0) != key
    assert environment_fingerprint() != environment  # random_reference.csv's key: J_random is computed anew
    monkeypatch.delenv("XLA_FLAGS")
    (step_dir / "state").write_bytes(b"12345")
    assert cache_key(tmp_path / "run", 2, 8, 0) != key


@pytest.mark.slow
def test_reference_csv_fixes_the_scale_across_sweeps(evaluated):
    root, _ = evaluated
    result = evoctl(
        "eval",
        f"runs={root / 'sweep' / 'reacher1d-mlp-seed0+budget=smoke'}",
        f"episodes={EPISODES}",
        f"reference={root / 'out_a' / 'summary.csv'}",
        f"out={root / 'out_d'}",
        cwd=root,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert not (root / "out_d" / "random_reference.csv").exists()  # J_random came from the reference
    alone = pd.read_csv(root / "out_d" / "summary.csv").set_index("method").loc["mlp"]
    together = pd.read_csv(root / "out_a" / "summary.csv").set_index("method").loc["mlp"]
    pd.testing.assert_series_equal(alone, together)
    reference = root / "out_a" / "summary.csv"
    table = (root / "out_d" / "table.md").read_text()
    # out_a's own eval.json says which episodes and seed its references were measured over
    assert (
        f"J_random and J_best are fixed by reference={reference} (written by an evaluation of {EPISODES} "
        "episodes per checkpoint, seed=0), not computed" in table
    )
    assert "was measured over" not in result.stderr  # the same episodes and seed: no warning
    record = json.loads((root / "out_d" / "eval.json").read_text())
    assert record["args"]["reference"] == str(reference)
    assert record["reference_origin"] == {"episodes": EPISODES, "seed": 0, "checkpoint": None}
    # J_best is the reference's, but there is no baseline here to compare episodes with
    assert "reacher1d: no baseline in this evaluation, so differences.csv has no row for it" in result.stderr
    assert pd.read_csv(root / "out_d" / "differences.csv").empty
    # other episodes than the reference's: its J_random and J_best met other start states, which is said
    fewer = evoctl(
        "eval",
        f"runs={root / 'sweep' / 'reacher1d-mlp-seed0+budget=smoke'}",
        "episodes=4",
        f"reference={reference}",
        f"out={root / 'out_d4'}",
        cwd=root,
    )
    assert fewer.returncode == 0, fewer.stderr[-3000:]
    assert (
        f"was measured over {EPISODES} episodes of seed 0, and this evaluation runs 4 of seed 0"
        in fewer.stderr
    )


def test_a_reference_origin_is_only_an_eval_json_that_wrote_that_summary(tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    summary = out / "summary.csv"
    assert reference_origin(summary) is None  # no eval.json beside it
    record = {"cwd": str(tmp_path), "args": {"out": "results", "episodes": 16, "seed": 3}}
    (out / "eval.json").write_text(json.dumps(record))
    assert reference_origin(summary) == {"episodes": 16, "seed": 3, "checkpoint": None}  # before checkpoint=
    at_4 = {**record, "args": {**record["args"], "checkpoint": 4}}
    (out / "eval.json").write_text(json.dumps(at_4))
    assert reference_origin(summary) == {"episodes": 16, "seed": 3, "checkpoint": 4}
    chained = {**record, "args": {**record["args"], "reference": "x.csv"}, "reference_origin": at_4["args"]}
    (out / "eval.json").write_text(json.dumps(chained))  # its references came from an earlier call at 4
    assert reference_origin(summary) == {"episodes": 16, "seed": 3, "checkpoint": 4}
    (out / "eval.json").write_text(json.dumps(record))
    assert reference_origin(out / "my_refs.csv") is None  # another CSV in that directory
    (out / "eval.json").write_text(json.dumps({**record, "args": {**record["args"], "out": "elsewhere"}}))
    assert reference_origin(summary) is None  # a copied eval.json of another call
    (out / "eval.json").write_text("{not json")
    assert reference_origin(summary) is None


@pytest.mark.slow
def test_evocontrol_scored_against_a_baseline_of_another_budget_is_flagged(evaluated, tmp_path):
    """pd trained for 2048 high-level steps, mlp for 1024, each method's runs of one budget, so no label
    names it: the log and table.md say R compares trainings of unequal length. The sweep's own are of one."""
    root, _ = evaluated
    assert "unequal length" not in (root / "out_a" / "table.md").read_text()
    runs = tmp_path / "runs"
    for name in (RUNS[0], PD_RUN):
        shutil.copytree(root / "sweep" / name, runs / name)
    for meta_file in (runs / PD_RUN / "checkpoints").glob("*/meta/metadata"):
        meta = json.loads(meta_file.read_text())
        meta["config"]["budget"]["hl_steps"] = 2048
        meta_file.write_text(json.dumps(meta))
    out = tmp_path / "out"
    result = evoctl("eval", f"runs={runs}", f"episodes={EPISODES}", f"out={out}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    note = "reacher1d: mlp for 1024, J_best's pd for 2048"
    assert note in result.stderr and "R compares trainings of unequal length" in result.stderr
    assert note in (out / "table.md").read_text()
    mismatch = {"env": "reacher1d", "method": "mlp", "hl_steps": "1024", "baseline": "pd"}
    assert json.loads((out / "eval.json").read_text())["budget_mismatches"] == [
        {**mismatch, "baseline_hl_steps": "2048"}
    ]
    episodes = pd.read_csv(out / "episodes.csv")
    assert episodes.groupby("method")["budget_hl_steps"].unique().map(list).to_dict() == {
        "mlp": [1024],
        "pd": [2048],
    }


@pytest.mark.slow
def test_checkpoint_scores_every_run_at_that_step_and_skips_the_runs_without_it(evaluated):
    """checkpoint=1: the sweep's runs (checkpoints 1 and 2) at their first section, marked as before the end
    of their budget; checkpoint=3: none has it, each is named with the checkpoints it has."""
    root, _ = evaluated
    out = root / "out_checkpoint"
    sweep = root / "sweep"
    first = evoctl("eval", f"runs={sweep}", f"episodes={EPISODES}", "checkpoint=1", f"out={out}", cwd=root)
    assert first.returncode == 0, first.stderr[-3000:]
    episodes = pd.read_csv(out / "episodes.csv")
    assert (episodes["checkpoint_step"] == 1).all() and (episodes["budget_sections"] == 2).all()
    assert sorted(Path(p).name for p in episodes["run_dir"].unique()) == sorted(RUNS)
    assert "checkpoint 1 of each run" in (out / "table.md").read_text().splitlines()[0]
    assert (pd.read_csv(out / "summary.csv")["n_unfinished"] == 1).all()
    assert json.loads((out / "eval.json").read_text())["args"]["checkpoint"] == 1
    at_end = pd.read_csv(root / "out_a" / "episodes.csv")  # checkpoint 2: other policies, other returns
    assert not np.array_equal(episodes.sort_values(["run_dir", "episode"])["return"], at_end["return"])
    none = evoctl("eval", f"runs={sweep}", "checkpoint=3", f"out={out}", "overwrite=true", cwd=root)
    assert none.returncode != 0 and "Traceback" not in none.stderr
    assert f"{sweep / PD_RUN}: no complete checkpoint 3 (checkpoint=): it has 1, 2" in none.stderr
    assert "none of the 3 run(s) could be evaluated" in none.stderr
    assert f"({out} keeps an earlier evaluation's episodes.csv, summary.csv," in none.stderr
    pd.testing.assert_frame_equal(pd.read_csv(out / "episodes.csv"), episodes)  # nothing replaced them
    # a damaged checkpoint asked for by checkpoint=: the hint is another checkpoint=, not moving it aside
    corrupt = root / "broken" / "corrupt-pd"
    with pytest.raises(RunError, match="is partial or corrupt") as raised:
        restore_run(corrupt, 2)
    assert str(raised.value).endswith(
        "; pass checkpoint=1 (every run's) to evaluate its checkpoint 1 instead"
    )
    assert "aside" not in str(raised.value)
    first_damaged = root / "first-damaged-pd"  # its checkpoint 1 damaged: the nearest other is the later 2
    shutil.copytree(sweep / PD_RUN, first_damaged)
    damage_state(first_damaged, 1)
    with pytest.raises(RunError, match="checkpoint 1 is partial or corrupt") as raised:
        restore_run(first_damaged, 1)
    assert str(raised.value).endswith(
        "; pass checkpoint=2 (every run's) to evaluate its checkpoint 2 instead"
    )


def test_unknown_argument_fails_listing_the_valid_ones(tmp_path):
    result = evoctl("eval", "runs=x", "episode=3", cwd=tmp_path, timeout=120)
    assert result.returncode != 0
    assert (
        "unknown argument 'episode=3'; valid arguments: runs, episodes, out, seed, checkpoint, reference, "
        "overwrite" in (result.stderr)
    )
    assert "Traceback" not in result.stderr and not (tmp_path / "eval").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        ([], "runs= is required"),
        (["runs=a", "episodes=0"], "episodes=0: must be positive"),
        (["runs=a", "episodes=many"], "episodes='many': must be an integer"),
        (["runs=a", "seed=-1"], "seed=-1: must be >= 0"),
        (["runs=a", "seed=4294967296"], "seed=4294967296: must be an integer in [0, 2**32)"),  # would alias 0
        (["runs=a", "overwrite=maybe"], "overwrite='maybe': must be true or false"),
        (["runs=a", "out="], "out= needs a value"),
        (["runs=a", "checkpoint=0"], "checkpoint=0: must be positive (a checkpoint step"),
        (
            ["runs=a", "checkpoint=last"],
            "checkpoint='last': must be an integer (a checkpoint step: the sections",
        ),
        (["runs=a", "sweep"], "unknown argument 'sweep'; valid"),
        (["multirun/2026-12-18"], "unknown argument 'multirun/2026-12-18' (a path is given as runs=<it>)"),
    ],
)
def test_bad_arguments(argv, message):
    with pytest.raises(UsageError) as err:
        parse_args(argv)
    assert message in str(err.value)


def test_arguments_are_typed_and_runs_accumulate():
    args = parse_args(
        ["runs=a,b", "runs=c", "episodes=16", "seed=3", "out=o", "overwrite=true", "reference=r.csv"]
    )
    assert args.runs == ("a", "b", "c") and args.episodes == 16 and args.seed == 3
    assert args.out == Path("o") and args.overwrite is True and args.reference == Path("r.csv")
    assert parse_args(["runs=a"]).episodes == 128 and parse_args(["runs=a"]).checkpoint is None
    assert parse_args(["runs=a", "checkpoint=2", "checkpoint=latest"]).checkpoint is None
    assert parse_args(["runs=a", "checkpoint=3"]).checkpoint == 3


def test_runs_are_found_in_runs_sweeps_and_globs(tmp_path):
    for run in ("s1/a-seed0", "s1/a-seed1", "s2/deep/b-seed0", "single"):
        (tmp_path / run / "checkpoints").mkdir(parents=True)
        (tmp_path / run / "config.yaml").write_text("seed: 0\n")
    (tmp_path / "s1" / ".hydra").mkdir()
    (tmp_path / "s1" / ".hydra" / "config.yaml").write_text("hidden: true\n")
    (tmp_path / "nothing").mkdir()
    (tmp_path / "conf").mkdir()  # a config.yaml alone is Hydra's, not a run
    (tmp_path / "conf" / "config.yaml").write_text("defaults: []\n")
    (tmp_path / "killed" / "early").mkdir(parents=True)  # a run killed before its first checkpoint is one
    (tmp_path / "killed" / "early" / "config.yaml").write_text("seed: 0\n")
    (tmp_path / "killed" / "early" / "versions.json").write_text("{}\n")
    (tmp_path / "s1" / "multirun.yaml").write_text("hydra: {}\n")  # a sweep's file beside its runs
    runs, problems = find_runs(
        [
            str(tmp_path / "s*"),
            str(tmp_path / "s1" / "*"),  # its runs, and multirun.yaml, which is no run
            str(tmp_path / "s1" / "*.yaml"),
            str(tmp_path / "single"),
            str(tmp_path / "s1" / "a-seed0"),
            str(tmp_path / "nothing"),
            str(tmp_path / "gone"),
            str(tmp_path / "gone*"),
            str(tmp_path / "conf"),
            str(tmp_path / "killed"),
        ]
    )
    found = [str(p.relative_to(tmp_path.resolve())) for p in runs]
    assert found == ["killed/early", "s1/a-seed0", "s1/a-seed1", "s2/deep/b-seed0", "single"]  # sorted, once
    nothing = (
        "no evoctl run here (a run directory holds config.yaml and checkpoints/ or versions.json; a sweep "
        "directory holds run directories)"
    )
    assert problems == [
        f"runs={tmp_path / 's1' / '*.yaml'}: matches no directory",
        f"{tmp_path / 'nothing'}: {nothing}",
        f"runs={tmp_path / 'gone'}: no such file or directory",
        f"runs={tmp_path / 'gone*'}: matches nothing",
        f"{tmp_path / 'conf'}: {nothing}",
    ]


def test_method_names_mark_non_linear_anneals_of_evocontrol_only():
    cfg = lambda name, **anneal: TrainConfig(lowlevel=LowLevelConfig(name), anneal=AnnealConfig(**anneal))
    assert method_name(cfg("mlp")) == "mlp"
    assert method_name(cfg("mlp", schedule="none")) == "mlp[none]"
    assert method_name(cfg("mlp_joint", schedule="cosine")) == "mlp_joint[cosine]"
    assert method_name(cfg("mlp", schedule="fixed", value=0.25)) == "mlp[fixed=0.25]"
    # the name is what tells two fixed values apart: not merged by rounding to 6 digits
    assert method_name(cfg("mlp", schedule="fixed", value=0.5000001)) == "mlp[fixed=0.5000001]"
    assert method_name(cfg("mlp", schedule="fixed", value=1)) == "mlp[fixed=1]"
    assert method_name(cfg("mlp", schedule="step", steps=3)) == "mlp[step=3]"
    assert method_name(cfg("pd", schedule="none")) == "pd"  # baselines run at alpha = 1 anyway
    # an anneal that ends before training does: named, with the schedule where it is not linear
    assert method_name(cfg("mlp", end=0.875)) == "mlp[end=0.875]"
    assert method_name(cfg("mlp", schedule="cosine", end=0.75)) == "mlp[cosine,end=0.75]"
    assert method_name(cfg("mlp", schedule="step", steps=3, end=0.5)) == "mlp[step=3,end=0.5]"
    assert method_name(cfg("mlp", end=1 / 3)) == f"mlp[end={1 / 3!r}]"
    assert method_name(cfg("torque", end=0.5)) == "torque"


def test_variant_labels_name_the_fewest_keys_that_tell_the_configs_apart():
    base = TrainConfig(lowlevel=LowLevelConfig("torque"))
    small = BudgetConfig(name="small", hl_steps=300_000, sections=8, ppo_chunks=2, eval_episodes=64)
    smoke = BudgetConfig(name="smoke", hl_steps=1024, sections=2, ppo_chunks=1, eval_episodes=4)
    budgets = method_labels(
        [
            (Path("a"), dataclasses.replace(base, budget=small)),
            (Path("b"), dataclasses.replace(base, budget=smoke)),
        ]
    )
    assert budgets == {Path("a"): "torque{budget.name=small}", Path("b"): "torque{budget.name=smoke}"}
    lr = lambda value, sections: dataclasses.replace(
        base,
        ppo=dataclasses.replace(base.ppo, learning_rate=value),
        budget=dataclasses.replace(base.budget, sections=sections),
    )
    grid = method_labels([(Path("a"), lr(1e-3, 8)), (Path("b"), lr(1e-3, 4)), (Path("c"), lr(3e-4, 8))])
    assert grid == {  # neither key alone tells the three apart
        Path("a"): "torque{budget.sections=8,ppo.learning_rate=0.001}",
        Path("b"): "torque{budget.sections=4,ppo.learning_rate=0.001}",
        Path("c"): "torque{budget.sections=8,ppo.learning_rate=0.0003}",
    }
    # a search over three PGPE keys at once is labelled by one; eval.json's method_configs has all three
    pgpe = lambda pop, rollouts, gens: dataclasses.replace(
        TrainConfig(),
        pgpe=dataclasses.replace(TrainConfig().pgpe, pop_size=pop, rollouts=rollouts, generations=gens),
    )
    searched = [(Path("s"), pgpe(64, 4, 4)), (Path("t"), pgpe(256, 8, 8)), (Path("u"), pgpe(256, 8, 8))]
    labels = method_labels(searched)
    assert labels[Path("s")] == "mlp{pgpe.generations=4}" and labels[Path("t")] == "mlp{pgpe.generations=8}"
    assert variant_configs(searched, labels) == {
        "mlp{pgpe.generations=4}": {"pgpe.generations": 4, "pgpe.pop_size": 64, "pgpe.rollouts": 4},
        "mlp{pgpe.generations=8}": {"pgpe.generations": 8, "pgpe.pop_size": 256, "pgpe.rollouts": 8},
    }
    alone = [(Path("a"), lr(1e-3, 8))]
    assert variant_configs(alone, method_labels(alone)) == {}  # no variants


def test_runs_whose_configs_differ_are_scored_as_variants_not_seeds():
    base = TrainConfig()
    generations = lambda n, seed, env="reacher1d": dataclasses.replace(
        base, seed=seed, env=EnvConfig(env), pgpe=dataclasses.replace(base.pgpe, generations=n)
    )
    pd_run = dataclasses.replace(base, lowlevel=LowLevelConfig("pd"))
    runs = [
        (Path("a"), generations(8, 0)),
        (Path("b"), generations(8, 1)),
        (Path("c"), generations(2, 0)),
        (Path("f"), generations(8, 0, env="safety_reacher")),  # one method: one label on every env
        (Path("d"), dataclasses.replace(pd_run, devices=2)),  # devices: how it ran, not what it trained
        # a baseline ignores the anneal and PGPE: the same training
        (Path("e"), dataclasses.replace(pd_run, seed=1, anneal=AnnealConfig("none"))),
        (Path("g"), dataclasses.replace(pd_run, pgpe=dataclasses.replace(base.pgpe, generations=2))),
        # its own final evaluation's length, the PPO updates' and PGPE generations' split between reports:
        # not what it trained
        (
            Path("h"),
            dataclasses.replace(
                pd_run,
                seed=2,
                budget=dataclasses.replace(base.budget, eval_episodes=8, ppo_chunks=2, pgpe_chunks=2),
            ),
        ),
    ]
    labels = method_labels(runs)
    assert labels == {
        Path("a"): "mlp{pgpe.generations=8}",
        Path("b"): "mlp{pgpe.generations=8}",
        Path("c"): "mlp{pgpe.generations=2}",
        Path("f"): "mlp{pgpe.generations=8}",
        Path("d"): "pd",
        Path("e"): "pd",
        Path("g"): "pd",
        Path("h"): "pd",
    }
    episodes = pd.DataFrame(
        [
            ("reacher1d", "pd", seed, run, 1, 2, 1024, 0, 1.0, 0.0)
            for seed, run in ((0, "x"), (0, "y"), (1, "z"))
        ],
        columns=list(scores.EPISODE_COLUMNS),
    )
    assert scores.compute_method_returns(episodes)["n_seeds"].tolist() == [2]  # seeds, not directories


def test_a_low_level_option_labels_a_variant_unless_set_to_the_controllers_default():
    mlp = lambda **options: TrainConfig(lowlevel=LowLevelConfig("mlp", **options))
    runs = [(Path("a"), mlp()), (Path("b"), mlp(hidden_sizes=(64, 64))), (Path("c"), mlp(hidden_sizes=(16,)))]
    assert method_labels(runs) == {
        Path("a"): "mlp{lowlevel.hidden_sizes=[64, 64]}",  # unset: the controller's default
        Path("b"): "mlp{lowlevel.hidden_sizes=[64, 64]}",
        Path("c"): "mlp{lowlevel.hidden_sizes=[16]}",
    }
    assert _training_identity(runs[0][1]) == _training_identity(runs[1][1])
    pd_kp = lambda **options: TrainConfig(lowlevel=LowLevelConfig("pd_kp", **options))
    assert _training_identity(pd_kp(kp_scale_max=2)) == _training_identity(pd_kp())  # 2 is its 2.0
    delta = lambda **options: TrainConfig(lowlevel=LowLevelConfig("pd_delta", **options))
    assert set(method_labels([(Path("d"), delta()), (Path("e"), delta(max_delta=0.1))]).values()) == {
        "pd_delta{lowlevel.max_delta=default}",  # per joint: a quarter of its range
        "pd_delta{lowlevel.max_delta=0.1}",
    }


def test_runs_on_one_env_with_other_options_are_rows_of_their_own():
    """Another episode length or force threshold is another task: its own row and J_random, not pooled.
    A row names the options set away from the env's defaults, whatever else is evaluated with it."""
    assert env_label(EnvConfig("reacher1d")) == "reacher1d"
    assert env_label(EnvConfig("reacher1d", episode_sim_steps=500)) == "reacher1d{episode_sim_steps=500}"
    safe = EnvConfig("safety_reacher", force_threshold=2.0)
    assert env_label(safe) == "safety_reacher{force_threshold=2.0}"
    threshold = make_options("safety_reacher").force_threshold  # set to its default: the default's row
    assert env_label(EnvConfig("safety_reacher", force_threshold=threshold)) == "safety_reacher"
    close = [EnvConfig("reacher1d", kp=0.1234567), EnvConfig("reacher1d", kp=0.1234568)]
    assert env_label(close[0]) != env_label(close[1])  # exact, not rounded into one row
    # the random reference's cache and a training's identity tell tasks apart as the rows do
    explicit = EnvConfig("safety_reacher", force_threshold=threshold)
    assert env_options(explicit) == env_options(EnvConfig("safety_reacher")) == "{}"
    assert env_options(safe) == '{"force_threshold": 2.0}'
    same = [TrainConfig(env=env) for env in (explicit, EnvConfig("safety_reacher"))]
    assert _training_identity(same[0]) == _training_identity(same[1])  # one training, scored once
    assert _training_identity(TrainConfig(env=safe)) != _training_identity(same[1])


def test_random_reference_is_a_random_torque_at_every_simulator_step():
    env = make_env("reacher1d", episode_sim_steps=24)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    returns = make_random_rollout(env)(keys)["return"]
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    for key, got in zip(keys, returns, strict=True):
        sim = reset(key)  # the evaluation's start state for this episode key
        torques = jax.random.uniform(
            jax.random.fold_in(key, RANDOM_TORQUE_STREAM), (24, env.action_size), minval=-1.0, maxval=1.0
        )
        assert len({float(t[0]) for t in torques}) == 24  # a fresh torque every simulator step
        total = 0.0
        for torque in torques:
            sim = step(sim, torque)
            total += float(sim.reward)
        assert float(sim.done) == 1.0  # the episode is exactly episode_sim_steps long
        assert float(got) == pytest.approx(total, rel=1e-5)
    assert float(returns[0]) != float(returns[1])


def test_evaluation_keys_are_apart_from_the_training_seeds_keys():
    """With partitionable threefry, split(PRNGKey(0), 128)[:3] would be training seed 0's own three keys
    (PPO, low level, PGPE), and fold_in(key, 1) the bits Brax's reset draws the start state's noise from."""
    training = {tuple(np.asarray(k)) for k in jax.random.split(jax.random.PRNGKey(0), 3)}
    evaluation = {tuple(np.asarray(k)) for k in episode_keys(0, 128)}
    assert not training & evaluation
    key = episode_keys(0, 1)[0]
    reset_keys = {tuple(np.asarray(k)) for k in jax.random.split(key, 3)}
    assert tuple(np.asarray(jax.random.fold_in(key, RANDOM_TORQUE_STREAM))) not in reset_keys


def test_a_damaged_metrics_csv_costs_only_its_own_curve(tmp_path, caplog):
    from evoctl.evaluate import _training_metrics

    good, torn, headless = (tmp_path / name for name in ("good", "torn", "headless"))
    header = "phase,section,iteration,sim_steps,train/return\n"
    for run, text in (
        (good, header + "ppo,0,0,100,1.0\nppo,1,0,200,2.0\nppo,2,0,300,3.0\n"),
        (torn, header + "ppo,0,0,100,1.0\nppo,x\x00\x00,0,2\x00\n"),  # killed mid-write
        (headless, "garbage\n1\n"),
    ):
        run.mkdir()
        (run / "metrics.csv").write_text(text)
    episodes = pd.DataFrame(
        {"env": "ant", "method": "pd", "run_dir": [str(p) for p in (good, torn, headless, tmp_path / "gone")]}
    ).assign(checkpoint_step=2)
    with caplog.at_level("WARNING"):
        got = list(_training_metrics(episodes))
    assert [len(m) for _, _, m in got] == [
        2,
        1,
    ]  # good: sections 0 and 1 of checkpoint 2; torn: its whole row
    assert "headless/metrics.csv: no training curve (ValueError: no column phase, section" in caplog.text
    assert "gone/metrics.csv: no training curve" in caplog.text
    assert scores.compute_learning_curves(got)["n_runs"].tolist() == [2, 1]


def test_a_run_whose_checkpoints_is_a_file_is_named_as_such(tmp_path):
    (tmp_path / "config.yaml").write_text("seed: 0\n")
    (tmp_path / "versions.json").write_text("{}")
    (tmp_path / "checkpoints").write_text("not a directory")
    with pytest.raises(RunError, match="checkpoints is not a directory: a run keeps its checkpoints there"):
        restore_run(tmp_path)

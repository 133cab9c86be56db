"""The normalized-score arithmetic of `evoctl eval` (scores.py) against direct formulas; no JAX."""

import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from evoctl import scores


def make_episodes(returns_by_run: dict[tuple[str, str, int], list[float]]) -> pd.DataFrame:
    rows = []
    for (env, method, seed), returns in returns_by_run.items():
        for episode, value in enumerate(returns):
            rows.append(
                {
                    "env": env,
                    "method": method,
                    "seed": seed,
                    "run_dir": f"/runs/{env}-{method}-seed{seed}",
                    "checkpoint_step": 8,
                    "budget_sections": 8,
                    "budget_hl_steps": 1_000_000,
                    "episode": episode,
                    "return": value,
                    "violations": 0.0,
                }
            )
    return pd.DataFrame(rows, columns=list(scores.EPISODE_COLUMNS))


@pytest.fixture
def episodes():
    rng = np.random.default_rng(0)
    runs = {}
    for env, offset in (("ant", 0.0), ("hopper", 50.0)):
        for method, mean in (("pd", 10.0), ("torque", 30.0), ("mlp", 45.0), ("mlp[none]", 20.0)):
            for seed in range(3):
                runs[(env, method, seed)] = list(offset + mean + 5.0 * rng.standard_normal(16))
    return make_episodes(runs)


def test_ci_is_students_t_and_contains_the_mean():
    x = np.array([1.0, 2.0, 4.0, 8.0, 16.0])
    mean, low, high = scores.compute_ci(x)
    half = scipy.stats.t.ppf(0.975, 4) * np.std(x, ddof=1) / np.sqrt(5)  # 2.78, not the normal's 1.96
    assert mean == pytest.approx(6.2)
    assert (low, high) == pytest.approx((6.2 - half, 6.2 + half))
    assert low < mean < high


def test_the_pooled_ci_is_students_t_over_the_episodes_of_one_seed():
    """summary.csv's return_ci_* with one seed: t at n - 1 degrees of freedom over its episodes, so a few
    episodes are not given the normal's interval (17% too narrow at 8)."""
    x = [1.0, 2.0, 4.0, 8.0, 16.0, 3.0, 5.0, 7.0]
    row = scores.compute_method_returns(make_episodes({("ant", "pd", 0): x})).iloc[0]
    half = scipy.stats.t.ppf(0.975, 7) * np.std(x, ddof=1) / np.sqrt(8)
    assert (row["mean_return"], row["return_ci_low"], row["return_ci_high"]) == pytest.approx(
        (np.mean(x), np.mean(x) - half, np.mean(x) + half)
    )


def test_the_pooled_ci_clusters_the_seeds_rollouts_by_their_start_state():
    """Seeds meet the same start states: their rollouts of one episode are not independent samples. The
    pooled CI is Student's t over the episodes' means across seeds (t at episodes - 1), not over the
    seeds × episodes values, which would be sqrt(seeds) times narrower where the seeds agree."""
    x = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 3.0, 5.0, 7.0])
    row = scores.compute_method_returns(
        make_episodes({("ant", "pd", 0): list(x[:4]), ("ant", "pd", 1): list(x[4:])})
    ).iloc[0]
    by_episode = (x[:4] + x[4:]) / 2
    half = scipy.stats.t.ppf(0.975, 3) * np.std(by_episode, ddof=1) / np.sqrt(4)
    assert (row["mean_return"], row["return_ci_low"], row["return_ci_high"]) == pytest.approx(
        (x.mean(), x.mean() - half, x.mean() + half)
    )
    # three seeds that return the same on every start know no more of the starts than one seed does
    one = scores.compute_method_returns(make_episodes({("ant", "pd", 0): list(x)})).iloc[0]
    same = scores.compute_method_returns(make_episodes({("ant", "pd", s): list(x) for s in range(3)})).iloc[0]
    assert (same["return_ci_low"], same["return_ci_high"]) == pytest.approx(
        (one["return_ci_low"], one["return_ci_high"])
    )


def test_the_pooled_ci_is_the_cluster_robust_one_where_seeds_miss_episodes():
    """A seed with a non-finite episode: the pooled mean weighs every finite rollout alike, and the variance
    is the cluster-robust G/(G-1) · sum of squared cluster sums of residuals / n^2."""
    x = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 3.0, 5.0, 7.0])
    seed1 = [16.0, np.nan, 5.0, 7.0]
    mean, low, high = scores.compute_pooled_ci(list(x[:4]) + seed1, [0, 1, 2, 3] * 2)
    finite = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 5.0, 7.0])
    residual = finite - finite.mean()
    sums = np.array(
        [residual[0] + residual[4], residual[1], residual[2] + residual[5], residual[3] + residual[6]]
    )
    half = scipy.stats.t.ppf(0.975, 3) * np.sqrt(4 / 3 * np.sum(sums**2) / 7**2)
    assert (mean, low, high) == pytest.approx((finite.mean(), finite.mean() - half, finite.mean() + half))
    assert all(math.isnan(v) for v in scores.compute_pooled_ci([np.nan], [0]))
    assert scores.compute_pooled_ci([1.0, 3.0], [0, 0])[0] == 2.0  # one start state: no spread to tell
    assert math.isnan(scores.compute_pooled_ci([1.0, 3.0], [0, 0])[1])


def test_ci_of_one_value_has_no_width_and_nans_are_left_out():
    mean, low, high = scores.compute_ci([3.0])
    assert mean == 3.0 and math.isnan(low) and math.isnan(high)
    assert scores.compute_ci([1.0, np.nan, 3.0])[0] == 2.0
    assert all(math.isnan(v) for v in scores.compute_ci([]))


def test_normalized_score_maps_random_to_0_and_best_to_100_exactly():
    j_random, j_best = -319.99773025512695, -292.76049518585205
    assert scores.compute_normalized(j_random, j_random, j_best) == 0.0
    assert scores.compute_normalized(j_best, j_random, j_best) == 100.0
    assert scores.compute_normalized(-306.379, j_random, j_best) == pytest.approx(50.0, abs=0.01)
    assert np.isnan(scores.compute_normalized(1.0, 2.0, 2.0))  # J_best == J_random: undefined


def test_best_baseline_ignores_evocontrol_and_breaks_ties_by_name():
    returns = pd.DataFrame(
        {
            "env": ["ant"] * 4 + ["swimmer"],
            "method": ["torque", "pd", "mlp", "mlp_joint", "mlp"],
            "mean_return": [5.0, 5.0, 99.0, 98.0, 1.0],
        }
    )
    best = scores.compute_best_baselines(returns).set_index("env")
    assert best.loc["ant", "best_baseline_method"] == "pd"  # the tie with torque goes to the first name
    assert best.loc["ant", "best_baseline_return"] == 5.0
    assert best.loc["swimmer", "best_baseline_method"] == ""  # only EvoControl: no J_best
    assert np.isnan(best.loc["swimmer", "best_baseline_return"])


def test_summary_columns_scores_and_cis(episodes):
    method_returns = scores.compute_method_returns(episodes)
    random = {"ant": 0.0, "hopper": 40.0}
    summary = scores.compute_summary(method_returns, scores.compute_references(method_returns, random))
    assert tuple(summary.columns) == scores.SUMMARY_COLUMNS
    assert list(summary["method"].unique()) == ["pd", "torque", "mlp", "mlp[none]"]  # baselines first
    assert (summary["n_seeds"] == 3).all() and (summary["n_episodes"] == 48).all()
    best = summary[summary["method"] == summary["best_baseline_method"]]
    assert list(best["method"]) == ["torque", "torque"]
    assert (best["normalized_score"] == 100.0).all()
    assert (summary["return_ci_low"] < summary["mean_return"]).all()
    assert (summary["mean_return"] < summary["return_ci_high"]).all()
    assert (summary["score_ci_low"] < summary["normalized_score"]).all()
    assert (summary["normalized_score"] < summary["score_ci_high"]).all()
    # the score's mean and CI are those of the pooled per-episode normalized scores
    for row in summary.itertuples():
        mine = episodes[(episodes["env"] == row.env) & (episodes["method"] == row.method)]
        per_episode = scores.compute_normalized(mine["return"], row.random_return, row.best_baseline_return)
        expected = scores.compute_pooled_ci(per_episode, mine["episode"])
        np.testing.assert_allclose(
            (row.normalized_score, row.score_ci_low, row.score_ci_high), expected, rtol=1e-12
        )


def test_the_ci_over_seeds_is_students_t_over_each_seeds_mean_and_tabled_with_several_seeds(episodes):
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 40.0})
    )
    row = summary[(summary["env"] == "ant") & (summary["method"] == "pd")].iloc[0]
    per_seed = episodes[(episodes["env"] == "ant") & (episodes["method"] == "pd")].groupby("seed")["return"]
    means = per_seed.mean().to_numpy()
    half = scipy.stats.t.ppf(0.975, 2) * means.std(ddof=1) / math.sqrt(3)
    assert row["return_seed_ci_low"] == pytest.approx(means.mean() - half)
    assert row["return_seed_ci_high"] == pytest.approx(means.mean() + half)
    score = lambda j: 100 * (j - 0.0) / (row["best_baseline_return"] - 0.0)
    assert row["score_seed_ci_low"] == pytest.approx(score(means.mean() - half))
    assert row["score_seed_ci_high"] - row["score_seed_ci_low"] > row["score_ci_high"] - row["score_ci_low"]
    table = scores.format_table(summary)
    half_score = (row["score_seed_ci_high"] - row["score_seed_ci_low"]) / 2
    assert f"| ant | {row['normalized_score']:.1f} ± {half_score:.1f} (3) |" in table

    one_seed = scores.compute_method_returns(episodes[episodes["seed"] == 0])
    assert one_seed[["return_seed_ci_low", "return_seed_ci_high"]].isna().all().all()  # unknown spread
    lone = scores.compute_summary(one_seed, scores.compute_references(one_seed, {"ant": 0.0, "hopper": 40.0}))
    assert "Over training seeds" not in scores.format_table(lone)
    # where the scale came from: a reference= summary and the episodes, seed and checkpoint of its eval
    fixed = Path("refs/summary.csv")
    latest = scores.format_table(summary, reference=fixed, reference_origin={"episodes": 16, "seed": 2})
    assert (
        f"fixed by reference={fixed} (written by an evaluation of 16 episodes per checkpoint, seed=2), not"
        in latest
    )
    at_4 = scores.format_table(
        summary, reference=fixed, reference_origin={"episodes": 16, "seed": 2, "checkpoint": 4}
    )
    assert "episodes per checkpoint, seed=2, checkpoint 4 of each run), not computed" in at_4


def test_the_seed_table_is_centred_on_the_seeds_means_and_counts_seeds_with_a_finite_episode():
    episodes = make_episodes(
        {
            ("ant", "pd", 0): [10.0, 12.0],
            ("ant", "pd", 1): [19.0] * 6,  # more episodes: pulls the pooled mean
            ("ant", "pd", 2): [14.0, 16.0],
            ("ant", "pd", 3): [np.nan, np.nan],  # diverged: no finite episode, not in the CI over seeds
        }
    )
    method_returns = scores.compute_method_returns(episodes)
    returns = method_returns.iloc[0]
    assert (returns["n_seeds"], returns["n_seeds_scored"]) == (4, 3)
    assert returns["mean_return"] == pytest.approx(16.6)  # pooled over the 10 finite episodes
    assert (returns["return_seed_ci_low"] + returns["return_seed_ci_high"]) / 2 == pytest.approx(15.0)
    summary = scores.compute_summary(method_returns, scores.compute_references(method_returns, {"ant": 0.0}))
    row = summary.iloc[0]
    half = (row["score_seed_ci_high"] - row["score_seed_ci_low"]) / 2
    assert f"| ant | {100 * 15.0 / 16.6:.1f} ± {half:.1f} (3) |" in scores.format_table(summary)


def test_baselines_below_random_swap_the_score_ci_ends():
    episodes = make_episodes({("ant", "pd", 0): [-5.0, -3.0, -4.0], ("ant", "mlp", 0): [-1.0, 0.0, -2.0]})
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(method_returns, scores.compute_references(method_returns, {"ant": 0.0}))
    pd_row = summary.set_index("method").loc["pd"]
    assert pd_row["normalized_score"] == 100.0
    assert pd_row["score_ci_low"] < 100.0 < pd_row["score_ci_high"]


def test_a_table_whose_baselines_are_below_random_bolds_the_best_return_and_says_why():
    """J_best < J_random (small budgets): R reverses the returns' order, so the highest score is the worst
    method. Bold follows the return, and a note names the env; J_best missing elsewhere reads n/a."""
    episodes = make_episodes(
        {("ant", "pd", 0): [-5.0, -3.0], ("ant", "mlp", 0): [-1.0, 0.0], ("hopper", "mlp", 0): [1.0, 2.0]}
    )
    method_returns = scores.compute_method_returns(episodes)
    references = scores.compute_references(method_returns, {"ant": -2.0, "hopper": 0.0})
    assert scores.reversed_references(references)["env"].tolist() == ["ant"]  # hopper: no J_best (NaN)
    lines = scores.format_table(scores.compute_summary(method_returns, references)).splitlines()
    ant = next(line for line in lines if line.startswith("| ant |")).split(" | ")
    assert ant[1].startswith("100.0 ± ") and not ant[1].startswith("**")  # pd: -4 against random's -2
    # mlp's -0.5 is the best return: 100 (-0.5 + 2) / (-4 + 2); ± 100 * t(1) 12.71 * 0.5 / 2
    assert ant[2] == "**-75.0 ± 317.7** |"
    notes = [line for line in lines if line.startswith("J_best < J_random on ant:")]
    assert len(notes) == 1 and "bold marks the highest return" in notes[0]
    assert "| hopper | 0.000 | n/a | — |" in lines

    level = scores.compute_references(method_returns, {"ant": -4.0, "hopper": 0.0})  # J_random = pd's -4
    lines = scores.format_table(scores.compute_summary(method_returns, level)).splitlines()
    assert "| ant | n/a | n/a |" in lines and not any("**" in line for line in lines)
    assert "J_best = J_random on ant: R is undefined there (its scores are n/a); compare" in "\n".join(lines)
    assert not any(line.startswith("J_best < J_random") for line in lines)


def test_a_best_baseline_not_told_apart_from_random_is_noted_under_the_table():
    """J_best - J_random inside J_best's own CI: R's unit is unknown, every score's CI wider than the gap."""
    episodes = make_episodes(
        {
            ("ant", "pd", 0): [1.0, 9.0, 1.0, 9.0],  # mean 5, CI half-width t(3) * 4.62 / 2 = 7.35 > 5 - 0
            ("ant", "mlp", 0): [4.0, 6.0, 4.0, 6.0],
            ("hopper", "pd", 0): [9.0, 11.0, 9.0, 11.0],  # 10 ± 1.84: told apart from hopper's 0
        }
    )
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 0.0})
    )
    weak = scores.uncertain_references(summary)
    assert weak["env"].tolist() == ["ant"]
    half = scipy.stats.t.ppf(0.975, 3) * np.std([1.0, 9.0, 1.0, 9.0], ddof=1) / 2
    np.testing.assert_allclose(weak[["gap", "half_width"]].iloc[0], [5.0, half])
    table = scores.format_table(summary)
    assert "J_best − J_random is inside J_best's own 95% CI on ant (5 against ± 7.35): the best" in table
    assert "hopper (" not in table
    # J_best from a reference whose pd is not this evaluation's pd: this pd's spread says nothing of it
    fixed = pd.DataFrame({"env": ["ant"], "random_return": [0.0], "best_baseline_return": [5.5]})
    fixed["best_baseline_method"] = "pd"
    other = scores.compute_summary(method_returns, scores.compute_references(method_returns, {}, fixed))
    assert scores.uncertain_references(other).empty
    # three seeds whose episodes agree (a narrow pooled CI) but whose means differ: the seeds' CI counts
    seeds = make_episodes(
        {
            ("ant", "pd", 0): [2.0, 2.0, 2.0, 2.0],
            ("ant", "pd", 1): [6.0, 6.0, 6.0, 6.0],
            ("ant", "pd", 2): [10.0, 10.0, 10.0, 10.0],
        }
    )
    seed_returns = scores.compute_method_returns(seeds)
    spread = scores.compute_summary(seed_returns, scores.compute_references(seed_returns, {"ant": 0.0}))
    pooled = scipy.stats.t.ppf(0.975, 11) * np.std([2.0] * 4 + [6.0] * 4 + [10.0] * 4, ddof=1) / np.sqrt(12)
    assert pooled < 6.0  # the pooled CI alone tells J_best = 6 apart from J_random = 0
    weak = scores.uncertain_references(spread)
    t_half = scipy.stats.t.ppf(0.975, 2) * 4.0 / np.sqrt(3)  # the seeds' means 2, 6, 10: std 4
    np.testing.assert_allclose(weak[["gap", "half_width"]].iloc[0], [6.0, t_half])


def test_fixed_reference_replaces_random_and_best(episodes, tmp_path):
    method_returns = scores.compute_method_returns(episodes)
    first = scores.compute_summary(method_returns, scores.compute_references(method_returns, {"ant": 1.0}))
    path = tmp_path / "summary.csv"
    first.to_csv(path, index=False)
    fixed = scores.read_reference(path)  # an earlier summary.csv is a valid reference
    assert list(fixed["env"]) == ["ant", "hopper"]
    assert fixed["random_return"].isna().tolist() == [False, True]  # hopper had no J_random there
    only_ant = episodes[(episodes["env"] == "ant") & (episodes["method"] != "torque")]
    returns_ant = scores.compute_method_returns(only_ant)
    again = scores.compute_summary(returns_ant, scores.compute_references(returns_ant, {}, fixed))
    # without torque here, J_best is still torque's from the reference: the same scores as before
    expected = first[(first["env"] == "ant") & (first["method"] != "torque")].reset_index(drop=True)
    pd.testing.assert_frame_equal(again, expected)


def test_fixed_reference_without_an_env_gives_nan(episodes):
    fixed = pd.DataFrame(
        {
            "env": ["ant"],
            "random_return": [0.0],
            "best_baseline_return": [30.0],
            "best_baseline_method": ["x"],
        }
    )
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(method_returns, scores.compute_references(method_returns, {}, fixed))
    assert summary.loc[summary["env"] == "hopper", "normalized_score"].isna().all()
    assert summary.loc[summary["env"] == "ant", "normalized_score"].notna().all()


@pytest.mark.parametrize(
    "content, message",
    [
        ("env,random_return\nant,1\n", "missing column(s) best_baseline_return"),
        ("env,random_return,best_baseline_return\nant,1,abc\n", "best_baseline_return has a non-numeric"),
        ("env,random_return,best_baseline_return\nant,1,2\nant,1,3\n", "ant have more than one reference"),
        ("env,random_return,best_baseline_return\nant,inf,-100\n", "random_return is not finite for ant"),
        ("env,random_return,best_baseline_return\nant,1,-inf\n", "best_baseline_return is not finite for"),
    ],
)
def test_bad_reference_csv_is_a_clear_error(tmp_path, content, message):
    path = tmp_path / "ref.csv"
    path.write_text(content)
    with pytest.raises(ValueError) as err:
        scores.read_reference(path)
    assert message in str(err.value)


def test_a_reference_row_with_an_empty_value_is_kept_as_nan_unless_the_env_has_a_full_row(tmp_path):
    """A summary.csv row of an env without a baseline: the env is there, with no J_best (eval says which is
    missing, not that the env has no row); a full row of the same env wins over it."""
    path = tmp_path / "ref.csv"
    path.write_text("env,random_return,best_baseline_return\nant,-300,\nhopper,1,\nhopper,1,5\n")
    fixed = scores.read_reference(path).set_index("env")
    assert sorted(fixed.index) == ["ant", "hopper"]
    assert fixed.loc["ant", "random_return"] == -300 and math.isnan(fixed.loc["ant", "best_baseline_return"])
    assert fixed.loc["hopper", "best_baseline_return"] == 5


def test_reference_without_a_method_column_names_itself(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("env,random_return,best_baseline_return\nant,-1.5,20\n")
    fixed = scores.read_reference(path)
    assert fixed.iloc[0].to_dict() == {
        "env": "ant",
        "random_return": -1.5,
        "best_baseline_return": 20.0,
        "best_baseline_method": scores.REFERENCE_METHOD,
    }


def test_random_cache_round_trips_and_matches_on_every_key(tmp_path):
    path = tmp_path / "random_reference.csv"
    cache = scores.read_random_cache(path)  # missing: empty
    assert cache.empty and tuple(cache.columns) == scores.RANDOM_CACHE_COLUMNS
    options = '{"dampratio": 1.0, "episode_sim_steps": 1000, "kp": 1.0}'
    here = "0123456789abcdef"  # episode_cache.environment_fingerprint(): code, packages, devices, settings
    cache = scores.add_random(cache, "reacher1d", options, 0, 8, here, -319.99773025512695)
    cache = scores.add_random(cache, "reacher1d", options, 1, 8, here, -300.0)
    cache = scores.add_random(cache, "reacher1d", options, 0, 8, here, -319.99773025512695)  # replaces
    cache.to_csv(path, index=False)
    cache = scores.read_random_cache(path)
    assert len(cache) == 2
    assert scores.lookup_random(cache, "reacher1d", options, 0, 8, here) == -319.99773025512695  # exact
    assert scores.lookup_random(cache, "reacher1d", options, 1, 8, here) == -300.0
    assert scores.lookup_random(cache, "reacher1d", options, 0, 16, here) is None
    assert scores.lookup_random(cache, "reacher1d", options.replace("1000", "500"), 0, 8, here) is None
    assert scores.lookup_random(cache, "ant", options, 0, 8, here) is None
    # computed under other code, packages, devices or XLA flags: not reused
    assert scores.lookup_random(cache, "reacher1d", options, 0, 8, "fedcba9876543210") is None
    elsewhere = scores.add_random(cache, "reacher1d", options, 0, 8, "fedcba9876543210", -318.5)
    assert len(elsewhere) == 3 and scores.lookup_random(elsewhere, "reacher1d", options, 0, 8, here) < -319
    path.write_text("something,else\n1,2\n")
    assert scores.read_random_cache(path).empty  # a foreign file is ignored, then rewritten
    stale = cache.assign(reference="torques-v1")  # an older reference's values are not reused
    stale.to_csv(path, index=False)
    assert scores.read_random_cache(path).empty


def test_table_has_envs_as_rows_methods_as_columns_and_the_best_in_bold(episodes):
    method_returns = scores.compute_method_returns(episodes[episodes["method"] != "mlp[none]"])
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 40.0})
    )
    summary = summary[~((summary["env"] == "hopper") & (summary["method"] == "pd"))]
    lines = scores.format_table(summary, "T").splitlines()
    assert lines[0] == "# T"
    assert lines[2] == "| Environment | pd | torque | mlp |"
    ant = next(line for line in lines if line.startswith("| ant |")).split(" | ")
    mlp = summary[(summary["env"] == "ant") & (summary["method"] == "mlp")].iloc[0]
    half = (mlp["score_ci_high"] - mlp["score_ci_low"]) / 2
    assert ant[3] == f"**{mlp['normalized_score']:.1f} ± {half:.1f}** |"
    assert ant[2].startswith("100.0 ± ")
    hopper = next(line for line in lines if line.startswith("| hopper |")).split(" | ")
    assert hopper[1] == "—"  # no pd run on hopper
    assert not any("violations" in line for line in lines)  # no safety task: no violations table


def test_rows_and_columns_read_in_order_with_numbers_compared_as_numbers():
    """`=500` before `=1000`, as a reader expects (a string sort puts 1000 first): summary.csv, table.md."""
    envs = ["reacher1d{episode_sim_steps=1000}", "reacher1d", "reacher1d{episode_sim_steps=500}", "ant"]
    assert scores.env_order(envs) == [envs[3], envs[1], envs[2], envs[0]]
    signs = ["a{x=1}", "a{x=-1}", "a{x=1.0}", "a{x=-2}", "a{x=1E3}"]  # equal numbers: by text, whatever order
    assert (
        scores.env_order(signs)
        == scores.env_order(signs[::-1])
        == [
            "a{x=-2}",
            "a{x=-1}",
            "a{x=1.0}",
            "a{x=1}",
            "a{x=1E3}",
        ]
    )
    methods = ["mlp{pgpe.pop_size=512}", "torque", "mlp{pgpe.pop_size=64}", "pd{kp=10}", "pd{kp=2.5}"]
    assert scores.method_order(methods) == [methods[4], methods[3], methods[1], methods[2], methods[0]]
    runs = {
        (env, method, 0): [float(i), float(i) + 1.0] for i, env in enumerate(envs) for method in ("pd", "mlp")
    }
    episodes = make_episodes(runs)
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, dict.fromkeys(envs, -10.0))
    )
    assert summary["env"].tolist() == [e for e in scores.env_order(envs) for _ in range(2)]
    assert summary["method"].tolist() == ["pd", "mlp"] * len(envs)
    table = scores.format_table(summary, aggregate=scores.aggregate_scores(summary, episodes))
    rows = [line.split(" | ")[0][2:] for line in table.splitlines() if line.startswith("| ")]
    order = scores.env_order(envs)
    aggregates = ["*mean over envs*", "*IQM over runs*", "*P(better seed than the best baseline)*"]
    assert rows == ["Environment", *order, *aggregates, "Environment", *order]  # scores, then references


def test_safety_violations_are_averaged_per_method_and_tabled_for_safety_tasks_only():
    episodes = make_episodes(
        {("safety_reacher", m, 0): [1.0, 2.0] for m in ("pd", "mlp")} | {("ant", "pd", 0): [3.0]}
    )
    episodes.loc[(episodes["env"] == "safety_reacher") & (episodes["method"] == "mlp"), "violations"] = [
        1.0,
        4.0,
    ]
    method_returns = scores.compute_method_returns(episodes)
    violations = method_returns.set_index(["env", "method"])["mean_violations"]
    assert violations.to_dict() == {
        ("ant", "pd"): 0.0,
        ("safety_reacher", "mlp"): 2.5,
        ("safety_reacher", "pd"): 0.0,
    }
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "safety_reacher": 0.0})
    )
    lines = scores.format_table(summary).splitlines()
    at = lines.index("Mean safety violations per episode:")
    assert lines[at + 2 : at + 5] == [
        "| Environment | pd | mlp |",
        "|---|---:|---:|",
        "| safety_reacher | 0.00 | 2.50 |",
    ]
    assert len(lines) == at + 5  # ant has none: not in it
    # an episode whose return went non-finite is out of the violation rate as it is out of the mean return
    mlp = (episodes["env"] == "safety_reacher") & (episodes["method"] == "mlp")
    episodes.loc[mlp & (episodes["episode"] == 1), "return"] = np.nan
    rates = scores.compute_method_returns(episodes).set_index(["env", "method"])["mean_violations"]
    assert rates[("safety_reacher", "mlp")] == 1.0


def test_unfinished_runs_are_counted_and_marked_in_the_table(episodes):
    episodes = episodes[episodes["method"] != "mlp[none]"].copy()
    cut = (episodes["env"] == "ant") & (episodes["method"] == "mlp") & (episodes["seed"] == 1)
    episodes.loc[cut, "checkpoint_step"] = 5  # of 8: a run stopped before its budget's end
    method_returns = scores.compute_method_returns(episodes)
    unfinished = method_returns.set_index(["env", "method"])["n_unfinished"]
    assert unfinished[("ant", "mlp")] == 1 and unfinished.drop(("ant", "mlp")).eq(0).all()
    assert method_returns.set_index(["env", "method"]).loc[("ant", "mlp"), "n_seeds"] == 3  # still scored
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 40.0})
    )
    lines = scores.format_table(summary).splitlines()
    ant = next(line for line in lines if line.startswith("| ant |")).split(" | ")
    assert ant[3].endswith(f"**{scores.UNFINISHED_MARK} |") and scores.UNFINISHED_MARK not in ant[2]
    hopper = next(line for line in lines if line.startswith("| hopper |"))
    assert scores.UNFINISHED_MARK not in hopper
    notes = [line for line in lines if line.startswith(scores.UNFINISHED_MARK.strip())]
    assert len(notes) == 1 and notes[0].endswith("(unfinished): ant/mlp 1 run.")


def test_evocontrol_trained_for_other_steps_than_j_bests_baseline_is_found(episodes):
    """J_best is torque's on both envs. A baseline of another budget (pd) is no mismatch; EvoControl methods
    with any run of another budget are, each listing its budgets."""
    episodes = episodes.copy()
    on = lambda env, method: (episodes["env"] == env) & (episodes["method"] == method)
    episodes.loc[on("ant", "mlp") & (episodes["seed"] == 2), "budget_hl_steps"] = 300_000
    episodes.loc[on("hopper", "mlp[none]") | on("hopper", "pd"), "budget_hl_steps"] = 300_000
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 40.0})
    )
    found = scores.mismatched_budgets(episodes, summary)
    assert found.to_dict("records") == [
        {"env": "ant", "method": "mlp", "hl_steps": "300000/1000000", "baseline": "torque",
         "baseline_hl_steps": "1000000"},
        {"env": "hopper", "method": "mlp[none]", "hl_steps": "300000", "baseline": "torque",
         "baseline_hl_steps": "1000000"},
    ]  # fmt: skip
    episodes["budget_hl_steps"] = 300_000
    assert scores.mismatched_budgets(episodes, summary).empty
    summary["best_baseline_method"] = scores.REFERENCE_METHOD  # J_best of a reference CSV: no budget seen
    episodes.loc[on("ant", "mlp"), "budget_hl_steps"] = 1_000_000
    assert scores.mismatched_budgets(episodes, summary).empty


def test_the_table_notes_the_methods_with_non_finite_episodes(episodes):
    """A policy that blows the simulation up on some starts is scored on the others: table.md says so, with
    the count out of seeds × episodes, and says nothing where every episode is finite."""
    episodes = episodes[episodes["method"] != "mlp[none]"].copy()
    blown = (episodes["env"] == "hopper") & (episodes["method"] == "torque") & (episodes["episode"] < 2)
    episodes.loc[blown & (episodes["seed"] == 0), "return"] = np.nan
    episodes.loc[blown & (episodes["seed"] == 2), "return"] = np.inf
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 40.0})
    )
    table = scores.format_table(summary, episodes_per_run=16)
    notes = [line for line in table.splitlines() if "non-finite" in line]
    assert len(notes) == 1 and "and CIs: hopper/torque 4 of 48 episodes. A policy" in notes[0], notes
    assert "non-finite" not in scores.format_table(summary[summary["env"] == "ant"], episodes_per_run=16)


def test_learning_curves_pool_runs_on_the_union_of_their_steps_without_extrapolating():
    def metrics(steps, returns):
        rows = [("ppo", s, r) for s, r in zip(steps, returns, strict=True)] + [("pgpe", 99, -1e9)]
        return pd.DataFrame(rows, columns=["phase", "sim_steps", "train/return"])

    runs = [
        ("ant", "pd", metrics([10, 20, 30, 40], [1.0, math.nan, 3.0, 4.0])),  # no episode ended at 20
        ("ant", "pd", metrics([10, 25, 30], [3.0, 4.0, 5.0])),
        ("ant", "mlp", metrics([10, 20], [0.0, 1.0])),
    ]
    curves = scores.compute_learning_curves(runs)
    assert tuple(curves.columns) == scores.CURVE_COLUMNS
    pd_curve = curves[curves["method"] == "pd"].set_index("sim_steps")
    assert list(pd_curve.index) == [10, 25, 30, 40]  # every step a run logged a return at; not 20
    assert list(pd_curve["n_runs"]) == [2, 2, 2, 1]  # the second run ends at 30: not extrapolated to 40
    np.testing.assert_allclose(pd_curve["mean_return"], [2.0, (2.5 + 4.0) / 2, 4.0, 4.0])
    low, high = pd_curve.loc[10, ["return_ci_low", "return_ci_high"]]
    assert low == pytest.approx(2.0 - 12.706204736 * math.sqrt(2.0) / math.sqrt(2))  # t(0.975, 1 dof)
    assert high == pytest.approx(4 - low)
    assert math.isnan(pd_curve.loc[40, "return_ci_low"])  # one run: no spread
    assert curves[curves["method"] == "mlp"]["mean_return"].tolist() == [0.0, 1.0]


def test_learning_curves_carry_the_simulator_steps_of_ppo_alone():
    """ppo_sim_steps: a row's simulator steps since the row before, summed over PPO's rows, on the curve's
    grid: EvoControl's PGPE phases (rows between its PPO updates) are left out, so it and a baseline of one
    budget end at one point."""
    columns = ["phase", "sim_steps", "train/return"]
    mlp = pd.DataFrame(
        [
            ("ppo", 10, 1.0),
            ("pgpe", 60, -5.0),
            ("pgpe", 110, -4.0),
            ("ppo", 120, 2.0),
            ("ppo", 130, math.nan),
        ],
        columns=columns,
    )
    pd_run = pd.DataFrame([("ppo", 10, 0.0), ("ppo", 20, 1.0), ("ppo", 30, 2.0)], columns=columns)
    other = pd.DataFrame([("ppo", 15, 0.5)], columns=columns)
    curves = scores.compute_learning_curves(
        [("ant", "mlp", mlp), ("ant", "pd", pd_run), ("ant", "pd", other)]
    )
    got = {m: c.set_index("sim_steps")["ppo_sim_steps"].to_dict() for m, c in curves.groupby("method")}
    assert got["mlp"] == {10: 10.0, 120: 20.0}  # no return at 130: no point there
    assert got["pd"] == {10: 10.0, 15: 15.0, 20: 20.0, 30: 30.0}
    # rows out of order, or one without a step count (a torn line), do not shift the later points
    shuffled = pd.concat(
        [mlp.iloc[[0, 3, 1]], pd.DataFrame([("ppo", math.nan, 0.0)], columns=columns), mlp.iloc[[2]]]
    )
    again = scores.compute_learning_curves([("ant", "mlp", shuffled)]).set_index("sim_steps")["ppo_sim_steps"]
    assert again.to_dict() == {10: 10.0, 120: 20.0}


def test_learning_curves_sort_a_runs_steps_and_average_a_step_logged_twice():
    rows = [("ppo", 30, 3.0), ("ppo", 10, 1.0), ("ppo", 20, 2.0), ("ppo", 20, 4.0)]
    metrics = pd.DataFrame(rows, columns=["phase", "sim_steps", "train/return"])
    curve = scores.compute_learning_curves([("ant", "pd", metrics)]).set_index("sim_steps")
    assert list(curve.index) == [10, 20, 30] and curve["mean_return"].tolist() == [1.0, 3.0, 3.0]


def test_scores_png_draws_n_a_and_missing_methods_without_warnings(tmp_path):
    """An env without J_best (every score NaN) and a method not run on an env: no bar, no NaN warning; the
    long variant label goes into a legend beside the axes, which widens the image instead of hiding bars."""
    from PIL import Image

    from evoctl import plots

    episodes = make_episodes(
        {
            ("ant", "pd", 0): [1.0, 2.0],
            ("ant", "mlp{pgpe.generations=2,ppo.learning_rate=0.0003}", 0): [3.0, 4.0],
            ("hopper", "mlp{pgpe.generations=2,ppo.learning_rate=0.0003}", 0): [1.0, 2.0],
        }
    )
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {"ant": 0.0, "hopper": 0.0})
    )
    assert summary.set_index(["env", "method"])["normalized_score"].isna().sum() == 1  # hopper: no J_best
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plots.plot_scores(summary, tmp_path / "scores.png")
    width, height = Image.open(tmp_path / "scores.png").size
    assert width > 6.0 * 120 > height  # the 6-inch figure at 120 dpi (cropped tight), and the legend beside


def test_the_aggregate_over_envs_is_the_mean_median_and_iqm_of_complete_methods():
    """aggregate.csv and table.md's last rows: a method's scores over the envs; n/a where it misses an env."""
    runs = {}
    # pd scores 100 on all five envs (the best baseline); mlp 150, 50, 120, 110, 900 (one outlier);
    # torque is not run on walker2d
    envs = ("ant", "halfcheetah", "hopper", "reacher", "walker2d")
    for env, mlp in zip(envs, (150, 50, 120, 110, 900), strict=True):
        runs[(env, "pd", 0)] = [10.0, 10.0]
        runs[(env, "mlp", 0)] = [mlp / 10, mlp / 10]
        if env != "walker2d":
            runs[(env, "torque", 0)] = [5.0, 5.0]
    episodes = make_episodes(runs)
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, dict.fromkeys(envs, 0.0))
    )
    aggregate = scores.aggregate_scores(summary, episodes).set_index("method")
    assert tuple(aggregate.reset_index().columns) == scores.AGGREGATE_COLUMNS
    assert aggregate.loc["mlp", "mean_score"] == pytest.approx(266.0)
    assert aggregate.loc["mlp", "median_score"] == pytest.approx(120.0)
    assert aggregate.loc["mlp", "iqm_score"] == pytest.approx((110 + 120 + 150) / 3)  # 1 cut from each end
    assert aggregate.loc["pd", "iqm_score"] == pytest.approx(100.0)
    assert (aggregate.loc["torque", ["n_envs_scored", "n_envs"]] == [4, 5]).all()
    assert np.isnan(aggregate.loc["torque", ["mean_score", "median_score", "iqm_score"]].astype(float)).all()
    assert aggregate["mean_score_ci_low"].isna().all()  # one seed per env: no bootstrap over seeds
    lines = scores.format_table(summary, aggregate=aggregate.reset_index()).splitlines()
    assert "| *mean over envs* | 100.0 | n/a (4 of 5) | 266.0 |" in lines
    assert "| *IQM over runs* | 100.0 | n/a (4 of 5) | 126.7 |" in lines
    # mlp's seed beats pd's on 4 of the 5 envs; pd against itself is a tie; torque misses an env
    assert aggregate.loc["mlp", "prob_improvement"] == pytest.approx(0.8)
    assert aggregate.loc["pd", "prob_improvement"] == 0.5
    assert np.isnan(aggregate.loc["torque", "prob_improvement"])
    assert aggregate["prob_improvement_ci_low"].isna().all()  # one seed per env
    assert "| *P(better seed than the best baseline)* | 0.50 | n/a | 0.80 |" in lines
    assert "*mean over envs*" not in scores.format_table(summary)  # (no aggregate given)
    one_env = summary[summary["env"] == "ant"]
    assert "*mean over envs*" not in scores.format_table(one_env, aggregate=aggregate.reset_index())
    # random torques beat every baseline on walker2d (R reversed there): no method's aggregate counts it
    flipped = scores.compute_summary(
        method_returns,
        scores.compute_references(method_returns, {**dict.fromkeys(envs, 0.0), "walker2d": 50.0}),
    )
    aggregate = scores.aggregate_scores(flipped, episodes).set_index("method")
    assert (aggregate["n_envs_scored"] == 4).all() and aggregate["mean_score"].isna().all()
    assert aggregate.loc["mlp", "prob_improvement"] == pytest.approx(0.8)  # of returns: R's sign aside
    # an env where only EvoControl ran (its J_best from a reference= CSV) has no baseline to compare seeds
    # with: no probability of improvement over the envs; nor where a method has no finite episode on one
    alone = {**runs, ("swimmer", "mlp", 0): [3.0, 4.0], ("walker2d", "torque", 0): [5.0, 5.0]}
    alone[("ant", "torque", 0)] = [math.nan, math.nan]
    more = make_episodes(alone)
    returns = scores.compute_method_returns(more)
    refs = scores.compute_references(returns, dict.fromkeys([*envs, "swimmer"], 0.0))
    aggregate = scores.aggregate_scores(scores.compute_summary(returns, refs), more).set_index("method")
    assert aggregate["prob_improvement"].isna().all()
    without = make_episodes({k: v for k, v in alone.items() if k[0] != "swimmer"})
    returns = scores.compute_method_returns(without)
    refs = scores.compute_references(returns, dict.fromkeys(envs, 0.0))
    aggregate = scores.aggregate_scores(scores.compute_summary(returns, refs), without).set_index("method")
    assert aggregate.loc["mlp", "prob_improvement"] == pytest.approx(0.8)
    assert np.isnan(aggregate.loc["torque", "prob_improvement"])  # no finite episode on ant


def test_the_iqm_is_over_runs_and_the_aggregates_cis_resample_seeds_within_each_env():
    """rliable's IQM: the trimmed mean of every (env, seed) run's score, not of the envs' means; the CIs: the
    seeds resampled within each env, from a fixed seed (the same numbers each call)."""
    runs = {}
    envs = ("ant", "hopper")
    mlp = {"ant": [100.0, 140.0, 300.0, 120.0], "hopper": [60.0, 80.0, 90.0, 2000.0]}  # one outlying seed
    for env in envs:
        for seed in range(4):
            runs[(env, "pd", seed)] = [10.0, 10.0]
            runs[(env, "mlp", seed)] = [mlp[env][seed] / 10] * 2
    episodes = make_episodes(runs)
    method_returns = scores.compute_method_returns(episodes)
    summary = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, dict.fromkeys(envs, 0.0))
    )
    aggregate = scores.aggregate_scores(summary, episodes).set_index("method")
    row = aggregate.loc["mlp"]
    every = np.array(mlp["ant"] + mlp["hopper"])
    assert row["n_runs"] == 8 and row["iqm_score"] == pytest.approx(scipy.stats.trim_mean(every, 0.25))
    assert row["iqm_score"] == pytest.approx(np.mean([100.0, 120.0, 140.0, 90.0]))  # 2 cut from each end
    assert row["mean_score"] == pytest.approx((165.0 + 557.5) / 2)  # the envs' scores
    assert row["median_score"] == pytest.approx((165.0 + 557.5) / 2)
    for name in ("mean", "median", "iqm"):
        assert row[f"{name}_score_ci_low"] < row[f"{name}_score"] < row[f"{name}_score_ci_high"], name
    assert (
        row["iqm_score_ci_high"] - row["iqm_score_ci_low"]
        < row["mean_score_ci_high"] - row["mean_score_ci_low"]
    )
    # the extremes the resampling can reach: every seed its env's lowest, or its highest
    assert (
        row["mean_score_ci_low"] >= (100.0 + 60.0) / 2 and row["mean_score_ci_high"] <= (300.0 + 2000.0) / 2
    )
    assert aggregate.loc["pd", ["mean_score_ci_low", "iqm_score_ci_high"]].tolist() == [100.0, 100.0]
    # P(mlp's seed beats pd's): 3.5/4 on ant (its seed of score 100 ties pd's), 1/4 on hopper; resampled,
    # each env's share stays between its extremes: ant's 0.5 (every seed the tie) to 1, hopper's 0 to 1
    assert row["prob_improvement"] == pytest.approx((0.875 + 0.25) / 2)
    low, high = row["prob_improvement_ci_low"], row["prob_improvement_ci_high"]
    assert (0.5 + 0) / 2 <= low < row["prob_improvement"] < high <= 1.0
    assert aggregate.loc["pd", ["prob_improvement_ci_low", "prob_improvement_ci_high"]].tolist() == [0.5, 0.5]
    again = scores.aggregate_scores(summary, episodes)
    pd.testing.assert_frame_equal(again, aggregate.reset_index())
    # a method more in the evaluation leaves mlp's draws, and so its CIs, as they were
    more = pd.concat(
        [episodes, make_episodes({(e, "torque", s): [5.0, 6.0 + s] for e in envs for s in range(3)})]
    )
    returns = scores.compute_method_returns(more)
    wider = scores.compute_summary(returns, scores.compute_references(returns, dict.fromkeys(envs, 0.0)))
    pd.testing.assert_series_equal(
        scores.aggregate_scores(wider, more).set_index("method").loc["mlp"], row, check_names=False
    )
    table = scores.format_table(summary, aggregate=again).splitlines()
    line = next(row for row in table if "IQM over" in row)
    assert line.startswith("| *IQM over runs* | 100.0 [100.0, 100.0] | 112.5 [")


def test_differences_pair_by_episode_and_compare_seeds_by_welch(episodes):
    """differences.csv: each method against its env's best baseline (torque: the highest baseline mean),
    the paired CI from the per-episode differences of the seed-averaged returns over the episodes both have,
    the one over seeds Welch's around the difference of the seeds' means, both mapped into R by
    100 / (J_best - J_random)."""
    episodes = episodes.copy()
    nan_at = ((episodes["method"] == "mlp") & (episodes["episode"] == 3) & (episodes["seed"] == 1)) | (
        (episodes["env"] == "ant") & (episodes["method"] == "torque") & (episodes["episode"] == 5)  # unpaired
    )
    episodes.loc[nan_at, "return"] = np.nan
    method_returns = scores.compute_method_returns(episodes)
    random = {"ant": -5.0, "hopper": 40.0}
    summary = scores.compute_summary(method_returns, scores.compute_references(method_returns, random))
    differences = scores.compute_differences(episodes, summary)
    assert tuple(differences.columns) == scores.DIFFERENCE_COLUMNS
    assert set(differences["baseline"]) == {"torque"}
    in_ant = list(differences["method"][differences["env"] == "ant"])
    assert in_ant == ["pd", "mlp", "mlp[none]"]  # table order
    row = differences.set_index(["env", "method"]).loc[("ant", "mlp")]
    ant = episodes[episodes["env"] == "ant"]
    grid = {
        m: ant[ant["method"] == m].pivot(index="seed", columns="episode", values="return")
        for m in ("mlp", "torque")
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # torque's all-NaN episode 5
        d = np.nanmean(grid["mlp"].to_numpy(), axis=0) - np.nanmean(grid["torque"].to_numpy(), axis=0)
    d = d[np.isfinite(d)]
    half = scipy.stats.t.ppf(0.975, 14) * d.std(ddof=1) / np.sqrt(15)
    assert row["n_episodes_paired"] == 15 == len(d) and row["return_diff"] == pytest.approx(d.mean())
    assert (row["return_diff_ci_low"], row["return_diff_ci_high"]) == pytest.approx(
        (d.mean() - half, d.mean() + half)
    )
    a, b = (np.nanmean(grid[m].to_numpy(), axis=1) for m in ("mlp", "torque"))  # the seeds' means
    va, vb = a.var(ddof=1) / 3, b.var(ddof=1) / 3
    df = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)  # Welch-Satterthwaite
    welch = scipy.stats.t.ppf(0.975, df) * np.sqrt(va + vb)
    diff = a.mean() - b.mean()
    assert row["return_seed_diff"] == pytest.approx(diff) and diff != pytest.approx(d.mean())
    assert (row["return_diff_seed_ci_low"], row["return_diff_seed_ci_high"]) == pytest.approx(
        (diff - welch, diff + welch)
    )
    assert row["seed_p_value"] == pytest.approx(2 * scipy.stats.t.sf(abs(diff) / np.sqrt(va + vb), df))
    u = scipy.stats.mannwhitneyu(a, b, alternative="greater").statistic  # rliable's, over the seed pairs
    assert row["prob_improvement"] == pytest.approx(u / 9)
    scale = 100.0 / (summary.loc[0, "best_baseline_return"] - random["ant"])
    assert row["score_diff"] == pytest.approx(d.mean() * scale)
    assert row["score_seed_diff"] == pytest.approx(diff * scale)
    assert row["score_diff_seed_ci_high"] == pytest.approx((diff + welch) * scale)
    # the mean of the per-episode differences is the difference of the pooled means when every seed has
    # every episode (pd against torque on hopper); the score difference is then that of summary's scores
    pd_row = differences.set_index(["env", "method"]).loc[("hopper", "pd")]
    scored = summary.set_index(["env", "method"])["normalized_score"]
    assert pd_row["score_diff"] == pytest.approx(scored[("hopper", "pd")] - scored[("hopper", "torque")])
    # J_best < J_random reverses R: the scale is negative, the score CI's ends swap, the table says so
    flipped = scores.compute_summary(
        method_returns, scores.compute_references(method_returns, {**random, "ant": 100})
    )
    reversed_ = scores.compute_differences(episodes, flipped)
    row = reversed_.set_index(["env", "method"]).loc[("ant", "mlp")]
    negative = 100.0 / (flipped.loc[0, "best_baseline_return"] - 100.0)
    assert negative < 0 and row["score_diff"] == pytest.approx(row["return_diff"] * negative)
    assert (row["score_diff_ci_low"], row["score_diff_ci_high"]) == pytest.approx(
        (row["return_diff_ci_high"] * negative, row["return_diff_ci_low"] * negative)
    )
    note = "R is reversed on ant (J_best < J_random): there a ΔR below 0 is a higher return (ΔJ above 0)."
    assert note in scores.format_table(flipped, differences=reversed_)
    # no spread on either side: Welch's t is undefined (not a zero-width CI with p = 0); a method without a
    # finite episode on the env: a row of NaN
    flat = make_episodes(
        {("ant", "pd", s): [1.0, 2.0] for s in range(3)} | {("ant", "mlp", s): [3.0, 4.0] for s in range(3)}
    )
    flat = pd.concat([flat, make_episodes({("ant", "torque", 0): [np.nan, np.nan]})], ignore_index=True)
    returns = scores.compute_method_returns(flat)
    table = scores.compute_differences(
        flat, scores.compute_summary(returns, scores.compute_references(returns, {"ant": 0.0}))
    )
    rows = table.set_index("method")
    assert np.isnan(rows.loc["mlp", ["return_diff_seed_ci_low", "seed_p_value"]].astype(float)).all()
    assert rows.loc["mlp", "return_diff"] == pytest.approx(2.0) and rows.loc["mlp", "return_seed_diff"] == 2.0
    assert rows.loc["torque", "n_seeds"] == 0 and np.isnan(rows.loc["torque", "return_diff"])
    assert rows.loc["mlp", "prob_improvement"] == 1.0 and np.isnan(rows.loc["torque", "prob_improvement"])
    tied = pd.concat([flat, flat[flat["method"] == "pd"].assign(method="mlp[none]")], ignore_index=True)
    returns = scores.compute_method_returns(tied)
    summary_tied = scores.compute_summary(returns, scores.compute_references(returns, {"ant": 0.0}))
    same = scores.compute_differences(tied, summary_tied).set_index("method").loc["mlp[none]"]
    assert same["prob_improvement"] == 0.5 and same["return_diff"] == 0.0  # every pair a tie
    # one seed on a side: no CI over seeds, no p-value; the table shows both tables of differences
    one_seed = episodes[episodes["seed"] == 0]
    returns = scores.compute_method_returns(one_seed)
    summary1 = scores.compute_summary(returns, scores.compute_references(returns, random))
    single = scores.compute_differences(one_seed, summary1)
    assert single[["return_diff_seed_ci_low", "seed_p_value"]].isna().all().all()
    assert single["return_diff_ci_low"].notna().all()
    table = scores.format_table(summary, differences=differences)
    assert "| ant | mlp | torque | " in table and "(3 vs 3)" in table
    assert "| hopper | pd | torque | " in scores.format_table(summary1, differences=single)
    # an env without a baseline has no row
    evo_only = episodes[episodes["method"].str.startswith("mlp")]
    returns = scores.compute_method_returns(evo_only)
    assert scores.compute_differences(
        evo_only, scores.compute_summary(returns, scores.compute_references(returns, random))
    ).empty

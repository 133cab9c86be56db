"""The normalized score of Table 3 (SPEC §6, the paper's Appendix H), as functions on pandas DataFrames.

`R = 100 * (J - J_random) / (J_best - J_random)`: 0 is a uniformly random torque at every simulator step,
100 the best non-EvoControl method evaluated on that environment. Reported: the mean over all rollouts of all
seeds with a 95% confidence interval whose standard error clusters the rollouts by their evaluation episode
(every seed meets the same start states; `compute_pooled_ci`), with Student's t at G - 1 degrees of freedom
over the G episodes (with one seed, `mean ± t * std / sqrt(n)` over its n episodes: 2.36 at 8 episodes,
where the normal would understate the interval by 17%) [ours]. R is
affine in J, so the score's mean and CI are the return's mapped through it: the best baseline then scores
exactly 100 and the random reference exactly 0, with no rounding in between.

No JAX here: `evaluate.py` produces the episodes, this module only does the arithmetic and the table.
"""

from __future__ import annotations

import math
import re
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

EPISODE_COLUMNS = (
    "env",
    "method",
    "seed",
    "run_dir",
    "checkpoint_step",  # the sections its checkpoint was trained for
    "budget_sections",  # the sections its config asks for: a run with fewer is unfinished
    "budget_hl_steps",  # the high-level steps its config trains for (budget.hl_steps)
    "episode",
    "return",
    "violations",
)
METHOD_RETURN_COLUMNS = (  # compute_method_returns': the first columns of summary.csv
    "env",
    "method",
    "n_seeds",
    "n_seeds_scored",  # of those, the seeds with a finite episode: the n of the CI over seeds
    "n_unfinished",  # runs scored from a checkpoint before the end of their budget
    "n_episodes",
    "mean_return",
    "return_ci_low",
    "return_ci_high",
    "return_seed_ci_low",  # the 95% CI over training seeds: Student's t over each seed's mean return
    "return_seed_ci_high",
    "mean_violations",
)
SUMMARY_COLUMNS = (
    *METHOD_RETURN_COLUMNS,
    "normalized_score",
    "score_ci_low",
    "score_ci_high",
    "score_seed_ci_low",
    "score_seed_ci_high",
    "random_return",
    "best_baseline_return",
    "best_baseline_method",
)
# curves.csv: the training curves of the scored runs, per env and method (compute_learning_curves)
CURVE_COLUMNS = (
    "env",
    "method",
    "sim_steps",
    "ppo_sim_steps",  # the simulator steps of PPO's phases by then (PGPE's left out): the budget's axis
    "n_runs",
    "mean_return",
    "return_ci_low",
    "return_ci_high",
)
# One row per env; the columns summary.csv also has, so an earlier summary.csv is a valid `reference=`.
REFERENCE_COLUMNS = ("env", "random_return", "best_baseline_return")
RANDOM_CACHE_COLUMNS = ("env", "env_options", "seed", "episodes", "environment", "reference", "mean_return")
# Which random reference a cached J_random came from; rows of another are recomputed. "torques-v2": the
# torques drawn from their own key stream (evaluate.RANDOM_TORQUE_STREAM), no longer from bits the start
# state's noise also used.
RANDOM_REFERENCE = "torques-v2"
EVOCONTROL_PREFIX = "mlp"
UNFINISHED_MARK = " †"  # table.md: the cell's score includes unfinished runs
REFERENCE_METHOD = "(reference)"  # best_baseline_method when J_best came from a reference CSV without one


def is_evocontrol(method: str) -> bool:
    """EvoControl methods (the MLP low levels, any anneal) never set J_best."""
    return method.startswith(EVOCONTROL_PREFIX)


_NUMBER = re.compile(r"((?:(?<==)-)?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)")  # a sign only after "=": "x=-1"


def natural_key(label: str) -> list:
    """Sorts labels as they read: numbers compared as numbers, so `{episode_sim_steps=500}` comes before
    `{episode_sim_steps=1000}` (split keeps text at even places and numbers at odd ones, so the lists
    compare)."""
    return [float(part) if i % 2 else part for i, part in enumerate(_NUMBER.split(label))]


def env_order(envs) -> list[str]:
    """The env rows in reading order (`natural_key`): an env, then its variants by their options' values."""
    return sorted(set(envs), key=lambda e: (natural_key(e), e))  # equal numbers (=1, =1.0): by text


def method_order(methods) -> list[str]:
    """Baselines first, then EvoControl variants, each in reading order (`natural_key`; the column order of
    Table 3)."""
    return sorted(set(methods), key=lambda m: (is_evocontrol(m), natural_key(m), m))


def compute_ci(values) -> tuple[float, float, float]:
    """(mean, low, high) of the 95% CI of the mean of `values` [n], Student's t with n - 1 degrees of freedom
    (every CI of evoctl's: the seeds, the curves' runs and the paired episodes, where the normal's 1.96 would
    understate the spread with a few: t is 12.7 for two; the pooled rollouts' is `compute_pooled_ci`); NaNs
    are ignored.

    With fewer than two values the spread is unknown and low = high = NaN.
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan, math.nan
    import scipy.stats  # here: a second of imports that `evoctl eval`'s checks of its arguments skip

    half = float(scipy.stats.t.ppf(0.975, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half


def compute_pooled_ci(values, episodes) -> tuple[float, float, float]:
    """(mean, low, high): the mean of the pooled `values` [n] (every seed's rollouts) and its 95% CI with
    the rollouts clustered by their evaluation episode `episodes` [n] **[ours]**. Every training seed meets
    the same start states, so a hard start lowers every seed's return on it: the seeds' rollouts of one
    episode are not independent, and Student's t over the n values as if they were covers less than 95%
    (about 76% with three seeds whose returns mostly follow the start). The standard error is the
    cluster-robust one over the G episodes with a finite value,
        Var = G / (G - 1) · sum_g (sum_{i in g} (x_i - mean))^2 / n^2,
    with t at G - 1 degrees of freedom: with one seed exactly `compute_ci`'s interval; with every episode
    seen by each seed, Student's t over the episodes' means across seeds (as differences.csv's paired CI).
    NaNs are ignored; with fewer than two episodes low = high = NaN."""
    x = np.asarray(values, dtype=np.float64)
    keep = np.isfinite(x)
    x, groups = x[keep], np.asarray(episodes)[keep]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    _, cluster = np.unique(groups, return_inverse=True)
    sums = np.bincount(cluster, weights=x - mean)
    if sums.size < 2:
        return mean, math.nan, math.nan
    import scipy.stats  # (see `compute_ci`)

    variance = sums.size / (sums.size - 1) * float(np.sum(sums**2)) / x.size**2
    half = float(scipy.stats.t.ppf(0.975, sums.size - 1)) * math.sqrt(variance)
    return mean, mean - half, mean + half


def compute_normalized(returns, random_return, best_return):
    """R = 100 (J - J_random) / (J_best - J_random), elementwise; NaN where J_best == J_random (undefined)."""
    j, j_random, j_best = (np.asarray(a, dtype=np.float64) for a in (returns, random_return, best_return))
    span = j_best - j_random
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(span != 0, 100.0 * (j - j_random) / np.where(span != 0, span, 1.0), np.nan)


def compute_method_returns(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per (env, method): n_seeds (distinct training seeds), n_seeds_scored (those with a finite episode),
    n_unfinished (runs whose checkpoint is before the end of their budget), n_episodes (finite returns), the
    mean return over the pooled episodes (the paper's) with its CI (`compute_pooled_ci`: clustered by start
    state) and its CI over the seeds (Student's t over each seed's mean return, NaN for one seed: the spread
    a rerun with other seeds shows, which the pooled one does not see), and the mean safety
    violations per episode over the same finite episodes (0 on the tasks without)."""
    rows = []
    for (env, method), group in episodes.groupby(["env", "method"], sort=True):
        mean, low, high = compute_pooled_ci(group["return"], group["episode"])
        finite = group[np.isfinite(group["return"].to_numpy(np.float64))]
        seed_means = finite.groupby("seed")["return"].mean()
        _, seed_low, seed_high = compute_ci(seed_means)
        unfinished = group.loc[group["checkpoint_step"] < group["budget_sections"], "run_dir"]
        rows.append(
            {
                "env": env,
                "method": method,
                "n_seeds": int(group["seed"].nunique()),
                "n_seeds_scored": len(seed_means),
                "n_unfinished": int(unfinished.nunique()),
                "n_episodes": int(np.isfinite(group["return"].to_numpy(np.float64)).sum()),
                "mean_return": mean,
                "return_ci_low": low,
                "return_ci_high": high,
                "return_seed_ci_low": seed_low,
                "return_seed_ci_high": seed_high,
                # over the episodes the mean return counts (a blown-up episode's count is no violation rate)
                "mean_violations": _mean_or_nan(finite["violations"]),
            }
        )
    return pd.DataFrame(rows, columns=list(METHOD_RETURN_COLUMNS))


def _violations(rate: float) -> str:
    return f"{rate:.2f}" if math.isfinite(rate) else "n/a"  # n/a: no finite episode


def _mean_or_nan(values: pd.Series) -> float:
    x = values.to_numpy(np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def compute_learning_curves(runs: list[tuple[str, str, pd.DataFrame]]) -> pd.DataFrame:
    """curves.csv (CURVE_COLUMNS) from (env, method, metrics.csv frame) per run: the PPO training return
    (`train/return`, the episodes of sampled actions that ended in an update) against simulator steps (PPO's
    and PGPE's), its mean and 95% CI (Student's t) over the runs of each env and method at every step count
    any of them logged. Each run is interpolated linearly between its own points, never beyond them;
    updates in which no episode ended have no return and are skipped. `ppo_sim_steps` is the simulator
    steps PPO's phases had taken at each point, PGPE's left out (a row's steps since the row before, by
    step, summed over PPO's rows), interpolated the same way (one budget's runs share them): the axis on
    which a budget gives every method nearly the same length (its updates per section are rounded),
    EvoControl's PGPE phases and torque_500hz's 16 times as many high-level steps (each one simulator
    step) included."""
    groups: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]] = {}
    ppo_share: dict[tuple[str, str], list[pd.Series]] = {}  # per run: PPO's simulator steps by sim_steps
    for env, method, metrics in runs:
        ppo = metrics[metrics["phase"] == "ppo"]
        steps, returns = (ppo[c].to_numpy(np.float64) for c in ("sim_steps", "train/return"))
        keep = np.isfinite(returns) & np.isfinite(steps)
        if keep.any():  # by step, a step logged twice averaged: np.interp needs increasing points
            curve = pd.Series(returns[keep]).groupby(steps[keep]).mean()
            groups.setdefault((env, method), []).append((curve.index.to_numpy(), curve.to_numpy()))
            # every phase's rows with a step count, by step: each row's steps since the one before
            logged = metrics[np.isfinite(metrics["sim_steps"].to_numpy(np.float64))]
            logged = logged.sort_values("sim_steps", kind="stable")
            by_ppo = (logged["phase"] == "ppo").to_numpy()
            at = logged["sim_steps"].to_numpy(np.float64)
            taken = np.cumsum(np.where(by_ppo, np.diff(at, prepend=0.0), 0.0))
            ppo_share.setdefault((env, method), []).append(pd.Series(taken[by_ppo], index=at[by_ppo]))
    rows = []
    for (env, method), curves in sorted(groups.items()):
        grid = np.unique(np.concatenate([steps for steps, _ in curves]))
        values = np.stack(
            [np.where((grid >= x[0]) & (grid <= x[-1]), np.interp(grid, x, y), np.nan) for x, y in curves]
        )
        share = pd.concat(ppo_share.get((env, method), [pd.Series(dtype=np.float64)]))
        share = share.groupby(level=0).mean()  # the method's runs, one value per step
        ppo_sim_steps = (
            np.where(
                (grid >= share.index[0]) & (grid <= share.index[-1]),
                np.interp(grid, share.index.to_numpy(), share.to_numpy()),
                np.nan,
            )
            if len(share)
            else np.full(grid.shape, np.nan)
        )
        for at, high, column in zip(grid, ppo_sim_steps, values.T, strict=True):
            mean, low, high_ci = compute_ci(column)
            rows.append(
                {
                    "env": env,
                    "method": method,
                    "sim_steps": int(at),
                    "ppo_sim_steps": float(np.round(high)) if np.isfinite(high) else math.nan,
                    "n_runs": int(np.isfinite(column).sum()),
                    "mean_return": mean,
                    "return_ci_low": low,
                    "return_ci_high": high_ci,
                }
            )
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


def compute_best_baselines(method_returns: pd.DataFrame) -> pd.DataFrame:
    """Per env: the non-EvoControl method with the highest mean return (ties: the first by name).

    method_returns: `compute_method_returns`' frame. Envs without a baseline get NaN and an empty method.
    Returns columns env, best_baseline_return, best_baseline_method.
    """
    rows = []
    for env, group in method_returns.groupby("env", sort=True):
        baselines = group[~group["method"].map(is_evocontrol) & np.isfinite(group["mean_return"])]
        if baselines.empty:
            rows.append({"env": env, "best_baseline_return": math.nan, "best_baseline_method": ""})
            continue
        baselines = baselines.sort_values("method", kind="stable")
        best = baselines.loc[baselines["mean_return"].idxmax()]
        rows.append(
            {"env": env, "best_baseline_return": best["mean_return"], "best_baseline_method": best["method"]}
        )
    return pd.DataFrame(rows, columns=["env", "best_baseline_return", "best_baseline_method"])


def compute_references(
    method_returns: pd.DataFrame, random_returns: dict[str, float], fixed: pd.DataFrame | None = None
) -> pd.DataFrame:
    """Per env: random_return, best_baseline_return, best_baseline_method.

    Without `fixed`, J_random comes from `random_returns` {env: mean return} and J_best from this
    evaluation's baselines. With `fixed` (a `read_reference` frame) both come from it, for every env;
    envs missing from it get NaN.
    """
    envs = sorted(method_returns["env"].unique())
    if fixed is not None:
        table = fixed.set_index("env").reindex(envs)
        table["best_baseline_method"] = table["best_baseline_method"].fillna("")
        return table.reset_index()[["env", "random_return", "best_baseline_return", "best_baseline_method"]]
    best = compute_best_baselines(method_returns).set_index("env").reindex(envs)
    best["random_return"] = [random_returns.get(env, math.nan) for env in envs]
    best["best_baseline_method"] = best["best_baseline_method"].fillna("")
    return best.reset_index()[["env", "random_return", "best_baseline_return", "best_baseline_method"]]


def compute_summary(method_returns: pd.DataFrame, references: pd.DataFrame) -> pd.DataFrame:
    """summary.csv: `compute_method_returns` joined with `compute_references`, plus the scores.

    The score's mean and CI are the return's mapped through R (affine), which equals the mean and the
    CI of the pooled per-episode scores; a negative J_best - J_random swaps the ends.
    """
    table = method_returns.merge(references, on="env", how="left")
    j_random, j_best = table["random_return"], table["best_baseline_return"]
    table["normalized_score"] = compute_normalized(table["mean_return"], j_random, j_best)
    for kind in ("", "seed_"):
        ends = [compute_normalized(table[f"return_{kind}ci_{e}"], j_random, j_best) for e in ("low", "high")]
        known = np.isfinite(ends[0]) & np.isfinite(ends[1])
        table[f"score_{kind}ci_low"] = pd.Series(np.fmin(*ends), index=table.index).where(known)
        table[f"score_{kind}ci_high"] = pd.Series(np.fmax(*ends), index=table.index).where(known)
    order = {
        "env": {e: i for i, e in enumerate(env_order(table["env"]))},
        "method": {m: i for i, m in enumerate(method_order(table["method"]))},
    }
    table = table.sort_values(["env", "method"], key=lambda c: c.map(order[c.name]))
    return table[list(SUMMARY_COLUMNS)].reset_index(drop=True)


def read_reference(path: Path) -> pd.DataFrame:
    """A `reference=` CSV: env, random_return, best_baseline_return (best_baseline_method optional).

    Any earlier summary.csv qualifies (its rows of one env share these values). A row with an empty value
    (an env without a baseline there) gives that env NaN (its scores n/a), unless the env also has a full
    row. Raises ValueError naming the missing columns, a non-numeric or infinite value or an env given two
    different references.
    """
    path = Path(path)
    try:
        raw = pd.read_csv(path)
    except (OSError, ValueError) as err:
        raise ValueError(f"reference={path}: cannot read it as CSV ({err})") from None
    missing = [c for c in REFERENCE_COLUMNS if c not in raw.columns]
    if missing:
        raise ValueError(
            f"reference={path}: missing column(s) {', '.join(missing)}; "
            f"needs {', '.join(REFERENCE_COLUMNS)} (best_baseline_method optional)"
        )
    table = pd.DataFrame({"env": raw["env"].astype(str)})
    for column in ("random_return", "best_baseline_return"):
        table[column] = pd.to_numeric(raw[column], errors="coerce")
        if (table[column].isna() & raw[column].notna()).any():
            raise ValueError(f"reference={path}: column {column} has a non-numeric value")
        infinite = table.loc[np.isinf(table[column]), "env"]
        if not infinite.empty:
            raise ValueError(
                f"reference={path}: column {column} is not finite for {', '.join(sorted(set(infinite)))}"
            )
    if "best_baseline_method" in raw.columns:
        table["best_baseline_method"] = raw["best_baseline_method"].fillna("").astype(str)
    else:
        table["best_baseline_method"] = REFERENCE_METHOD
    # An empty value (a summary row of an env without a baseline) is no reference for that env: such a row is
    # kept, as NaN (its scores n/a, and eval says which value was missing), unless the env has a full row.
    table = table.drop_duplicates()
    empty = table[["random_return", "best_baseline_return"]].isna().any(axis=1)
    table = table[~empty | ~table["env"].isin(table.loc[~empty, "env"])]
    clashes = sorted(table.loc[table["env"].duplicated(), "env"].unique())
    if clashes:
        raise ValueError(f"reference={path}: env(s) {', '.join(clashes)} have more than one reference")
    return table.sort_values("env").reset_index(drop=True)


def read_random_cache(path: Path) -> pd.DataFrame:
    """random_reference.csv (RANDOM_CACHE_COLUMNS), or an empty frame if it is missing or unreadable."""
    empty = pd.DataFrame(columns=list(RANDOM_CACHE_COLUMNS))
    if not Path(path).is_file():
        return empty
    try:
        table = pd.read_csv(path, dtype={"env": str, "env_options": str, "environment": str})
    except (OSError, ValueError):
        return empty
    if list(table.columns) != list(RANDOM_CACHE_COLUMNS):
        return empty
    return table[table["reference"] == RANDOM_REFERENCE].reset_index(drop=True)


def _random_key(cache: pd.DataFrame, env: str, env_options: str, seed: int, episodes: int, environment: str):
    """The rows of the random-reference cache with exactly this key."""
    return (
        (cache["env"] == env)
        & (cache["env_options"] == env_options)
        & (cache["seed"] == seed)
        & (cache["episodes"] == episodes)
        & (cache["environment"] == environment)
    )


def lookup_random(
    cache: pd.DataFrame, env: str, env_options: str, seed: int, episodes: int, environment: str
) -> float | None:
    """The cached J_random of exactly this env, env options, seed, episode count and environment (a hash of
    the code, packages, devices and settings it was computed under: `episode_cache.environment_fingerprint`),
    else None."""
    hit = cache[_random_key(cache, env, env_options, seed, episodes, environment)]
    return None if hit.empty else float(hit["mean_return"].iloc[-1])


def add_random(
    cache: pd.DataFrame,
    env: str,
    env_options: str,
    seed: int,
    episodes: int,
    environment: str,
    mean_return: float,
) -> pd.DataFrame:
    """The cache with this entry added (replacing one with the same key)."""
    keep = ~_random_key(cache, env, env_options, seed, episodes, environment)
    values = [env, env_options, seed, episodes, environment, RANDOM_REFERENCE, mean_return]
    row = pd.DataFrame([values], columns=list(RANDOM_CACHE_COLUMNS))
    parts = [part for part in (cache[keep], row) if not part.empty]
    return pd.concat(parts, ignore_index=True).sort_values(["env", "env_options", "seed", "episodes"])


def _unfinished_counts(summary: pd.DataFrame) -> str:
    """`ant/mlp 1 run, ...` for the rows of summary with unfinished runs."""
    rows = summary[summary["n_unfinished"] > 0]
    return ", ".join(
        f"{r.env}/{r.method} {r.n_unfinished} run{'s' if r.n_unfinished != 1 else ''}"
        for r in rows.itertuples()
    )


def _non_finite_counts(summary: pd.DataFrame, episodes_per_run: int) -> str:
    """`ant/mlp 12 of 384 episodes, ...` for the rows of summary with non-finite episodes ("" if none)."""
    total = summary["n_seeds"] * episodes_per_run
    rows = summary.assign(total=total, lost=total - summary["n_episodes"])
    return ", ".join(
        f"{r.env}/{r.method} {r.lost} of {r.total} episodes" for r in rows[rows["lost"] > 0].itertuples()
    )


def reversed_references(references: pd.DataFrame) -> pd.DataFrame:
    """The rows (env, random_return, best_baseline_return...) where J_best <= J_random: no baseline beats
    random torques, so R reverses the order of the returns (or is undefined, at equality)."""
    best, random = references["best_baseline_return"], references["random_return"]
    return references[np.isfinite(best) & np.isfinite(random) & (best <= random)]


def uncertain_references(summary: pd.DataFrame) -> pd.DataFrame:
    """Per env (of `compute_summary`'s frame) where J_best's own 95% CI half-width is at least
    |J_best - J_random| > 0: R's unit is then not known to better than 100%, and every score's CI is wider
    than the gap it measures. The half-width is the wider of its pooled CI's and, with two seeds or more, its
    CI's over seeds (the one a rerun with other seeds varies by, several times the pooled one's with a few
    seeds). Columns env, gap (J_best - J_random), half_width. Envs whose J_best came from a reference CSV
    (its CI unknown here) are left out, unless this evaluation's row of its method has the same mean return
    (the same runs and episodes)."""
    own = (summary["method"] == summary["best_baseline_method"]) & (
        summary["mean_return"] == summary["best_baseline_return"]
    )
    best = summary[own].drop_duplicates("env")
    gap = best["best_baseline_return"] - best["random_return"]
    pooled = (best["return_ci_high"] - best["return_ci_low"]) / 2
    seeds = (best["return_seed_ci_high"] - best["return_seed_ci_low"]) / 2  # NaN with one seed
    half_width = np.fmax(pooled, seeds)
    weak = np.isfinite(gap) & (gap != 0) & (half_width >= gap.abs())
    table = pd.DataFrame({"env": best["env"], "gap": gap, "half_width": half_width})
    return table[weak].reset_index(drop=True)


def mismatched_budgets(episodes: pd.DataFrame, summary: pd.DataFrame) -> pd.DataFrame:
    """Per env whose J_best is a method of this evaluation: each EvoControl method some of whose runs were
    trained for other high-level steps (`budget_hl_steps`) than J_best's runs. Its R then compares trainings
    of unequal length, and when a method's runs share one budget no label says so. Columns env, method,
    hl_steps, baseline, baseline_hl_steps: a method's budget (one, as `budget.hl_steps` tells the labels of
    its runs apart; joined, sorted, as `300000/1000000` should a frame hold several)."""
    steps = episodes.groupby(["env", "method"])["budget_hl_steps"].agg(
        lambda s: "/".join(str(int(v)) for v in sorted(s.unique()))
    )
    rows = []
    for ref in summary.drop_duplicates("env").itertuples():
        baseline = steps.get((ref.env, ref.best_baseline_method))
        if baseline is None:  # no J_best (n/a), or one from a reference CSV
            continue
        for method, hl_steps in steps.loc[ref.env].items():
            if is_evocontrol(method) and hl_steps != baseline:
                rows.append((ref.env, method, hl_steps, ref.best_baseline_method, baseline))
    return pd.DataFrame(rows, columns=["env", "method", "hl_steps", "baseline", "baseline_hl_steps"])


# differences.csv: each method against this call's best baseline on its env (compute_differences)
DIFFERENCE_COLUMNS = (
    "env",
    "method",
    "baseline",  # the env's best baseline in this call: the highest mean return of its baselines
    "n_seeds",  # of the method and of the baseline: the seeds with a finite episode
    "baseline_n_seeds",
    "n_episodes_paired",  # evaluation episodes (start states) both have a finite return on
    "return_diff",  # the mean over those episodes of (the method's return - the baseline's), each averaged
    "return_diff_ci_low",  # over its seeds; its 95% CI paired by episode (Student's t over the episodes)
    "return_diff_ci_high",
    "return_seed_diff",  # the difference of the two methods' means of their seeds' mean returns
    "return_diff_seed_ci_low",  # its 95% CI by Welch's t over the seeds
    "return_diff_seed_ci_high",
    "seed_p_value",  # Welch's two-sided test over seeds: the method's and the baseline's seed means
    "prob_improvement",  # P(a seed of the method has a higher mean return than a seed of the baseline)
    "score_diff",  # the same differences in R's units: 100 / (J_best - J_random) times the return's
    "score_diff_ci_low",
    "score_diff_ci_high",
    "score_seed_diff",
    "score_diff_seed_ci_low",
    "score_diff_seed_ci_high",
)


def _finite_episodes(episodes: pd.DataFrame) -> pd.DataFrame:
    """The rows of episodes.csv whose return is finite (NaN physics is left out of every mean)."""
    return episodes[np.isfinite(episodes["return"].to_numpy(np.float64))]


def _seed_returns(finite: pd.DataFrame) -> pd.DataFrame:
    """env, method, seed, return: each training seed's mean return over its finite episodes."""
    return finite.groupby(["env", "method", "seed"], as_index=False)["return"].mean()


def _welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """(low, high, p) of Welch's 95% CI of mean(a) - mean(b) and its two-sided test; NaN with fewer than two
    values on a side, or none of spread on both (the t statistic is then undefined)."""
    import scipy.stats  # (see `compute_ci`)

    if len(a) < 2 or len(b) < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return math.nan, math.nan, math.nan
    test = scipy.stats.ttest_ind(a, b, equal_var=False)
    ci = test.confidence_interval(0.95)
    return float(ci.low), float(ci.high), float(test.pvalue)


def compute_differences(episodes: pd.DataFrame, summary: pd.DataFrame) -> pd.DataFrame:
    """differences.csv (DIFFERENCE_COLUMNS): per env, every other method against the env's best baseline of
    this call (a reference CSV's J_best may be of runs not evaluated here; this compares episodes), in
    summary order; an env without a baseline in the call has none [ours].

    Two 95% CIs, as summary.csv has two: paired by evaluation episode (every method meets the same start
    states, so the pairing takes out how much harder one start is than another, but it counts episodes,
    not seeds, as the samples), and over training seeds by Welch's t (the seeds of two methods are
    independent runs: not paired, variances not assumed equal), with its two-sided p-value; NaN where a
    side has fewer than two seeds. Each CI is centred on its own difference (`return_diff`,
    `return_seed_diff`: the same unless some episodes are not finite). A difference of R is the difference
    of returns times 100 / (J_best - J_random), its ends swapped where that is negative (R reversed: a
    higher return is a lower score). A method without a finite episode on the env gets a row of NaN."""
    finite = _finite_episodes(episodes)
    by_episode = {key: g.groupby("episode")["return"].mean() for key, g in finite.groupby(["env", "method"])}
    by_seed = {
        key: g.set_index("seed")["return"] for key, g in _seed_returns(finite).groupby(["env", "method"])
    }
    empty = pd.Series(dtype=np.float64)
    rows = []
    for env, group in summary.groupby("env", sort=False):
        baseline = compute_best_baselines(group)["best_baseline_method"].iloc[0]  # "" where there is none
        if not baseline:
            continue
        ref = group.iloc[0]
        span = ref["best_baseline_return"] - ref["random_return"]
        scale = 100.0 / span if np.isfinite(span) and span != 0 else math.nan
        base_episodes, base_seeds = by_episode[(env, baseline)], by_seed[(env, baseline)]
        for method in group["method"]:
            if method == baseline:
                continue
            paired = pd.concat([by_episode.get((env, method), empty), base_episodes], axis=1, join="inner")
            d = (paired.iloc[:, 0] - paired.iloc[:, 1]).to_numpy()
            diff, low, high = compute_ci(d)
            seeds = by_seed.get((env, method), empty)
            seed_diff = float(seeds.mean() - base_seeds.mean()) if len(seeds) else math.nan
            seed_low, seed_high, p_value = _welch(seeds.to_numpy(), base_seeds.to_numpy())
            # rliable's probability of improvement on one task: the Mann-Whitney U over all seed pairs, a
            # tie counting one half (on returns: R's order reverses where J_best < J_random)
            both = len(seeds) and len(base_seeds)
            prob = float(_prob_improvement(seeds.to_numpy(), base_seeds.to_numpy())) if both else math.nan
            row = {
                "env": env,
                "method": method,
                "baseline": baseline,
                "n_seeds": len(seeds),
                "baseline_n_seeds": len(base_seeds),
                "n_episodes_paired": len(d),
                "return_diff": diff,
                "return_diff_ci_low": low,
                "return_diff_ci_high": high,
                "return_seed_diff": seed_diff,
                "return_diff_seed_ci_low": seed_low,
                "return_diff_seed_ci_high": seed_high,
                "seed_p_value": p_value,
                "prob_improvement": prob,
                "score_diff": diff * scale,
                "score_seed_diff": seed_diff * scale,
            }
            for kind, ends in (("", (low, high)), ("seed_", (seed_low, seed_high))):
                mapped = (
                    sorted(e * scale for e in ends) if np.isfinite([*ends, scale]).all() else [math.nan] * 2
                )
                row[f"score_diff_{kind}ci_low"], row[f"score_diff_{kind}ci_high"] = mapped
            rows.append(row)
    return pd.DataFrame(rows, columns=list(DIFFERENCE_COLUMNS))


AGGREGATE_COLUMNS = (
    "method",
    "n_envs_scored",
    "n_envs",
    "n_runs",  # its (env, training seed) runs with a finite episode on the envs: the IQM's population
    "mean_score",  # the mean over the envs of summary.csv's scores
    "mean_score_ci_low",  # 95% stratified bootstrap CIs over the training seeds (AGGREGATE_BOOTSTRAP)
    "mean_score_ci_high",
    "median_score",  # the median over the envs of summary.csv's scores
    "median_score_ci_low",
    "median_score_ci_high",
    "iqm_score",  # the interquartile mean over all runs of all envs (each run's mean score)
    "iqm_score_ci_low",
    "iqm_score_ci_high",
    # the mean over the envs of the probability that a seed of the method has a higher mean return than
    # one of the env's best baseline in this call (differences.csv's prob_improvement; that baseline
    # itself: 0.5)
    "prob_improvement",
    "prob_improvement_ci_low",  # 95% stratified bootstrap: both methods' seeds resampled within each env
    "prob_improvement_ci_high",
)
# resamples of the aggregates' CIs, each (method, env)'s drawn from its own fixed seed: the same CSV each
# call, and a method's CI the same whatever else is evaluated beside it
AGGREGATE_BOOTSTRAP = 10_000


def _resample(values: np.ndarray, method: str, env: str) -> np.ndarray:
    """(AGGREGATE_BOOTSTRAP, n): one method's n seeds' values on one env, resampled with replacement; drawn
    from a generator seeded by the two names (crc32, stable across processes, unlike hash()), so adding a
    method or an env to an evaluation leaves the others' draws, and a method's seeds are drawn alike for
    each of its statistics."""
    rng = np.random.default_rng([zlib.crc32(method.encode()), zlib.crc32(env.encode())])
    return values[rng.integers(0, len(values), (AGGREGATE_BOOTSTRAP, len(values)))]


def _prob_improvement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """rliable's probability of improvement on one task: P(a > b) over all pairs of a's and b's values, a tie
    counting one half (the Mann-Whitney U over len(a) len(b)), over the last axis: a (..., n), b (..., m)."""
    total = 0.0
    for j in range(b.shape[-1]):  # one of b's values at a time: a's memory, not (..., n, m)
        d = a - b[..., j : j + 1]
        total = total + ((d > 0) + 0.5 * (d == 0)).mean(axis=-1)
    return np.asarray(total / b.shape[-1])


def _run_scores(episodes: pd.DataFrame, summary: pd.DataFrame) -> pd.DataFrame:
    """Per (env, method, seed): the seed's mean return over its finite episodes, as R (`score`)."""
    runs = _seed_returns(_finite_episodes(episodes))
    refs = summary.drop_duplicates("env")[["env", "random_return", "best_baseline_return"]]
    runs = runs.merge(refs, on="env", how="left")
    runs["score"] = compute_normalized(runs["return"], runs["random_return"], runs["best_baseline_return"])
    return runs


def aggregate_scores(summary: pd.DataFrame, episodes: pd.DataFrame) -> pd.DataFrame:
    """aggregate.csv (AGGREGATE_COLUMNS): per method, in table order, its normalized scores R over the envs
    of the evaluation, as rliable (Agarwal et al., 2021) aggregates them: the mean and the median over the
    envs of each env's score, and the interquartile mean over all its runs of all envs (the mean of the
    middle half of the runs' scores, a run being one training seed on one env: robust to an outlying env
    or seed). Each with a 95% percentile CI by the stratified bootstrap: the training seeds resampled with
    replacement within each env, AGGREGATE_BOOTSTRAP times (NaN unless every env has two seeds or more).
    NaN unless the method is scored on every env, since an aggregate over other envs would not compare;
    an env where J_best < J_random (R reversed: a higher score is a lower return) counts as not scored.
    And the probability of improvement over each env's best baseline (`_aggregate_improvement`)."""
    import scipy.stats  # (see `compute_ci`)

    envs = env_order(summary["env"])
    reversed_envs = set(reversed_references(summary.drop_duplicates("env"))["env"])
    runs = _run_scores(episodes, summary)
    seed_returns = {key: g["return"].to_numpy(np.float64) for key, g in runs.groupby(["env", "method"])}
    best = compute_best_baselines(summary).set_index("env")["best_baseline_method"]
    rows = []
    for method in method_order(summary["method"]):
        score = summary[summary["method"] == method].set_index("env")["normalized_score"].astype(float)
        x = score.reindex(envs).to_numpy(copy=True)
        x[[env in reversed_envs for env in envs]] = math.nan
        mine = runs[(runs["method"] == method) & runs["env"].isin(envs)]
        per_env = [mine.loc[mine["env"] == env, "score"].to_numpy(np.float64) for env in envs]
        row = {"method": method, "n_envs_scored": int(np.isfinite(x).sum()), "n_envs": len(envs)}
        row["n_runs"] = int(sum(np.isfinite(r).sum() for r in per_env))
        for name in ("mean", "median", "iqm"):
            row[f"{name}_score"] = row[f"{name}_score_ci_low"] = row[f"{name}_score_ci_high"] = math.nan
        if np.isfinite(x).all():
            row["mean_score"], row["median_score"] = float(x.mean()), float(np.median(x))
            row["iqm_score"] = float(scipy.stats.trim_mean(np.concatenate(per_env), 0.25))
            if all(len(r) > 1 and np.isfinite(r).all() for r in per_env):
                # (B, n_e) resampled seed scores per env: the env's mean, and all of them for the IQM
                drawn = [_resample(r, method, env) for env, r in zip(envs, per_env, strict=True)]
                env_means = np.stack([d.mean(axis=1) for d in drawn], axis=1)
                for name, values in (
                    ("mean", env_means.mean(axis=1)),
                    ("median", np.median(env_means, axis=1)),
                    ("iqm", scipy.stats.trim_mean(np.concatenate(drawn, axis=1), 0.25, axis=1)),
                ):
                    low, high = np.percentile(values, [2.5, 97.5])
                    row[f"{name}_score_ci_low"], row[f"{name}_score_ci_high"] = float(low), float(high)
        row.update(_aggregate_improvement(method, envs, seed_returns, best))
        rows.append(row)
    return pd.DataFrame(rows, columns=list(AGGREGATE_COLUMNS))


def _aggregate_improvement(
    method: str, envs: list[str], seed_returns: dict[tuple[str, str], np.ndarray], best: pd.Series
) -> dict[str, float]:
    """aggregate.csv's prob_improvement of `method` and its CI: the mean over `envs` of P(a seed of it has
    a higher mean return than a seed of the env's best baseline `best[env]`), NaN unless every env has a
    baseline and both have a finite seed there; the CI NaN unless every such side has two seeds or more."""
    out = dict.fromkeys(("prob_improvement", "prob_improvement_ci_low", "prob_improvement_ci_high"), math.nan)
    baselines = [best.get(env, "") for env in envs]
    if not all(baselines):
        return out
    sides = [
        (seed_returns.get((env, method)), seed_returns.get((env, base)))
        for env, base in zip(envs, baselines, strict=True)
    ]
    if any(a is None or b is None for a, b in sides):
        return out
    out["prob_improvement"] = float(np.mean([_prob_improvement(a, b) for a, b in sides]))
    if all(len(a) > 1 and len(b) > 1 for a, b in sides):
        values = np.mean(
            [
                _prob_improvement(_resample(a, method, env), _resample(b, base, env))
                for env, base, (a, b) in zip(envs, baselines, sides, strict=True)
            ],
            axis=0,
        )
        low, high = np.percentile(values, [2.5, 97.5])
        out["prob_improvement_ci_low"], out["prob_improvement_ci_high"] = float(low), float(high)
    return out


def _aggregate_rows(aggregate: pd.DataFrame, methods: list[str]) -> list[str]:
    """table.md's rows of `aggregate_scores`, under the envs' (with two envs or more)."""
    by_method = aggregate.set_index("method")
    lines = []
    for label, name in (("mean over envs", "mean"), ("IQM over runs", "iqm")):
        cells = []
        for method in methods:
            r = by_method.loc[method]
            if not np.isfinite(r[f"{name}_score"]):
                cells.append(f"n/a ({int(r['n_envs_scored'])} of {int(r['n_envs'])})")
                continue
            low, high = r[f"{name}_score_ci_low"], r[f"{name}_score_ci_high"]
            ci = f" [{low:.1f}, {high:.1f}]" if np.isfinite(low) and np.isfinite(high) else ""
            cells.append(f"{r[f'{name}_score']:.1f}{ci}")
        lines.append(f"| *{label}* | " + " | ".join(cells) + " |")
    cells = []
    for method in methods:
        r = by_method.loc[method]
        low, high = r["prob_improvement_ci_low"], r["prob_improvement_ci_high"]
        ci = f" [{low:.2f}, {high:.2f}]" if np.isfinite(low) and np.isfinite(high) else ""
        cells.append(f"{r['prob_improvement']:.2f}{ci}" if np.isfinite(r["prob_improvement"]) else "n/a")
    lines.append("| *P(better seed than the best baseline)* | " + " | ".join(cells) + " |")
    return lines


def _number(value: float) -> str:
    return f"{value:.3f}" if np.isfinite(value) else "n/a"


def format_cell(score: float, low: float, high: float) -> str:
    if not np.isfinite(score):
        return "n/a"
    if not (np.isfinite(low) and np.isfinite(high)):
        return f"{score:.1f}"
    return f"{score:.1f} ± {(high - low) / 2:.1f}"


def _score_table(cells: pd.DataFrame, envs: list[str], methods: list[str], seeds: bool) -> list[str]:
    """The lines of a table of `score ± CI half-width`, envs by methods: the pooled CI with the highest return
    of each row in bold and unfinished runs marked, or (`seeds`) the CI over seeds with the seed count."""
    lines = ["| Environment | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
    kind = "seed_" if seeds else ""
    for env in envs:
        row = cells.loc[env]
        scores, returns = row["normalized_score"].astype(float), row["mean_return"].astype(float)
        scored = np.isfinite(scores) & np.isfinite(returns)
        best = returns[scored].max() if scored.any() else math.nan
        cols = []
        for method in methods:
            if method not in row.index:
                cols.append("—")
                continue
            r = row.loc[method]
            low, high = r[f"score_{kind}ci_low"], r[f"score_{kind}ci_high"]
            if seeds:  # centred on the mean of the seeds' means, which is the pooled mean only when every
                # seed has as many finite episodes
                centre = (low + high) / 2 if np.isfinite(low) and np.isfinite(high) else r["normalized_score"]
                cols.append(f"{format_cell(centre, low, high)} ({r['n_seeds_scored']})")
                continue
            cell = format_cell(r["normalized_score"], low, high)
            cell = f"**{cell}**" if np.isfinite(r["normalized_score"]) and r["mean_return"] == best else cell
            cols.append(cell + UNFINISHED_MARK if r["n_unfinished"] > 0 else cell)
        lines.append(f"| {env} | " + " | ".join(cols) + " |")
    return lines


def _interval(low: float, high: float) -> str:
    return f"[{low:+.1f}, {high:+.1f}]" if np.isfinite(low) and np.isfinite(high) else "n/a"


def _difference_rows(differences: pd.DataFrame, reversed_envs: list[str]) -> list[str]:
    """table.md's table of `compute_differences`: each method against its env's best baseline, in R (and
    the return's difference, whose sign R reverses on `reversed_envs`)."""
    lines = [
        "",
        "Against this call's best baseline on each env, in R: the difference of the mean scores (ΔJ: of "
        "the mean returns), its 95% CI paired by evaluation episode (the same start states for every "
        "method: Student's t over the episodes) and over training seeds (Welch's t over the seeds' means, "
        "with its two-sided p-value, not adjusted for the table's several comparisons; n/a with one seed on "
        "a side; in brackets the seeds of each), and the probability that a seed of the method has a higher "
        "mean return than one of the baseline (rliable's probability of improvement, over the seed pairs). "
        "The pairing takes out how much the starts differ, not how much seeds do: only the ones over seeds "
        "say whether another set of seeds would keep the sign (differences.csv).",
        "",
        "| Environment | method | against | ΔR | ΔJ | 95% CI, paired by episode | 95% CI over seeds "
        "| p (seeds) | P(better seed) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in differences.itertuples():
        delta = f"{r.score_diff:+.1f}" if np.isfinite(r.score_diff) else "n/a"
        delta_j = f"{r.return_diff:+.4g}" if np.isfinite(r.return_diff) else "n/a"
        p_value = f"{r.seed_p_value:.2g}" if np.isfinite(r.seed_p_value) else "n/a"
        better = f"{r.prob_improvement:.2f}" if np.isfinite(r.prob_improvement) else "n/a"
        lines.append(
            f"| {r.env} | {r.method} | {r.baseline} | {delta} | {delta_j} | "
            f"{_interval(r.score_diff_ci_low, r.score_diff_ci_high)} | "
            f"{_interval(r.score_diff_seed_ci_low, r.score_diff_seed_ci_high)} "
            f"({r.n_seeds} vs {r.baseline_n_seeds}) | {p_value} | {better} |"
        )
    shown = [env for env in reversed_envs if env in set(differences["env"])]
    if shown:
        lines += [
            "",
            f"R is reversed on {', '.join(shown)} (J_best < J_random): there a ΔR below 0 is a higher "
            "return (ΔJ above 0).",
        ]
    return lines


def format_table(
    summary: pd.DataFrame,
    title: str = "Normalized evaluation scores R",
    reference: Path | None = None,
    reference_origin: dict | None = None,
    differences: pd.DataFrame | None = None,
    aggregate: pd.DataFrame | None = None,
    episodes_per_run: int | None = None,
) -> str:
    """table.md: envs as rows, methods as columns (baselines, then EvoControl), `score ± CI half-width`;
    the best of each row in bold, like the paper's Table 3: the highest return (which is the highest score,
    unless J_best <= J_random reverses R: a note under the table says so). reference: the `reference=` CSV
    J_random and J_best came from, named under the table with, where known (`reference_origin`), the
    episodes and seed of the evaluation that wrote it; differences: `compute_differences`' frame, shown
    after the scores' tables where it has rows; aggregate: `aggregate_scores`' frame, its mean and IQM
    rows under the envs' (with two envs or more); episodes_per_run: each checkpoint's evaluation episodes,
    to note the methods some of whose episodes went non-finite (left out of their means)."""
    methods = method_order(summary["method"])
    envs = env_order(summary["env"])
    cells = summary.set_index(["env", "method"])
    lines = [f"# {title}", "", *_score_table(cells, envs, methods, seeds=False)]
    if len(envs) > 1 and aggregate is not None:
        lines += _aggregate_rows(aggregate, methods)
    refs = summary.drop_duplicates("env").set_index("env").loc[envs]
    flipped = reversed_references(refs.reset_index())
    level = flipped["best_baseline_return"] == flipped["random_return"]
    reversed_envs, level_envs = flipped.loc[~level, "env"].tolist(), flipped.loc[level, "env"].tolist()
    weak = uncertain_references(summary)
    lines += [
        "",
        "R = 100 (J − J_random) / (J_best − J_random): 0 = uniformly random torques at every simulator step, "
        "100 = the best non-EvoControl method on that environment. Mean over all evaluation episodes of all "
        "seeds ± the 95% CI half-width (Student's t, the seeds' rollouts of one start state as one sample)."
        + (
            " Under the envs: each method's mean of its scores over the envs and interquartile mean (IQM: "
            "the mean of the middle half of its runs' scores, a run being one seed on one env), with 95% "
            "stratified bootstrap CIs over the seeds where every env has two or more (aggregate.csv); n/a "
            "where it has no score on some env. Then the mean over the envs of the probability that a seed "
            "of the method has a higher mean return than a seed of this call's best baseline on the env "
            "(rliable's probability of improvement; 0.5 for that baseline itself), with its bootstrap CI."
            if len(envs) > 1 and aggregate is not None
            else ""
        ),
        *(
            [
                "",
                "Over training seeds: R of the mean of the seeds' mean returns ± its 95% CI half-width "
                "(Student's t; in brackets, the seeds with a finite episode). The pooled CI above is about "
                "these seeds (how their returns spread over the start states) and does not see how much "
                "seeds differ; this one is what a rerun with other seeds would vary by, and is wide with "
                "few seeds.",
                "",
                *_score_table(cells, envs, methods, seeds=True),
            ]
            if (summary["n_seeds"] > 1).any()
            else []
        ),
        *(
            _difference_rows(differences, reversed_envs)
            if differences is not None and not differences.empty
            else []
        ),
        *(
            [
                "",
                f"J_random and J_best are fixed by reference={reference}"
                + (
                    f" (written by an evaluation of {reference_origin['episodes']} episodes per checkpoint, "
                    f"seed={reference_origin['seed']}"
                    + (
                        f", checkpoint {reference_origin['checkpoint']} of each run)"
                        if reference_origin.get("checkpoint") is not None
                        else ")"
                    )
                    if reference_origin
                    else ""
                )
                + ", not computed in this evaluation.",
            ]
            if reference is not None
            else []
        ),
        *(
            [
                "",
                f"{UNFINISHED_MARK.strip()} includes runs scored from a checkpoint before the end of their "
                f"budget (unfinished): {_unfinished_counts(summary)}.",
            ]
            if (summary["n_unfinished"] > 0).any()
            else []
        ),
        *(
            [
                "",
                "Episodes whose return went non-finite (the simulation blew up) are left out of the means "
                f"and CIs: {lost}. A policy is then scored on the starts it survived; compare n_episodes "
                "(summary.csv) and each run's count in episodes.csv.",
            ]
            if episodes_per_run and (lost := _non_finite_counts(summary, episodes_per_run))
            else []
        ),
        *(
            [
                "",
                f"J_best < J_random on {', '.join(reversed_envs)}: no baseline beats uniformly random "
                "torques, so R is reversed there (a higher score is a lower return); bold marks the highest "
                "return. Compare the returns (summary.csv), or train the baselines longer.",
            ]
            if reversed_envs
            else []
        ),
        *(
            [
                "",
                f"J_best = J_random on {', '.join(level_envs)}: R is undefined there (its scores are n/a); "
                "compare the returns (summary.csv).",
            ]
            if level_envs
            else []
        ),
        *(
            [
                "",
                "J_best − J_random is inside J_best's own 95% CI on "
                + ", ".join(f"{w.env} ({w.gap:.3g} against ± {w.half_width:.3g})" for w in weak.itertuples())
                + ": the best baseline is not told apart from random torques there, so R's scale is "
                "uncertain and its scores are not comparable across envs; evaluate more episodes or seeds.",
            ]
            if not weak.empty
            else []
        ),
        "",
        "| Environment | J_random | J_best | best baseline |",
        "|---|---:|---:|---|",
    ]
    for env, ref in refs.iterrows():
        lines.append(
            f"| {env} | {_number(ref['random_return'])} | {_number(ref['best_baseline_return'])} | "
            f"{ref['best_baseline_method'] or '—'} |"
        )
    unsafe = [env for env in envs if (cells.loc[env]["mean_violations"] > 0).any()]
    if unsafe:  # the safety tasks: what each method's return cost in violations
        lines += ["", "Mean safety violations per episode:", ""]
        lines += ["| Environment | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
        for env in unsafe:
            row = cells.loc[env]
            cols = [_violations(row.loc[m, "mean_violations"]) if m in row.index else "—" for m in methods]
            lines.append(f"| {env} | " + " | ".join(cols) + " |")
    return "\n".join(lines) + "\n"

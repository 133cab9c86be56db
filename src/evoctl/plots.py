"""The PNGs evoctl writes: a run's learning curves (curves.png) and an evaluation's scores (scores.png).

Figures are drawn on matplotlib's Agg canvas directly, without pyplot: no global backend switch, no figure
registry to leak into a notebook or a long sweep.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from evoctl import scores


def _figure(figsize: tuple[float, float], grid: tuple[int, int] | None = None):
    """(figure, its one Axes), or with `grid` (rows, cols) its Axes as a flat array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(*grid, squeeze=False).ravel() if grid else fig.subplots()


def plot_learning_curves(metrics_csv: Path, out_png: Path, title: str, episode_sim_steps: int) -> None:
    """curves.png: PPO episode return and PGPE fitness against simulator steps, from a run's metrics.csv;
    episode_sim_steps: the length of the env's episodes, which both are returns of."""
    metrics = pd.read_csv(metrics_csv)
    ppo = metrics[(metrics["phase"] == "ppo") & metrics["train/return"].notna()]
    pgpe = metrics[metrics["phase"] == "pgpe"]
    fig, ax = _figure((7, 4))
    ax.plot(ppo["sim_steps"], ppo["train/return"], ".-", label="PPO: episode return (sampled actions)")
    if len(pgpe):
        ax.plot(pgpe["sim_steps"], pgpe["train/pgpe/mean_fitness"], "x", label="PGPE: mean fitness")
        ax.plot(pgpe["sim_steps"], pgpe["train/pgpe/max_fitness"], "^", ms=3, label="PGPE: best fitness")
    ax.set_xlabel("simulator steps (PPO + PGPE)" if len(pgpe) else "simulator steps (PPO)")
    ax.set_ylabel(f"return per {episode_sim_steps}-step episode")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)


CURVE_AXES = {  # curves.csv's step columns: what each figure's x-axis is called
    "ppo_sim_steps": "simulator steps of PPO (PGPE's left out)",
    "sim_steps": "simulator steps (PPO's and PGPE's)",
}


def plot_training_curves(curves: pd.DataFrame, path: Path, x: str = "ppo_sim_steps") -> None:
    """curves.png: one panel per env, the PPO training return of each method against `x` (CURVE_AXES: PPO's
    simulator steps, on which the methods of one budget end together; all simulator steps, on which
    EvoControl's PGPE phases stretch its curve), the mean over its runs with the 95% CI as a band
    (`scores.compute_learning_curves`)."""
    envs = scores.env_order(curves["env"])
    methods = scores.method_order(curves["method"])
    cols = min(len(envs), 3)
    rows = -(-len(envs) // cols)
    fig, axes = _figure((4.5 * cols, 3.4 * rows), (rows, cols))
    colors = {m: f"C{i % 10}" for i, m in enumerate(methods)}
    for ax, env in zip(axes, envs, strict=False):
        for method in methods:
            curve = curves[(curves["env"] == env) & (curves["method"] == method)]
            if curve.empty:
                continue
            n = int(curve["n_runs"].max())
            label = f"{method} ({n} run{'s' if n != 1 else ''})"
            marker = "o" if len(curve) == 1 else None  # a line of one point draws nothing
            ax.plot(curve[x], curve["mean_return"], color=colors[method], marker=marker, label=label)
            ax.fill_between(
                curve[x],
                curve["return_ci_low"],
                curve["return_ci_high"],
                color=colors[method],
                alpha=0.2,
                linewidth=0,
            )
        ax.set_title(env)
        ax.set_xlabel(CURVE_AXES[x])
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small")
    for ax in axes[len(envs) :]:
        ax.set_visible(False)
    axes[0].set_ylabel("PPO training return (95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None})


def plot_scores(summary: pd.DataFrame, path: Path, fixed_references: bool = False) -> None:
    """scores.png: grouped bars of the normalized score per env and method with their 95% CIs; a method
    without a score on an env (no J_best there) is marked n/a. The legend sits right of the axes, so long
    variant labels (`mlp{pgpe.generations=2}`) take no room from the bars. fixed_references: J_random and
    J_best came from a `reference=` CSV, which the title says."""
    methods = scores.method_order(summary["method"])
    envs = scores.env_order(summary["env"])
    width = 0.8 / len(methods)
    fig, ax = _figure((max(6.0, 0.6 * len(envs) * len(methods) + 2.0), 4.5))
    for i, method in enumerate(methods):
        rows = summary[summary["method"] == method].set_index("env").reindex(envs)
        x = np.arange(len(envs)) + (i - (len(methods) - 1) / 2) * width
        score = rows["normalized_score"].to_numpy(np.float64)
        err = np.nan_to_num(
            np.stack([score - rows["score_ci_low"].to_numpy(np.float64), rows["score_ci_high"] - score]),
            nan=0.0,
        )
        bars = ax.bar(x, score, width, yerr=err, capsize=2, label=method)  # NaN: no bar
        evaluated = rows["n_seeds"].notna().to_numpy()  # a method not run on an env: no mark at all
        for at in np.flatnonzero(evaluated & ~np.isfinite(score)):
            ax.text(
                x[at],
                0.0,
                "n/a",
                ha="center",
                va="bottom",
                fontsize=7,
                clip_on=True,
                color=bars.patches[0].get_facecolor(),
            )
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.axhline(100.0, color="gray", linewidth=0.8, linestyle="--")
    ax.set_xlim(-0.5, len(envs) - 0.5)  # NaN bars and text do not size the axis: every env's slot shown
    tilt = len(envs) > 4 or max(map(len, envs)) > 14  # long env variant names: reacher1d{env.x=1}
    ax.set_xticks(np.arange(len(envs)), envs, rotation=30 if tilt else 0, ha="right" if tilt else "center")
    ax.set_ylabel("normalized score R (95% CI)")
    ax.set_title(
        "0 and 100: the reference CSV's J_random and J_best"
        if fixed_references
        else "0 = random torques, 100 = best non-EvoControl method"
    )
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight", metadata={"Software": None})

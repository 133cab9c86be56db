"""Learning curves of a run from its metrics.csv: return (PPO) and fitness (PGPE) against simulator steps."""

from __future__ import annotations

from pathlib import Path

import pandas as pd


def plot_learning_curves(metrics_csv: Path, out_png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = pd.read_csv(metrics_csv)
    ppo = metrics[(metrics["phase"] == "ppo") & metrics["train/return"].notna()]
    pgpe = metrics[metrics["phase"] == "pgpe"]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(ppo["sim_steps"], ppo["train/return"], ".-", label="PPO: episode return (sampled actions)")
    if len(pgpe):
        ax.plot(pgpe["sim_steps"], pgpe["train/pgpe/mean_fitness"], "x", label="PGPE: mean fitness")
        ax.plot(pgpe["sim_steps"], pgpe["train/pgpe/max_fitness"], "^", ms=3, label="PGPE: best fitness")
    ax.set_xlabel("simulator steps (PPO + PGPE)")
    ax.set_ylabel("return per 1000-step episode")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)

"""Figures written as PNG (matplotlib, Agg backend: headless)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def save_figure(fig, path: str | Path) -> Path:
    """Lay out, write as PNG (parents created) and close."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_learning_curve(history: Sequence[dict], path: str | Path, title: str = "MAPPO training") -> Path:
    """Mean team return and success rate against environment steps."""
    steps = [r["env_steps"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot(steps, [r["mean_return"] for r in history], color="tab:blue", label="mean return")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean team return", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(steps, [r["success_rate"] for r in history], color="tab:green", alpha=0.7, label="success rate")
    ax2.set_ylabel("success rate", color="tab:green")
    ax2.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_falsification(records: Sequence[dict], param: str, path: str | Path, title: str) -> Path:
    """Paper Fig. 4: sampled value of ``param`` against the objective (failures marked),
    and the objective against the evaluation index."""
    x = [r["params"][param] for r in records]
    y = [r["robustness"] for r in records]
    bad = [r["violated"] for r in records]
    idx = list(range(1, len(records) + 1))
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=120)
    for ax, xs, xlabel in ((a, x, param), (b, idx, "evaluation")):
        ok_x = [v for v, f in zip(xs, bad) if not f]
        ok_y = [v for v, f in zip(y, bad) if not f]
        bad_x = [v for v, f in zip(xs, bad) if f]
        bad_y = [v for v, f in zip(y, bad) if f]
        ax.scatter(ok_x, ok_y, s=14, color="tab:blue", label="satisfied")
        ax.scatter(bad_x, bad_y, s=22, color="tab:red", marker="x", label="counterexample")
        ax.axhline(0.0, color="black", lw=0.8, ls="--")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("robustness (objective)")
        ax.grid(alpha=0.3)
    b.plot(idx, [min(y[: k]) for k in idx], color="tab:gray", lw=1, label="lowest so far")
    b.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, path)

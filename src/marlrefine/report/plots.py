"""Figures written as PNG (matplotlib, Agg backend: headless)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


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
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path

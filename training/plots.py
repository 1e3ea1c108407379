"""Training curves in the style of thesis Figures 6.3-6.6."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from runtime.files import atomic_output

__all__ = ["training_figure", "smooth"]


def smooth(values: np.ndarray, window: int = 21) -> np.ndarray:
    """First-order Savitzky-Golay filter, window 21 (as in the thesis); shorter series use a shorter odd window."""
    from scipy.signal import savgol_filter

    values = np.asarray(values, dtype=float)
    w = min(window, len(values) if len(values) % 2 == 1 else len(values) - 1)
    if w < 3:
        return values
    return savgol_filter(values, w, polyorder=1)


def training_figure(metrics: Sequence, path: str | Path, title: str = "") -> Path:
    """Four panels (mean joint reward; mean, min, max D_T/n per episode), raw in orange,
    smoothed in blue, dashed lines at stage boundaries."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = np.arange(1, len(metrics) + 1)
    panels = [
        ("mean_joint_reward", "average joint reward per episode"),
        ("mean_discrepancy_per_robot", "average D_T / n per episode"),
        ("min_discrepancy_per_robot", "minimum D_T / n per episode"),
        ("max_discrepancy_per_robot", "maximum D_T / n per episode"),
    ]
    stages = np.array([m.stage for m in metrics])
    boundaries = episodes[1:][np.diff(stages) != 0] - 0.5 if len(stages) > 1 else []
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for ax, (key, label) in zip(axes.flat, panels):
        y = np.array([getattr(m, key) for m in metrics], dtype=float)
        ax.plot(episodes, y, color="tab:orange", lw=0.8, label="raw")
        if len(y):
            ax.plot(episodes, smooth(y), color="tab:blue", lw=1.5, label="Savitzky-Golay (1, 21)")
        for b in boundaries:
            ax.axvline(b, color="k", ls="--", lw=0.8)
        ax.set_xlabel("episode")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    with atomic_output(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out

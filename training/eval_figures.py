"""Top-view figures of an evaluation test (thesis Figures 6.7-6.15 style)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.files import atomic_output

__all__ = ["top_view_figure"]


def top_view_figure(result, config, path: Path, snapshots: int | None = None) -> Path:
    """``snapshots`` panels from the start to the end of one test: robots as circles with
    their heading, the path so far as a thin line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    traj = np.asarray(result.trajectory)  # [T+1, n, 3]
    k = snapshots or config.snapshots
    ticks = np.unique(np.linspace(0, len(traj) - 1, k).round().astype(int))
    radius = CONTRACT_V1.body_diameter_m / 2
    lo = traj[:, :, :2].min(axis=(0, 1)) - 0.1
    hi = traj[:, :, :2].max(axis=(0, 1)) + 0.1
    fig, axes = plt.subplots(1, len(ticks), figsize=(3.2 * len(ticks), 3.4))
    axes = np.atleast_1d(axes)
    for ax, t in zip(axes, ticks):
        for i in range(traj.shape[1]):
            ax.plot(traj[: t + 1, i, 0], traj[: t + 1, i, 1], lw=0.6, color="0.6")
            x, y, yaw = traj[t, i]
            ax.add_patch(Circle((x, y), radius, facecolor="black", edgecolor="black"))
            ax.plot([x, x + radius * 1.4 * np.cos(yaw)], [y, y + radius * 1.4 * np.sin(yaw)], color="tab:red", lw=1.2)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"tick {t}", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.suptitle(
        f"{config.task}, n={result.n}, test {result.test + 1}: D_T/n {result.initial_discrepancy_per_robot:.1f} -> {result.final_discrepancy_per_robot:.2f}",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return Path(path)

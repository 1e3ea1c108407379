"""What a top view of the swarm shows besides the robots: neighbour links and D_T/n over time.

One definition for every way of seeing a run (the bridge's live web page, the MCAP
recording's 3D scene, the GIF/MP4 animations of ``swarm-eval`` and ``swarm-sil``), so they
draw the same lines:

* :func:`neighbour_links` -- each live robot linked to the (at most) ``contract.n_neighbours``
  nearest live robots whose message reached it this tick: the neighbours its observation is
  built from.  Without the radio's verdict (an animation of a recorded trajectory) every
  live robot counts as heard.
* :func:`discrepancy_series` -- D_T/n of the task at every recorded tick of a trajectory.
"""

from __future__ import annotations

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from sim_bridge.world.tasks import get_task

__all__ = ["neighbour_links", "discrepancy_series"]


def neighbour_links(
    positions: np.ndarray,
    alive: np.ndarray | None = None,
    delivered: np.ndarray | None = None,
    contract: Contract = CONTRACT_V1,
) -> list[tuple[int, int]]:
    """Undirected pairs ``(i, j)``, ``i < j``: ``j`` is one of ``i``'s nearest heard neighbours or vice versa.

    ``positions`` [n, 2] (or poses [n, 3]) in metres; ``alive`` [n] (None: all);
    ``delivered`` [receiver, sender] (None: every pair heard).
    """
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    n = xy.shape[0]
    if n < 2:
        return []
    live = np.ones(n, dtype=bool) if alive is None else np.asarray(alive, dtype=bool)
    heard = np.ones((n, n), dtype=bool) if delivered is None else np.asarray(delivered, dtype=bool).copy()
    heard &= live[:, None] & live[None, :]
    np.fill_diagonal(heard, False)
    dist = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2)
    dist[~heard] = np.inf
    k = min(contract.n_neighbours, n - 1)
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]  # [n, k]
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in nearest[i].tolist():
            if np.isfinite(dist[i, j]):
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def discrepancy_series(task: str, trajectory: np.ndarray) -> np.ndarray:
    """[T] D_T/n of ``task`` for a trajectory [T, n, 3] (or [T, n, 2]) of poses."""
    traj = np.asarray(trajectory, dtype=np.float64)
    spec = get_task(task)
    per_robot = spec.discrepancy_batch(traj[:, :, :2])  # [T, n]
    return per_robot.sum(axis=1) / traj.shape[1]

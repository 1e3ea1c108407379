"""The evaluation protocol's episode, defined once for ``swarm-eval`` and the SIL bridge.

* :func:`evaluation_env_config`: the episode never ends on a collision, completion or
  divergence, only at ``max_steps`` (or when the caller sees the swarm settle).
* :class:`EpisodeMonitor`: *settled* = over the last ``settle_ticks`` ticks no robot centre
  moved more than ``settle_distance_m`` from where it was at the start of that span
  (rotating on the spot counts as settled: position is what the tasks measure);
  ``steps_to_end`` = the tick at which the swarm last moved (detection tick minus
  ``settle_ticks``).  *Collisions* = contact onsets: a robot pair touching at tick t that
  did not at t-1 counts once.

``training/evaluate.py`` (in process) and ``sim_bridge/sil/bridge.py`` (real processes) both use
these, so their tables mean the same thing.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from sim_bridge.world.faults import FaultProfile

if TYPE_CHECKING:
    from sim_bridge.world.env import EnvConfig

__all__ = ["EpisodeMonitor", "evaluation_env_config", "SETTLE_TICKS", "SETTLE_DISTANCE_M"]

#: 10 ticks = 2 s without motion (the thesis: the agents "stop moving around and settle down")
SETTLE_TICKS = 10
SETTLE_DISTANCE_M = 0.01
#: two centres this much farther apart than a body diameter still touch (float tolerance)
CONTACT_TOLERANCE_M = 1e-4


def evaluation_env_config(task: str, n_robots: int, max_steps: int, faults: str | FaultProfile = "none") -> EnvConfig:
    """The evaluation protocol's episode: never ends on collision, completion or divergence."""
    # the environment (pybullet, the sim extra) is imported here, not above: the episode terms of
    # every command's --help come from this module, in the robot-only install too
    from sim_bridge.world.env import EnvConfig

    return EnvConfig(
        task=task,
        n_robots=n_robots,
        max_steps=max_steps,
        faults=faults,
        end_on_collision=False,
        diverged_per_robot=math.inf,
        completed_total=-math.inf,
    )


class EpisodeMonitor:
    """Contact onsets and the settled rule, for a stream of positions (see the module docstring)."""

    def __init__(
        self,
        contract: Contract = CONTRACT_V1,
        settle_ticks: int = SETTLE_TICKS,
        settle_distance_m: float = SETTLE_DISTANCE_M,
    ) -> None:
        self.contract = contract
        self.settle_ticks = settle_ticks
        self.settle_distance_m = settle_distance_m
        self.collisions = 0
        self.settled = False
        self.steps_to_end: int | None = None
        self._history: list[np.ndarray] = []
        self._touching: set[tuple[int, int]] = set()

    def start(self, positions: np.ndarray) -> None:
        """The episode's start positions ``[n, 2]`` (or poses ``[n, 3]``)."""
        self._history = [np.array(positions, dtype=np.float64)[:, :2]]
        self._touching = set()
        self.collisions = 0
        self.settled = False
        self.steps_to_end = None

    def update(self, tick: int, positions: np.ndarray) -> bool:
        """Record positions after step ``tick`` (1-based); True when the swarm has just settled."""
        pos = np.array(positions, dtype=np.float64)[:, :2]
        self._history.append(pos)
        if len(self._history) > self.settle_ticks + 1:
            del self._history[0]
        pairs = self.contact_pairs(pos)
        self.collisions += len(pairs - self._touching)
        self._touching = pairs
        if tick >= self.settle_ticks and not self.settled:
            span = np.asarray(self._history)
            drift = float(np.linalg.norm(span - span[0], axis=2).max())
            if drift <= self.settle_distance_m:
                self.settled = True
                self.steps_to_end = tick - self.settle_ticks
                return True
        return False

    def contact_pairs(self, positions: np.ndarray) -> set[tuple[int, int]]:
        """Pairs ``(i, j)``, i < j, of robots touching at ``positions``."""
        gap = positions[:, None, :] - positions[None, :, :]
        dist = np.sqrt((gap**2).sum(-1))
        i, j = np.nonzero(np.triu(dist <= self.contract.body_diameter_m + CONTACT_TOLERANCE_M, k=1))
        return set(zip(i.tolist(), j.tolist()))

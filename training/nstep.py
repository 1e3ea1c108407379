"""n-step returns for DDQN (``[learner] n_step``; 1 = the thesis' one-step targets).

Each robot's transitions of one episode are folded into n-step transitions before they enter
the replay memory::

    (s_t, a_t, R_t = sum_{k<n} gamma^k r_{t+k}, s_{t+n}, terminated)

and the learner bootstraps them with ``gamma ** n`` (:meth:`training.algorithm.DoubleDQN.compute_targets`).
At termination the last n-1 transitions are flushed with their shorter sums and no bootstrap
(exact).  At truncation (the step limit) they are dropped: their bootstrap would need another
discount per row, and an episode loses n-1 of its 200-400 transitions per robot.  A robot that
is dead at the window's first tick stores nothing (its transitions are not stored at n = 1 either).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["NStepFolder", "Folded"]


@dataclass(frozen=True)
class Folded:
    """Transitions ready for the replay memory (rows of the robots that were alive)."""

    obs: np.ndarray  # [m, K, F]
    action: np.ndarray  # [m]
    reward: np.ndarray  # [m]
    next_obs: np.ndarray  # [m, K, F]
    terminated: np.ndarray  # [m] bool
    expert_action: np.ndarray | None  # [m] or None


class NStepFolder:
    """Folds one episode's per-tick arrays over the swarm into n-step transitions."""

    def __init__(self, n_step: int, gamma: float) -> None:
        self.n_step = int(n_step)
        self.gamma = float(gamma)
        self._ticks: deque = deque()

    def reset(self) -> None:
        self._ticks.clear()

    def push(self, obs, action, reward, next_obs, alive, expert_action, terminated: bool) -> list[Folded]:
        """Add one tick ([n] arrays over the swarm); returns the transitions completed by it."""
        self._ticks.append((obs, action, np.asarray(reward, dtype=np.float64), alive, expert_action))
        out = []
        if len(self._ticks) == self.n_step:
            out.append(self._emit(next_obs, terminated))
            self._ticks.popleft()
        if terminated:  # the episode ends here: the shorter tails, none bootstrapped
            while self._ticks:
                out.append(self._emit(next_obs, True))
                self._ticks.popleft()
        return out

    def _emit(self, next_obs, terminated: bool) -> Folded:
        obs, action, _, alive, expert_action = self._ticks[0]
        ret = np.zeros_like(self._ticks[0][2])
        for k, tick in enumerate(self._ticks):
            ret += self.gamma**k * tick[2]
        live = np.flatnonzero(alive)
        return Folded(
            obs[live], action[live], ret[live], next_obs[live], np.full(live.size, terminated),
            None if expert_action is None else expert_action[live],
        )

"""The thesis' per-agent reward (eqs. 5.6, 5.14, 5.20, 5.24), one formula for every task.

    r_i(t) = sigma(D_i(t)) * (sgn(D_i(t-1) - D_i(t-1, t)) - U_M [i moved]) - U_C [i collided]

with sigma(x) = max(sigma_min, -a x + sigma_max) = max(0.5, -0.03 x + 5) and
sgn(0) = 0.  D_i(t-1, t) is agent i's discrepancy when only agent i has moved
from t-1 to t, so the reward depends on agent i's own action only.

Departure from the thesis: the text writes sgn(x) = |x|/x, undefined at 0; here
sgn(0) = 0 (an agent that changed nothing gets neither reward nor blame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RewardConfig", "thesis_reward"]


@dataclass(frozen=True)
class RewardConfig:
    sigma_min: float = 0.5
    sigma_slope: float = 0.03
    sigma_max: float = 5.0
    moving_penalty: float = 0.1  # U_M
    collision_penalty: float = 5.0  # U_C (30 for aggregation: the task spec says so)


def thesis_reward(
    discrepancy_now: np.ndarray,
    discrepancy_prev: np.ndarray,
    discrepancy_only_moved: np.ndarray,
    moved: np.ndarray,
    collided: np.ndarray,
    config: RewardConfig = RewardConfig(),
) -> np.ndarray:
    """Per-agent rewards ``[n]`` from the task discrepancies of one step (all ``[n]``)."""
    sigma = np.maximum(config.sigma_min, -config.sigma_slope * np.asarray(discrepancy_now) + config.sigma_max)
    improvement = np.sign(np.asarray(discrepancy_prev) - np.asarray(discrepancy_only_moved))
    reward = sigma * (improvement - config.moving_penalty * np.asarray(moved, dtype=np.float64))
    return reward - config.collision_penalty * np.asarray(collided, dtype=np.float64)

"""Reward terms on top of the thesis reward (TOML table ``[shaping]``; absent = the thesis reward).

The thesis reward (:func:`sim_bridge.world.rewards.thesis_reward`) scores the *sign* of a robot's
improvement, so a robot 0.9 m from its nearest neighbour (dispersion ``D_i`` ~ 900) earns the same
+sigma_min = 0.5 for an 8 mm step toward it as one 1 cm off for its last step -- and at sigma_min
the moving penalty is nearly as large.  The tail of stuck robots lives there.  Two terms, each
off (0) by default:

* ``potential_scale`` k: potential-based shaping (Ng, Harada and Russell 1999) with the robot's
  own discrepancy as the potential, ``Phi_i(s) = -k D_i(s)``::

      F_i = gamma Phi_i(s') - Phi_i(s) = k (D_i(t-1) - gamma D_i(t))            [n]

  It keeps the optimal policy of the (discounted, non-truncated) task and gives a far robot a
  reward proportional to how much it closed.  ``gamma`` is the learner's per-tick discount.
  ``potential_clip`` bounds |F_i| (a robot whose neighbour drives off must not get -1000).
  Beware at the thesis' gamma = 0.9: ``F_i = k (1 - gamma) D_i + k gamma (D_i(t-1) - D_i(t))``,
  and the first part pays a robot for *standing* in a bad state (k 0.1 D_i per tick) as much as
  the second pays it for closing in; the sums telescope to the same optimum only over horizons
  much longer than 1 / (1 - gamma) = 10 ticks.  ``potential_gamma = 1`` uses the plain change
  ``k (D_i(t-1) - D_i(t))`` instead (not potential-based under discounting, but no such term).
* ``isolation_cost`` c: subtracted from a robot each tick its next window's newest step holds
  no neighbour (nobody heard): the absent encoding of contract v1, read by
  :func:`runtime.rules.neighbour_positions` (the rules' one home for it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.rules import neighbour_positions

__all__ = ["ShapingConfig", "shaping_terms"]


@dataclass(frozen=True)
class ShapingConfig:
    potential_scale: float = 0.0  # k of F_i = k (D_i(t-1) - gamma D_i(t)); 0 = off (thesis)
    potential_clip: float = 5.0  # |F_i| <= this (the thesis reward's own scale is sigma_max = 5)
    potential_gamma: float | None = None  # gamma of F_i; None: the learner's (potential-based), 1: plain change
    isolation_cost: float = 0.0  # per tick with no neighbour heard; 0 = off (thesis)

    def __post_init__(self) -> None:
        for name in ("potential_scale", "potential_clip", "isolation_cost"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"shaping {name} must be a finite number >= 0; got {value!r}")
        if self.potential_gamma is not None and not 0.0 <= self.potential_gamma <= 1.0:
            raise ConfigError(f"shaping potential_gamma must be in [0, 1] or absent (the learner's); got {self.potential_gamma}")

    @property
    def active(self) -> bool:
        return self.potential_scale > 0.0 or self.isolation_cost > 0.0


def shaping_terms(
    config: ShapingConfig,
    gamma: float,
    discrepancy_prev: np.ndarray,
    discrepancy_now: np.ndarray,
    next_obs: np.ndarray,
    contract: Contract = CONTRACT_V1,
) -> np.ndarray:
    """The extra reward [n] of one tick: potential term minus the isolation cost."""
    extra = np.zeros(np.asarray(discrepancy_now).shape[0])
    if config.potential_scale > 0.0:
        g = gamma if config.potential_gamma is None else config.potential_gamma
        f = config.potential_scale * (np.asarray(discrepancy_prev) - g * np.asarray(discrepancy_now))
        extra += np.clip(f, -config.potential_clip, config.potential_clip)
    if config.isolation_cost > 0.0:
        _, present = neighbour_positions(np.asarray(next_obs)[:, -1], contract)  # [n, k]
        extra -= config.isolation_cost * (~present.any(axis=1))
    return extra

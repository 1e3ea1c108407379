"""Random start configurations of the twin (thesis 6.1).

Centres are uniform in a disc of diameter ``start_spread_factor * body_diameter_m * n`` (so every
pairwise centre distance is at most the thesis' ``3 d_r n``), rejection-sampled for
``min_start_separation_m``; headings are uniform in ``[-pi, pi)``.  Everything is drawn from
``numpy.random.default_rng(seed)``, so a seed names one start.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from runtime.contract import Contract
from runtime.errors import ConfigError, SimulationError

if TYPE_CHECKING:  # twin.py imports this module
    from sim_bridge.world.twin import TwinConfig

__all__ = ["StartSampler"]

_TWO_PI = 2.0 * math.pi
# area fraction of the plane that equal discs cover at hexagonal packing, pi / sqrt(12)
_HEXAGONAL_PACKING_DENSITY = 0.9069


class StartSampler:
    """Draws start positions and headings; refuses, at construction, a disc the robots cannot fit."""

    def __init__(self, config: TwinConfig, contract: Contract) -> None:
        self.config = config
        self.contract = contract
        self._check_feasible()

    @property
    def disc_diameter_m(self) -> float:
        return self.config.start_spread_factor * self.contract.body_diameter_m * self.config.n_robots

    def draw(self, seed: int | None) -> tuple[np.ndarray, np.ndarray, int]:
        """``(centres [n, 2], headings [n] unwrapped, candidate positions drawn)`` for ``seed``.

        Raises :class:`SimulationError` if ``max_start_attempts`` candidate positions did not
        give every robot its separation.
        """
        cfg = self.config
        n = cfg.n_robots
        rng = np.random.default_rng(seed)
        radius = self.disc_diameter_m / 2.0
        sep2 = cfg.min_start_separation_m**2
        placed = np.empty((n, 2), dtype=np.float64)
        count = 0
        drawn = 0
        batch = max(32, n)
        while count < n:
            if drawn >= cfg.max_start_attempts:
                raise SimulationError(
                    f"placed only {count} of {n} robots {cfg.min_start_separation_m} m apart in a disc of "
                    f"diameter {2 * radius:.3f} m after {drawn} candidate positions; raise start_spread_factor "
                    f"or max_start_attempts, or lower min_start_separation_m"
                )
            take = min(batch, cfg.max_start_attempts - drawn)
            # uniform in the disc: sqrt on the radius fraction keeps the density even
            rho = radius * np.sqrt(rng.random(take))
            phi = rng.random(take) * _TWO_PI
            candidates = np.column_stack([rho * np.cos(phi), rho * np.sin(phi)])
            drawn += take
            for cand in candidates:
                if count:
                    diff = placed[:count] - cand
                    if np.min(np.einsum("ij,ij->i", diff, diff)) < sep2:
                        continue
                placed[count] = cand
                count += 1
                if count == n:
                    break
        headings = rng.uniform(-math.pi, math.pi, n)
        return placed, headings, drawn

    def _check_feasible(self) -> None:
        cfg = self.config
        d = self.contract.body_diameter_m
        if cfg.min_start_separation_m < d:
            raise ConfigError(
                f"min_start_separation_m={cfg.min_start_separation_m} m is below the body diameter {d} m: "
                "robots would start interpenetrating"
            )
        disc_d = self.disc_diameter_m
        # necessary condition: n separation discs, at hexagonal packing density, fit the enlarged disc
        need = cfg.n_robots * (cfg.min_start_separation_m / 2.0) ** 2
        room = _HEXAGONAL_PACKING_DENSITY * (disc_d / 2.0 + cfg.min_start_separation_m / 2.0) ** 2
        if cfg.min_start_separation_m > disc_d or need > room:
            raise ConfigError(
                f"{cfg.n_robots} robots {cfg.min_start_separation_m} m apart cannot fit a start disc of diameter "
                f"{disc_d:.3f} m (start_spread_factor={cfg.start_spread_factor}); "
                "raise start_spread_factor or lower min_start_separation_m"
            )

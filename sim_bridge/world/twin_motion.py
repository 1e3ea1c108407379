"""Differential-drive kinematics of the twin's robots (used by :class:`sim_bridge.world.twin.Twin`).

The motion model departs from the thesis, which ran V-REP's full rigid-body dynamics of the
e-puck model:

* Each control tick of ``tau_s`` a robot follows differential-drive kinematics from its
  command ``(v_mps, w_radps)``, integrated exactly over the tick (the unicycle arc; a straight
  line when ``w == 0``).  There is no inertia, wheel slip, motor lag or friction: a command
  acts at once and for the whole tick.
* Wheel surface speeds ``v -+ w * axle/2`` are clipped, each wheel on its own as the e-puck
  firmware clamps each motor, to ``max_wheel_speed_rev_per_s`` wheel revolutions per second
  (e-puck: 1000 steps/s on a 1000-step/rev motor, i.e. ``pi * 0.041 m = 0.129 m/s``).
  Contract v1's actions (at most 40 mm/s, or 26.5 mm/s per wheel when rotating) are never
  clipped.

Collisions are not handled here: the twin undoes blocked moves after integrating them.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.contract import Contract

__all__ = ["DifferentialDrive", "wrap_pi"]

_TWO_PI = 2.0 * math.pi


def wrap_pi(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi) (the modulo can round up to exactly pi)."""
    wrapped = np.mod(angle + math.pi, _TWO_PI) - math.pi
    return np.where(wrapped >= math.pi, wrapped - _TWO_PI, wrapped)


class DifferentialDrive:
    """Turns commands into new poses: the contract's action table, wheel limits and unicycle arcs."""

    def __init__(self, contract: Contract, max_wheel_speed_rev_per_s: float) -> None:
        self.contract = contract
        self.max_wheel_speed_mps = math.pi * contract.wheel_diameter_m * max_wheel_speed_rev_per_s
        table = np.asarray(contract.action_table, dtype=np.float64)
        self._action_v = table[:, 0].copy()
        self._action_w = table[:, 1].copy()

    def velocities_of(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v_mps, w_radps)`` [n] of valid contract action indices ``actions`` [n]."""
        idx = actions.astype(np.intp)
        return self._action_v[idx], self._action_w[idx]

    def integrate(self, poses: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Poses [n, 3] after one tick of exact unicycle arcs, with per-wheel speed limits."""
        c = self.contract
        half_axle = c.axle_length_m / 2.0
        vmax = self.max_wheel_speed_mps
        left = np.clip(v - w * half_axle, -vmax, vmax)
        right = np.clip(v + w * half_axle, -vmax, vmax)
        v_eff = 0.5 * (left + right)
        turn = (right - left) / c.axle_length_m * c.tau_s
        # chord of the arc: v tau sin(turn/2)/(turn/2), along the mean heading;
        # np.sinc is sin(pi x)/(pi x), finite at turn = 0 (straight line)
        chord = v_eff * c.tau_s * np.sinc(turn / _TWO_PI)
        heading = poses[:, 2] + 0.5 * turn
        out = np.empty_like(poses)
        out[:, 0] = poses[:, 0] + chord * np.cos(heading)
        out[:, 1] = poses[:, 1] + chord * np.sin(heading)
        out[:, 2] = wrap_pi(poses[:, 2] + turn)
        # a robot told to do nothing keeps its pose bit for bit
        idle = (left == 0.0) & (right == 0.0)
        out[idle] = poses[idle]
        return out

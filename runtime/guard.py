"""The safety guard: a seatbelt between any policy and the wheels.

The guard reads only what the policy reads (the contract's newest step block) and
overrides the policy's action with *stop* in two cases:

* **isolated**: no fresh neighbour within ``isolation_distance_m`` (1.5 m) for
  ``isolation_ticks`` consecutive ticks (read from the step block's nearest-neighbour
  distance; beyond the contract's ``distance_scale_m`` of 2 m a neighbour is the absent
  encoding).  A robot that is losing the swarm holds still instead of driving on, so the
  others can find it and it stops well inside the 2 m beyond which nobody can tell how far
  it is (the evaluation's "runaway");
* **obstacle**: the action translates toward something one of its own sensors reads closer
  than ``obstacle_distance_m`` (from the body surface): *forward* when a front sensor
  (within 60 degrees of the heading: ps0, ps1, ps6, ps7) does, *backward* when a rear
  sensor (within 60 degrees of the tail: ps3, ps4) does.  Rotating on the spot is always
  allowed.

The same :class:`SafetyGuard` runs in ``swarm-eval`` (batched over the swarm, on the
environment's step blocks) and in ``swarm-runtime`` (one robot, on the step block it just
built), so a guarded lockstep SIL run equals the guarded in-process run tick for tick.
Both keep one counter per robot: ticks since the last fresh neighbour; :meth:`reset` (a
new episode, a runtime whose window restarts) forgets it.

The guard never *creates* motion: it only turns an action into stop.  It is on by default
on robots (``swarm-runtime --guard off`` to switch it off) and off by default in
``swarm-eval`` (``--guard on``), because the goals of a learned policy are measured on
the policy alone first.  Counts of each override are kept in :attr:`SafetyGuard.counts`
and in the runtime's stats and tick log.

**Rule fallback** (``--guard fallback``, :attr:`GuardConfig.fallback`): while a condition
holds the task's rule (``rule:<task>``, :mod:`runtime.rules`, reading the same window)
acts instead of a stop, and the policy has the wheels back on the first tick it clears:

* *isolated* holds from the ``isolation_ticks``-th tick without a fresh neighbour within
  ``isolation_distance_m`` until the tick one is heard again, whatever the policy chose
  (a policy that holds still 1.8 m from everyone is as lost as one that drives on; the
  rule steers back toward a neighbour it still hears, and stops when it hears nobody);
* *obstacle* holds on a tick the policy's action translates toward a close obstacle.

The rule acted on a robot for :attr:`SafetyGuard.fallback_ticks` ticks (per robot); the
runtime's stats count ``guard_fallback``, the evaluation ``fallback_ticks``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Action, Contract, distances_from_readings
from runtime.errors import ConfigError, UnknownNameError

__all__ = [
    "GuardConfig",
    "SafetyGuard",
    "GUARD_CHOICES",
    "parse_guard",
    "guard_name",
    "REASON_NONE",
    "REASON_ISOLATED",
    "REASON_OBSTACLE",
    "REASON_NAMES",
    "translation_blocked",
]

REASON_NONE = 0
REASON_ISOLATED = 1
REASON_OBSTACLE = 2
REASON_NAMES = ("none", "isolated", "obstacle")

#: the values of ``--guard`` (one home for the CLIs that take it)
GUARD_CHOICES = ("on", "off", "fallback")

#: a sensor counts as "front" (or "rear") when its ray is within this angle of the heading (tail)
_CONE_RAD = math.radians(60.0)


@dataclass(frozen=True)
class GuardConfig:
    """When the guard stops a robot (see the module docstring).

    ``isolation_ticks``: consecutive ticks without a fresh neighbour within
    ``isolation_distance_m`` after which the robot is stopped (3 ticks = 0.6 s: the contract's
    message age limit; a robot drifts at most 3 x 8 mm before it stops).
    ``isolation_distance_m``: at most the contract's ``distance_scale_m`` (2 m); 1.5 m keeps a
    stopped robot half a metre inside it.
    ``obstacle_distance_m``: a forward (backward) action is refused while a front (rear)
    sensor reads an obstacle closer than this to the body surface.
    ``fallback``: while a condition holds the task's rule acts instead of a stop (module docstring).
    """

    isolation_ticks: int = 3
    isolation_distance_m: float = 1.5
    obstacle_distance_m: float = 0.02
    fallback: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.isolation_ticks, bool) or not isinstance(self.isolation_ticks, int) or self.isolation_ticks < 1:
            raise ConfigError(f"guard isolation_ticks must be an integer >= 1; got {self.isolation_ticks!r}")
        if not (isinstance(self.isolation_distance_m, (int, float)) and 0.0 < self.isolation_distance_m < math.inf):
            raise ConfigError(f"guard isolation_distance_m must be a finite number > 0; got {self.isolation_distance_m!r}")
        if not (isinstance(self.obstacle_distance_m, (int, float)) and 0.0 <= self.obstacle_distance_m < math.inf):
            raise ConfigError(f"guard obstacle_distance_m must be a finite number >= 0; got {self.obstacle_distance_m!r}")
        if not isinstance(self.fallback, bool):
            raise ConfigError(f"guard fallback must be true or false; got {self.fallback!r}")


def parse_guard(value: str) -> GuardConfig | None:
    """``--guard on|off|fallback`` -> the default :class:`GuardConfig`, None, or the fallback's."""
    if value == "on":
        return GuardConfig()
    if value == "fallback":
        return GuardConfig(fallback=True)
    if value == "off":
        return None
    raise UnknownNameError(f"--guard must be one of {', '.join(GUARD_CHOICES)}; got {value!r}")


def guard_name(config: GuardConfig | None) -> str:
    """The ``--guard`` value of a config: off, on or fallback (a non-default config is still "on")."""
    if config is None:
        return "off"
    return "fallback" if config.fallback else "on"


@functools.lru_cache(maxsize=16)
def _cone_masks(contract: Contract) -> tuple[np.ndarray, np.ndarray]:
    """(front, rear) sensor masks, computed once per contract (the control loop calls this every tick)."""
    angles = np.asarray(contract.sensor_angles_rad, dtype=np.float64)
    front = np.abs(angles) <= _CONE_RAD + 1e-9
    rear = np.abs(angles) >= math.pi - _CONE_RAD - 1e-9
    return front, rear


def translation_blocked(
    own_readings: np.ndarray, actions: np.ndarray, distance_m: float, contract: Contract = CONTRACT_V1
) -> np.ndarray:
    """[n] bool: the action drives toward an obstacle read closer than ``distance_m``.

    ``own_readings`` [n, n_sensors] normalised readings, ``actions`` [n] action indices.
    """
    front, rear = _cone_masks(contract)
    d = distances_from_readings(own_readings, contract)
    near = d < distance_m
    acts = np.asarray(actions)
    return ((acts == Action.FORWARD) & near[:, front].any(axis=1)) | ((acts == Action.BACKWARD) & near[:, rear].any(axis=1))


class SafetyGuard:
    """One counter per robot and the two override rules (see the module docstring).

    ``task``: whose rule acts with ``config.fallback`` (required then; ``rule`` instead gives
    the rule policy itself, anything with ``act_batch(windows)``).
    """

    def __init__(self, n_robots: int, config: GuardConfig = GuardConfig(), contract: Contract = CONTRACT_V1, *,
                 task: str | None = None, rule: Any = None) -> None:
        self.config = config
        self.contract = contract
        self._alone_ticks = np.zeros(n_robots, dtype=np.int64)
        self.counts = {name: 0 for name in REASON_NAMES[1:]}
        self.fallback_ticks = np.zeros(n_robots, dtype=np.int64)
        self.rule = None
        if config.fallback:
            if rule is None:
                from runtime.rules import RULE_PREFIX, load_rule, rule_names  # rules import this module

                if not task:
                    raise ConfigError(f"--guard fallback needs the policy's task for its rule ({', '.join(rule_names())})")
                rule = load_rule(f"{RULE_PREFIX}{task}", contract)
            self.rule = rule
        if config.isolation_distance_m > contract.distance_scale_m:
            raise ConfigError(
                f"guard isolation_distance_m {config.isolation_distance_m} m exceeds the contract's distance_scale_m "
                f"{contract.distance_scale_m} m: the policy's input cannot tell distances beyond it"
            )
        slices = contract.feature_slices()
        self._own = slices["own_readings"]
        self._nearest_distance = slices["neighbour1_distance"].start
        # the step block holds min(d, scale) / scale; compare in that unit
        self._touch_below = config.isolation_distance_m / contract.distance_scale_m

    @property
    def n_robots(self) -> int:
        return self._alone_ticks.shape[0]

    @property
    def fallback(self) -> bool:
        return self.rule is not None

    def reset(self, rows: np.ndarray | None = None) -> None:
        """Forget the isolation counters (all robots, or ``rows``); :attr:`fallback_ticks` keep counting."""
        if rows is None:
            self._alone_ticks[:] = 0
        else:
            self._alone_ticks[rows] = 0

    def filter(self, step_features: np.ndarray, actions: np.ndarray, windows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(actions [n], reasons [n]) for the newest step blocks ``[n, F]`` and the policy's ``actions`` [n].

        Call it once per tick per robot, with the block the action was chosen on: it advances
        the isolation counters.  ``reasons`` holds ``REASON_*`` codes (0 = not overridden; with
        the fallback: the rule did not act).  ``windows`` [n, K, F]: the windows the policy read,
        for the fallback's rule (which reads only their newest block: without them it reads
        ``step_features``).
        """
        step = np.asarray(step_features, dtype=np.float32)
        acts = np.asarray(actions, dtype=np.int64)
        n = self.n_robots
        if step.shape != (n, self.contract.features_per_step) or acts.shape != (n,):
            raise ConfigError(
                f"guard needs step features [{n}, {self.contract.features_per_step}] and actions [{n}]; "
                f"got {step.shape} and {acts.shape}"
            )
        in_touch = step[:, self._nearest_distance] < np.float32(self._touch_below)
        self._alone_ticks = np.where(in_touch, 0, self._alone_ticks + 1)
        isolated = self._alone_ticks >= self.config.isolation_ticks
        blocked = translation_blocked(step[:, self._own], acts, self.config.obstacle_distance_m, self.contract)
        if self.rule is not None:
            return self._fall_back(self.rule, step, acts, isolated, blocked, windows)
        moving = acts != Action.STOP
        reasons = np.where(isolated & moving, REASON_ISOLATED, np.where(blocked, REASON_OBSTACLE, REASON_NONE))
        overridden = reasons != REASON_NONE
        if overridden.any():
            self.counts["isolated"] += int((reasons == REASON_ISOLATED).sum())
            self.counts["obstacle"] += int((reasons == REASON_OBSTACLE).sum())
        return np.where(overridden, Action.STOP, acts).astype(np.int64), reasons

    def _fall_back(self, rule: Any, step: np.ndarray, acts: np.ndarray, isolated: np.ndarray, blocked: np.ndarray,
                   windows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The rule's action where a condition holds, the policy's elsewhere."""
        reasons = np.where(isolated, REASON_ISOLATED, np.where(blocked, REASON_OBSTACLE, REASON_NONE))
        acting = reasons != REASON_NONE
        if not acting.any():
            return acts, reasons
        if windows is None:  # the rule reads only the newest block
            windows = np.broadcast_to(step[:, None, :], (step.shape[0], *self.contract.window_shape))
        rows = np.nonzero(acting)[0]
        out = acts.copy()
        out[rows] = np.asarray(rule.act_batch(np.asarray(windows, dtype=np.float32)[rows]), dtype=np.int64)
        self.fallback_ticks[rows] += 1
        self.counts["isolated"] += int((reasons == REASON_ISOLATED).sum())
        self.counts["obstacle"] += int((reasons == REASON_OBSTACLE).sum())
        return out, reasons

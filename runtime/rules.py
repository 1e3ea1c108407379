"""Hand-written rule policies: the bar every learned policy must clear, and a fallback.

The thesis' future work names reactive / virtual-physics controllers as the comparison a
learned swarm behaviour needs.  These are such controllers, one per built-in task, written
against the same contract as the learned policies: the same window ``[4, 33]`` in (only
its newest step block is read), the same 5 actions out, pure numpy (a robot runs them
without torch or onnxruntime).  Everywhere a model file is accepted, a rule name is too::

    swarm-eval    --model rule:dispersion
    swarm-runtime --robot-id 3 --model rule:chain
    swarm-sil     --task aggregation --model rule:aggregation
    swarm-eval    --model "rule:dispersion:spacing_m=0.3,tolerance_m=0.005"

Every rule is "pick a target point from the two nearest neighbours, then steer to it":

* the neighbours' positions come from the step block's distance and bearing (body frame,
  x forward); a neighbour block equal to the absent encoding is nobody.  Nobody heard ->
  stop;
* :func:`steer` turns a target into an action: stop within ``tolerance_m`` of it; forward
  (backward) when it lies within ``cone_deg`` of the heading (the tail); otherwise rotate
  the nearer of nose or tail toward it.  A translation toward an obstacle read closer than
  ``obstacle_distance_m`` becomes stop (the safety guard's own test,
  :func:`runtime.guard.translation_blocked`).

Targets, per task (``p1``, ``p2`` the nearest and second nearest neighbour):

* **dispersion**: the point ``spacing_m`` (0.35 m, the task's l) from ``p1`` on the line
  from ``p1`` through me, so the nearest neighbour ends at the task's distance;
* **chain**: between two neighbours (both closer to me than to each other): on the segment
  ``p1 p2``, ``spacing_m`` (0.28 m) from ``p1`` (the midpoint if the segment is shorter than
  twice that); at the end of a chain: ``spacing_m`` beyond ``p1`` on the line ``p2 p1``, so
  both neighbours lie on one side in a line; one neighbour: as dispersion;
* **aggregation**: the midpoint of the two nearest neighbours (or ``p1``), stop once every
  neighbour heard is within ``stop_distance_m`` (0.10 m between centres);
* **square lattice** (a virtual-physics spring pair): the nearer of the two points
  ``spacing_m`` (0.28 m) from both nearest neighbours (where their circles cross; the
  midpoint when they are more than two spacings apart); one neighbour: as dispersion.
  Springs to the two nearest cannot tell a square from a triangle (tried: the corners of
  a square through ``p1`` and ``p2`` chase each other off; see models/README.md).

Parameters are frozen dataclasses, settable from the name (``rule:<task>:key=value,...``);
:func:`rule_names` lists the rules, :func:`load_rule` builds one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from runtime.contract import CONTRACT_V1, Action, Contract
from runtime.errors import ConfigError, UnknownNameError, check_known_keys
from runtime.guard import translation_blocked

__all__ = [
    "RULE_PREFIX",
    "SteerParams",
    "DispersionRule",
    "ChainRule",
    "AggregationRule",
    "SquareLatticeRule",
    "RulePolicy",
    "is_rule_spec",
    "load_rule",
    "rule_names",
    "steer",
    "neighbour_positions",
]

#: a ``--model`` value that starts with this names a rule policy, not a file
RULE_PREFIX = "rule:"


# ---- parameters ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SteerParams:
    """How every rule drives to its target point."""

    tolerance_m: float = 0.01  # stop within this distance of the target
    cone_deg: float = 20.0  # translate when the target is this close to the nose (or tail)
    obstacle_distance_m: float = 0.02  # never translate toward a reading closer than this

    def check(self) -> None:
        for name in ("tolerance_m", "cone_deg", "obstacle_distance_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"rule parameter {name} must be a finite number >= 0; got {value!r}")
        if not 0.0 < self.cone_deg < 90.0:
            raise ConfigError(f"rule parameter cone_deg must be in (0, 90); got {self.cone_deg}")


@dataclass(frozen=True)
class DispersionRule(SteerParams):
    spacing_m: float = 0.35  # the task's l (eq. 5.4)


@dataclass(frozen=True)
class ChainRule(SteerParams):
    spacing_m: float = 0.28  # the task's l (eq. 5.22)


@dataclass(frozen=True)
class AggregationRule(SteerParams):
    stop_distance_m: float = 0.10  # centre to centre: stop once every neighbour heard is this close


@dataclass(frozen=True)
class SquareLatticeRule(SteerParams):
    spacing_m: float = 0.28  # the task's side l (eqs. 5.7-5.13)


# ---- geometry from the step block ------------------------------------------------------------------
def neighbour_positions(step: np.ndarray, contract: Contract = CONTRACT_V1) -> tuple[np.ndarray, np.ndarray]:
    """(positions [n, k, 2] in my body frame (m), present [n, k]) of the k neighbour blocks.

    A block equal to the contract's absent encoding (readings 0, distance 1, bearing 0) is
    nobody; a fresh neighbour beyond ``distance_scale_m`` is placed at that distance on its
    bearing (the contract cannot say more).
    """
    c = contract
    s = c.feature_slices()
    n = step.shape[0]
    pos = np.zeros((n, c.n_neighbours, 2))
    present = np.zeros((n, c.n_neighbours), dtype=bool)
    for j in range(c.n_neighbours):
        reads = step[:, s[f"neighbour{j + 1}_readings"]]
        dist_f = step[:, s[f"neighbour{j + 1}_distance"].start].astype(np.float64)
        bear_f = step[:, s[f"neighbour{j + 1}_bearing"].start].astype(np.float64)
        absent = (dist_f == c.absent_neighbour_distance) & (bear_f == c.absent_neighbour_bearing) & (reads == 0).all(axis=1)
        d = dist_f * c.distance_scale_m
        b = bear_f * math.pi
        pos[:, j, 0] = d * np.cos(b)
        pos[:, j, 1] = d * np.sin(b)
        present[:, j] = ~absent
    return pos, present


def steer(target: np.ndarray, stop: np.ndarray, own_readings: np.ndarray, params: SteerParams, contract: Contract = CONTRACT_V1) -> np.ndarray:
    """Actions [n] that drive each robot to ``target`` [n, 2] (body frame), stop where ``stop`` [n]."""
    dist = np.hypot(target[:, 0], target[:, 1])
    bearing = np.arctan2(target[:, 1], target[:, 0])  # (-pi, pi], 0 = straight ahead
    cone = math.radians(params.cone_deg)
    ahead = np.abs(bearing) <= cone
    behind = np.abs(bearing) >= math.pi - cone
    # turn the nearer end toward the target: nose when it is in front, tail when behind
    nose_first = np.abs(bearing) < math.pi / 2
    turn_ccw = np.where(nose_first, bearing > 0, bearing < 0)
    actions = np.where(turn_ccw, Action.ROTATE_CCW, Action.ROTATE_CW)
    actions = np.where(ahead, Action.FORWARD, np.where(behind, Action.BACKWARD, actions))
    actions = np.where(stop | (dist <= params.tolerance_m), Action.STOP, actions).astype(np.int64)
    blocked = translation_blocked(own_readings, actions, params.obstacle_distance_m, contract)
    return np.where(blocked, Action.STOP, actions).astype(np.int64)


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.hypot(v[..., 0], v[..., 1])
    return v / np.maximum(norm, 1e-9)[..., None], norm


def _keep_spacing(p1: np.ndarray, spacing_m: float) -> np.ndarray:
    """The point ``spacing_m`` from ``p1`` on the line from ``p1`` through me (the origin)."""
    away, _ = _unit(-p1)
    return p1 + spacing_m * away


def _nearest_candidate(candidates: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per robot, the valid candidate [n, c, 2] nearest to me."""
    dist = np.where(valid, np.hypot(candidates[..., 0], candidates[..., 1]), np.inf)
    pick = np.argmin(dist, axis=1)
    return candidates[np.arange(candidates.shape[0]), pick]


# ---- the targets ---------------------------------------------------------------------------------------
def _dispersion_targets(p: np.ndarray, present: np.ndarray, params: DispersionRule) -> tuple[np.ndarray, np.ndarray]:
    return _keep_spacing(p[:, 0], params.spacing_m), ~present[:, 0]


def _chain_targets(p: np.ndarray, present: np.ndarray, params: ChainRule) -> tuple[np.ndarray, np.ndarray]:
    p1, p2 = p[:, 0], p[:, 1]
    l = params.spacing_m
    d1 = np.hypot(p1[:, 0], p1[:, 1])
    d2 = np.hypot(p2[:, 0], p2[:, 1])
    u12, d12 = _unit(p2 - p1)
    between = (d1 < d12) & (d2 < d12)
    inside = np.where((d12 >= 2 * l)[:, None], p1 + l * u12, 0.5 * (p1 + p2))
    end = p1 - l * u12
    two = np.where(between[:, None], inside, end)
    target = np.where(present[:, 1][:, None], two, _keep_spacing(p1, l))
    return target, ~present[:, 0]


def _aggregation_targets(p: np.ndarray, present: np.ndarray, params: AggregationRule) -> tuple[np.ndarray, np.ndarray]:
    p1, p2 = p[:, 0], p[:, 1]
    target = np.where(present[:, 1][:, None], 0.5 * (p1 + p2), p1)
    dist = np.hypot(p[..., 0], p[..., 1])
    close = np.where(present, dist <= params.stop_distance_m, True).all(axis=1)
    return target, ~present[:, 0] | close


def _square_lattice_targets(p: np.ndarray, present: np.ndarray, params: SquareLatticeRule) -> tuple[np.ndarray, np.ndarray]:
    p1, p2 = p[:, 0], p[:, 1]
    l = params.spacing_m
    u, d12 = _unit(p2 - p1)
    perp = np.stack([-u[:, 1], u[:, 0]], axis=1)
    # the two points spacing_m from both neighbours (their circles' intersections); the
    # midpoint when the neighbours are more than two spacings apart
    h = np.sqrt(np.maximum(l * l - (0.5 * d12) ** 2, 0.0))[:, None]
    mid = 0.5 * (p1 + p2)
    two = _nearest_candidate(np.stack([mid + h * perp, mid - h * perp], axis=1), np.ones((p.shape[0], 2), dtype=bool))
    target = np.where(present[:, 1][:, None], two, _keep_spacing(p1, l))
    return target, ~present[:, 0]


_TargetFn = Callable[[np.ndarray, np.ndarray, Any], tuple[np.ndarray, np.ndarray]]

#: task name -> (parameters class, target function); the registry of rules
_RULES: dict[str, tuple[type, _TargetFn]] = {
    "dispersion": (DispersionRule, _dispersion_targets),
    "chain": (ChainRule, _chain_targets),
    "aggregation": (AggregationRule, _aggregation_targets),
    "square_lattice": (SquareLatticeRule, _square_lattice_targets),
}


def rule_names() -> tuple[str, ...]:
    """The rules, as ``--model`` values."""
    return tuple(f"{RULE_PREFIX}{name}" for name in sorted(_RULES))


def is_rule_spec(value: object) -> bool:
    return isinstance(value, str) and value.startswith(RULE_PREFIX)


class RulePolicy:
    """A rule as a policy: ``act(window)``, ``act_batch(windows)``; see the module docstring."""

    def __init__(self, task: str, params: SteerParams, target_fn: _TargetFn, contract: Contract = CONTRACT_V1) -> None:
        params.check()
        self.task = task
        self.params = params
        self.contract = contract
        self._target_fn = target_fn
        self._own = contract.feature_slices()["own_readings"]
        # what the runtime logs and eval JSON records in place of a model path and its fingerprint
        self.path = spec_of(task, params)
        self.contract_fingerprint = contract.fingerprint()

    def act_batch(self, windows: np.ndarray) -> np.ndarray:
        """Actions [B] for windows [B, 4, 33] (only the newest step is read)."""
        w = np.asarray(windows, dtype=np.float32)
        if w.ndim != 3 or w.shape[1:] != self.contract.window_shape:
            raise ConfigError(f"windows must be [batch, {self.contract.history_k}, {self.contract.features_per_step}]; got {w.shape}")
        step = w[:, -1]
        positions, present = neighbour_positions(step, self.contract)
        target, stop = self._target_fn(positions, present, self.params)
        return steer(target, stop, step[:, self._own], self.params, self.contract)

    def act(self, window: np.ndarray) -> int:
        w = np.asarray(window, dtype=np.float32)
        return int(self.act_batch(w[None] if w.ndim == 2 else w)[0])

    requires: tuple[str, ...] = ()  # numpy only

    def describe(self) -> dict[str, Any]:
        """What a table records of this rule (``runtime.policies.Policy``)."""
        return {"path": self.path, "task": self.task, "format": "rule", "params": dataclasses.asdict(self.params)}


def spec_of(task: str, params: SteerParams) -> str:
    """The ``rule:`` name that rebuilds ``params`` (defaults left out)."""
    default = type(params)()
    changed = [f"{f.name}={getattr(params, f.name)}" for f in dataclasses.fields(params) if getattr(params, f.name) != getattr(default, f.name)]
    return f"{RULE_PREFIX}{task}" + (":" + ",".join(changed) if changed else "")


def load_rule(spec: str, contract: Contract = CONTRACT_V1) -> RulePolicy:
    """``rule:<task>[:key=value,...]`` -> a :class:`RulePolicy`; a bad name is a one-line error."""
    if not is_rule_spec(spec):
        raise UnknownNameError(f"{spec!r} is not a rule name; rules: {', '.join(rule_names())}")
    name, _, settings = spec[len(RULE_PREFIX):].partition(":")
    if name not in _RULES:
        raise UnknownNameError(f"unknown rule {spec!r}; rules: {', '.join(rule_names())}")
    params_cls, target_fn = _RULES[name]
    values: dict[str, float] = {}
    if settings:
        for item in settings.split(","):
            key, eq, text = item.partition("=")
            key = key.strip()
            if not eq or not key:
                raise ConfigError(f"rule parameters look like {RULE_PREFIX}{name}:key=value,key=value; got {item!r}")
            try:
                values[key] = float(text)
            except ValueError:
                raise ConfigError(f"rule parameter {key} must be a number; got {text!r}") from None
    check_known_keys(values, [f.name for f in dataclasses.fields(params_cls)], f"rule {name}")
    return RulePolicy(name, params_cls(**values), target_fn, contract)

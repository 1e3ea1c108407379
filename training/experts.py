"""Experts a student policy learns from (``swarm-train --expert``).

An expert labels every robot of a swarm with the action it would take now.  Two kinds:

* **centralised** (``--expert global``): it reads the twin's ground truth -- every robot's pose --
  which no robot has.  Each task's expert picks one *target point* per robot from the whole
  swarm and drives to it with the rules' own :func:`runtime.rules.steer` (one home for "turn
  toward, then translate"), with a tighter stop tolerance than the rules' (5 mm, under one
  8 mm forward tick), so its resting error is below the rule's:

  - dispersion: per robot, the candidate point ``l`` from some other robot (on the circle of
    radius ``l`` about it, ten directions), or where it is, with the least own ``D_i`` plus the increase it
    causes in everyone else's (others held still), plus a small travel cost.  A lookahead in
    target space, informed by every robot, not the two nearest heard;
  - chain: ``n`` line slots ``l`` apart through the swarm's centroid along its principal axis;
    robots go to slots by an optimal assignment (``scipy.optimize.linear_sum_assignment``, least
    total squared distance), then the line is refitted robustly (:func:`_fit_template`);
  - square lattice: the task's ``rows x cols`` lattice of side ``l`` centred on the centroid, at
    the rotation (5 degree steps) whose optimal assignment costs least, refitted likewise;
  - aggregation: toward the swarm's centroid; stop once a step toward it no longer lowers the
    global discrepancy (the packing density is right) or the nose is against a robot.

* **a rule** (``--expert rule`` or ``rule:<task>[:key=value]``): :mod:`runtime.rules`, reading the
  same window the student reads.  A student can learn it exactly; it is the baseline teacher.

:func:`load_expert` builds one from its name and refuses, in one line, an unknown name or an
expert of another task.  :class:`Expert` is what the trainer (and any other learner) calls:
``expert.actions(env, obs)`` -> actions [n], deterministic (no random draw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

from runtime.contract import CONTRACT_V1, Action, Contract
from runtime.errors import ConfigError, UnknownNameError
from runtime.rules import RULE_PREFIX, RulePolicy, SteerParams, is_rule_spec, load_rule, steer
from sim_bridge.world.tasks import TaskSpec, get_task, lattice_shape

__all__ = [
    "Expert",
    "GlobalExpert",
    "RuleExpert",
    "ExpertPolicy",
    "is_expert_spec",
    "GLOBAL_PREFIX",
    "expert_names",
    "load_expert",
    "global_targets",
]

#: ``--expert global`` (this run's task) or ``global:<task>``: the centralised expert
GLOBAL_PREFIX = "global"

#: How the centralised experts drive: the rules' steering with a 5 mm stop tolerance
#: (a forward tick moves 8 mm, so 5 mm is always reachable and rests closer than the rule's 1 cm).
EXPERT_STEER = SteerParams(tolerance_m=0.005)


class Expert(Protocol):
    """What a learner asks an expert: one action per robot for the swarm's current state."""

    name: str  # the --expert value that rebuilds it
    task: str

    def actions(self, env, obs: np.ndarray) -> np.ndarray:
        """Actions [n] (int64) for the robots of ``env`` (a SwarmEnv) whose windows are ``obs`` [n, K, F]."""
        ...


# ---- target points from the ground truth ---------------------------------------------------------
@dataclass(frozen=True)
class TargetPlan:
    """World-frame target per robot [n, 2] and robots that should hold still [n]."""

    target: np.ndarray
    stop: np.ndarray


def _dispersion_plan(pos: np.ndarray, task: TaskSpec, travel_weight_per_m: float = 10.0,
                     turns_deg: tuple[float, ...] = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 135.0, -135.0, 180.0)) -> TargetPlan:
    """Per robot: the candidate point with the least own discrepancy plus the harm it does.

    Candidates: on the circle of radius ``l`` about each other robot, at ``turns_deg`` from the
    line from that robot through me (0: straight out), and where I am.  Cost of a candidate,
    others held where they are: my ``D_i`` there, plus every other robot's *increase* of ``D_j``
    (no credit for fixing someone else, who fixes itself: with credit every robot of a finished
    pair would run to a straggler at once), plus a travel cost.
    """
    n = pos.shape[0]
    l = task.params.target_distance_m
    away = pos[:, None, :] - pos[None, :, :]  # [i, j, 2]  p_i - p_j
    dist = np.hypot(away[..., 0], away[..., 1])  # [i, j]
    # coincident robots have no "away" direction: take +x (deterministic)
    unit = np.where(dist[..., None] > 1e-9, away / np.maximum(dist, 1e-9)[..., None], np.array([1.0, 0.0]))
    turns = np.deg2rad(np.asarray(turns_deg))  # [T]
    c, s = np.cos(turns), np.sin(turns)
    rotated = np.stack([c * unit[..., None, 0] - s * unit[..., None, 1],
                        s * unit[..., None, 0] + c * unit[..., None, 1]], axis=-1)  # [i, j, T, 2]
    cand = (pos[None, :, None, :] + l * rotated).reshape(n, n * turns.size, 2)  # [i, C, 2]
    own_slot = np.arange(n) * turns.size  # candidate (j = i, turn 0) of robot i: becomes "stay"
    idx = np.arange(n)
    cand[idx, own_slot] = pos
    m = cand.shape[1]
    configs = np.broadcast_to(pos, (n, m, n, 2)).copy()  # [i, C, robots, 2]
    configs[idx, :, idx] = cand  # robot i placed at its candidate
    d = task.discrepancy_batch(configs.reshape(n * m, n, 2)).reshape(n, m, n)  # [i, C, k] D_k
    now = task.discrepancy(pos)  # [n]
    own = d[idx, :, idx]  # [i, C]
    harm = np.maximum(d - now[None, None, :], 0.0)  # [i, C, k]
    harm[idx, :, idx] = 0.0
    travel = np.hypot(*(cand - pos[:, None, :]).transpose(2, 0, 1))  # [i, C]
    cost = own + harm.sum(axis=2) + travel_weight_per_m * travel
    cost[idx, own_slot] -= 1e-9  # a tie (a candidate where I already am) is staying
    pick = np.argmin(cost, axis=1)
    return TargetPlan(cand[idx, pick], pick == own_slot)


def _assigned(slots: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, float]:
    """(slot index of each robot [n], total squared distance) of the optimal assignment."""
    cost = ((pos[:, None, :] - slots[None, :, :]) ** 2).sum(axis=2)  # [robot, slot]
    robots, slot_of = linear_sum_assignment(cost)
    return slot_of[np.argsort(robots)], float(cost[robots, slot_of].sum())


def _fit_template(template: np.ndarray, pos: np.ndarray, angles: np.ndarray, rounds: int = 8) -> np.ndarray:
    """Slots [n, 2] of ``template`` (a formation about the origin) fitted to ``pos``, one per robot.

    First the template is centred on the centroid at each of ``angles``, robots go to slots by
    the optimal assignment and the cheapest angle wins.  Then a robust refit: a few rounds of
    weighted 2-D Kabsch (rotation and translation) with weights 1 / distance to the slot (an
    iteratively reweighted fit of the *sum of distances*), re-assigning each round.  A least
    squares fit would move every slot by 1/n of one robot's error; this one leaves the slots of
    robots already in place where they are, so only the robot that is off moves.
    """
    centroid = pos.mean(axis=0)
    best_cost, slot_of, slots = np.inf, None, None
    for angle in angles:
        c, s = math.cos(angle), math.sin(angle)
        trial = template @ np.array([[c, s], [-s, c]]) + centroid
        assignment, cost = _assigned(trial, pos)
        if cost < best_cost - 1e-12:
            best_cost, slot_of, slots = cost, assignment, trial
    assert slot_of is not None and slots is not None
    for _ in range(rounds):
        mine = template[slot_of]  # [n, 2] the template point of each robot
        w = 1.0 / np.maximum(np.hypot(*(pos - slots[slot_of]).T), 1e-3)  # [n]
        w = w / w.sum()
        mean_t, mean_p = w @ mine, w @ pos
        h = (mine - mean_t).T @ ((pos - mean_p) * w[:, None])  # [2, 2] weighted cross-covariance
        angle = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        c, s = math.cos(angle), math.sin(angle)
        slots = (template - mean_t) @ np.array([[c, s], [-s, c]]) + mean_p
        slot_of, _ = _assigned(slots, pos)
    return slots[slot_of]


def _principal_angle(pos: np.ndarray) -> float:
    spread = pos - pos.mean(axis=0)
    cov = spread.T @ spread
    return 0.5 * math.atan2(2.0 * cov[0, 1], cov[0, 0] - cov[1, 1])


def _chain_plan(pos: np.ndarray, task: TaskSpec) -> TargetPlan:
    n = pos.shape[0]
    offsets = (np.arange(n) - (n - 1) / 2.0) * task.params.spacing_m  # [n] along the line
    template = np.stack([offsets, np.zeros(n)], axis=1)
    target = _fit_template(template, pos, np.array([_principal_angle(pos)]))
    return TargetPlan(target, np.zeros(n, dtype=bool))


def _square_lattice_plan(pos: np.ndarray, task: TaskSpec, step_deg: float = 5.0) -> TargetPlan:
    n = pos.shape[0]
    shape = lattice_shape(n)
    if shape is None:
        task.validate_robot_count(n)  # raises with the task's own reason
    rows, cols = shape  # type: ignore[misc]
    gy, gx = np.meshgrid(np.arange(rows) - (rows - 1) / 2.0, np.arange(cols) - (cols - 1) / 2.0, indexing="ij")
    template = np.stack([gx.ravel(), gy.ravel()], axis=1) * task.params.side_m  # [n, 2] about the centre
    # the lattice repeats every 180 degrees
    target = _fit_template(template, pos, np.deg2rad(np.arange(0.0, 180.0, step_deg)))
    return TargetPlan(target, np.zeros(n, dtype=bool))


def _aggregation_plan(pos: np.ndarray, task: TaskSpec, step_m: float) -> TargetPlan:
    n = pos.shape[0]
    # the packing density with every robot counted (x = 100 m instead of the 0.5 m sensor range):
    # with 0.5 m it only changes when a robot crosses a 0.5 m circle, so far robots would stop
    # (the aggregation fast preset's reward reads it so too); within 0.5 m the two are equal
    task = task.with_params(sensing_range_m=100.0)
    centroid = pos.mean(axis=0)
    toward = centroid - pos
    dist = np.hypot(toward[:, 0], toward[:, 1])
    moved = pos + toward / np.maximum(dist, 1e-9)[:, None] * np.minimum(dist, step_m)[:, None]
    now = task.discrepancy(pos).sum()
    # global D_T after robot i alone steps toward the centre, for every i at once
    configs = np.broadcast_to(pos, (n, n, 2)).copy()
    configs[np.arange(n), np.arange(n)] = moved
    after = task.discrepancy_batch(configs).sum(axis=1)  # [n]
    return TargetPlan(np.broadcast_to(centroid, pos.shape).copy(), after >= now - 1e-9)


PlanFn = Callable[[np.ndarray, TaskSpec], TargetPlan]


def global_targets(task: TaskSpec, positions: np.ndarray, contract: Contract = CONTRACT_V1) -> TargetPlan:
    """The centralised expert's world-frame target per robot for ``positions`` [n, 2]."""
    pos = np.asarray(positions, dtype=np.float64)
    if task.name == "dispersion":
        return _dispersion_plan(pos, task)
    if task.name == "chain":
        return _chain_plan(pos, task)
    if task.name == "square_lattice":
        return _square_lattice_plan(pos, task)
    if task.name == "aggregation":
        return _aggregation_plan(pos, task, step_m=contract.action_table[Action.FORWARD][0] * contract.tau_s)
    raise UnknownNameError(f"no centralised expert for task {task.name!r}; experts exist for: {', '.join(GLOBAL_TASKS)}")


GLOBAL_TASKS = ("aggregation", "chain", "dispersion", "square_lattice")


def _to_body(targets: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """World-frame points [n, 2] in each robot's body frame (x forward, y left)."""
    d = targets - poses[:, :2]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


class GlobalExpert:
    """The centralised expert of one task (see the module docstring)."""

    def __init__(self, task: str, contract: Contract = CONTRACT_V1, steer_params: SteerParams = EXPERT_STEER) -> None:
        if task not in GLOBAL_TASKS:
            raise UnknownNameError(f"no centralised expert for task {task!r}; experts exist for: {', '.join(GLOBAL_TASKS)}")
        self.task = task
        self.name = f"{GLOBAL_PREFIX}:{task}"
        self.contract = contract
        self.steer_params = steer_params
        self._spec = get_task(task)
        self._own = contract.feature_slices()["own_readings"]

    def actions_for(self, poses: np.ndarray, own_readings: np.ndarray) -> np.ndarray:
        """Actions [n] for ground-truth ``poses`` [n, 3] and each robot's own readings [n, 8]."""
        poses = np.asarray(poses, dtype=np.float64)
        plan = global_targets(self._spec, poses[:, :2], self.contract)
        body = _to_body(plan.target, poses)
        return steer(body, plan.stop, np.asarray(own_readings), self.steer_params, self.contract)

    def actions(self, env, obs: np.ndarray) -> np.ndarray:
        return self.actions_for(env.twin.poses, np.asarray(obs)[:, -1, self._own])


class ExpertPolicy:
    """The centralised expert as an evaluation policy (``swarm-eval --model global:<task>``).

    It is no deployable policy -- it reads the twin's ground truth -- but evaluated exactly as the
    learned ones and the rules are, it is the bar an imitating student is measured against.  The
    evaluation binds each test's environment (:meth:`bind_env`) before the first step.
    """

    def __init__(self, task: str, contract: Contract = CONTRACT_V1) -> None:
        self.expert = GlobalExpert(task, contract)
        self.task = task
        self.path = self.expert.name
        self.contract_fingerprint = contract.fingerprint()
        self._env = None

    def bind_env(self, env) -> None:
        self._env = env

    def act_batch(self, windows: np.ndarray) -> np.ndarray:
        if self._env is None:
            raise ConfigError(f"{self.path} reads the twin's ground truth: bind an environment first (bind_env)")
        return self.expert.actions(self._env, windows)


def is_expert_spec(value: object) -> bool:
    """``global:<task>``: a centralised expert named where a model is accepted."""
    return isinstance(value, str) and value.startswith(GLOBAL_PREFIX + ":")


class RuleExpert:
    """A rule policy as an expert: it reads the robot's own window, as the student does."""

    def __init__(self, rule: RulePolicy) -> None:
        self.rule = rule
        self.task = rule.task
        self.name = rule.path

    def actions(self, env, obs: np.ndarray) -> np.ndarray:
        return self.rule.act_batch(obs)


def expert_names(task: str | None = None) -> tuple[str, ...]:
    """The valid ``--expert`` values (for ``task``, or every task's)."""
    tasks = (task,) if task is not None else GLOBAL_TASKS
    return ("global", "rule") + tuple(f"{GLOBAL_PREFIX}:{t}" for t in tasks) + tuple(f"{RULE_PREFIX}{t}" for t in tasks)


def load_expert(spec: str, task: str, contract: Contract = CONTRACT_V1) -> Expert:
    """``global``, ``global:<task>``, ``rule`` or ``rule:<task>[:key=value,...]`` -> an :class:`Expert` for ``task``.

    An unknown name or an expert of another task is a one-line :class:`ConfigError`.
    """
    valid = ", ".join(expert_names(task))
    if not isinstance(spec, str) or not spec:
        raise UnknownNameError(f"--expert needs a name; valid: {valid}")
    if spec == GLOBAL_PREFIX:
        spec = f"{GLOBAL_PREFIX}:{task}"
    elif spec == "rule":
        spec = f"{RULE_PREFIX}{task}"
    if spec.startswith(GLOBAL_PREFIX + ":"):
        of = spec[len(GLOBAL_PREFIX) + 1:]
        if of not in GLOBAL_TASKS:
            raise UnknownNameError(f"unknown expert {spec!r}; valid: {valid}")
        if of != task:
            raise ConfigError(f"expert {spec!r} is the {of} expert; this run trains {task!r} (valid: {valid})")
        return GlobalExpert(task, contract)
    if is_rule_spec(spec):
        rule = load_rule(spec, contract)
        if rule.task != task:
            raise ConfigError(f"expert {spec!r} is the {rule.task} rule; this run trains {task!r} (valid: {valid})")
        return RuleExpert(rule)
    raise UnknownNameError(f"unknown expert {spec!r}; valid: {valid}")

"""Find the tail: which robots make a test's D_T/n, and how each one fails.

The shipped policies are excellent in the median and lose the mean to one or two robots
per bad test (models/README.md).  This module runs the evaluation protocol of
:mod:`training.evaluate` (same tests, same seeds, same figures) with a recorder on every
test, picks out the *tail robots* of each test and gives each one failure class, from
its trajectory and the task's per-robot discrepancy D_i:

* a **tail robot** is a live robot (the fault model did not fail it) that is a runaway
  (:func:`training.evaluate.runaway_robots`) or whose final D_i exceeds both
  ``TAIL_FACTOR`` x the test's median final D_i and the task's floor
  ``TAIL_FLOOR[task]`` (the D_i of a robot ~0.1 m off the task's spacing), or, in
  aggregation, whose nearest robot ended farther than ``AGGREGATION_TAIL_NEAREST_M``
  (centre to centre): the aggregation D_i saturates (every robot of a loose and of a
  tight 9-robot cluster alike scores 69-77), so it cannot single out the robots that
  stopped short of the others.

Classes, the first that applies, on the last ``TAIL_WINDOW_TICKS`` ticks of the test
(``path`` = distance its centre travelled, ``net`` = start-to-end displacement,
``turn`` = summed |heading change|, ``turn_net`` = |net heading change|):

1. **runaway** (driving off): the evaluation's runaway robot (ended > 2 m from everyone);
2. **split**: it ended in a group of >= ``SPLIT_MIN_ROBOTS`` robots that is not the
   largest group, groups being connected at ``SPLIT_LINK_FACTOR`` x the task's spacing;
3. **collision**: it touched another robot at some tick of the span (centres within a
   body diameter, :data:`sim_bridge.world.episode.CONTACT_TOLERANCE_M`);
4. **spinning** (turning on the spot): ``net`` < ``SPIN_MAX_NET_M`` and
   ``turn_net`` >= ``SPIN_MIN_TURN_RAD``;
5. **oscillating**: back and forth, in place or on the spot: ``path`` >= ``OSC_MIN_PATH_M``
   with ``net`` < ``OSC_MAX_NET_FRACTION`` x ``path``, or ``turn`` >= ``SPIN_MIN_TURN_RAD``
   with ``turn_net`` < ``OSC_MAX_NET_FRACTION`` x ``turn``;
6. **stopped short**: over the last ``STILL_TICKS`` ticks (the settle rule's span) it
   travelled less than ``STILL_PATH_M`` and turned less than ``STILL_TURN_RAD``: it came to
   rest where it is wrong;
7. **moving**: none of these (still travelling when the test ended at its step limit).

Each tail robot's record holds what tells *why*: its final window's nearest neighbour
(what it believes) beside the true nearest distance, the policy's Q-values (or action
probabilities; a rule gives none) and the action it chose on that window, and what the
task's rule (``rule:<task>``, which reads the same window) would do on each window of the
span: if the rule moves where the policy holds still, the window carried what was needed.

Whether the window can tell the situation apart: each tail robot's final step block is
compared with the final step blocks of every *well placed* robot (live, not a tail robot,
final D_i at most the task's floor; aggregation: not a tail robot) of the same evaluation, policy and rule alike; the
smallest largest-feature difference over the geometric features (own readings, neighbour
readings, distances and bearings; not the previous action) is its ``twin_distance``.  A
tail robot with a twin closer than ``TWIN_DISTANCE`` sees what a robot that should stop
sees: no policy of this window could treat the two differently.

For the worst ``worst`` tests of each cell (policy x faults x guard x size) it also writes
every robot's trajectory, windows, scores, chosen and executed actions and the rule's
actions (``.npz``) and the tail robots' series as JSON::

    python -m training.tail --model runtime/models/dispersion.onnx --seeds 100-102 --out runs/tail
    swarm-eval --model runtime/models/chain.onnx --seeds 100-102 --tail runs/tail_chain
"""

from __future__ import annotations

import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Action, Contract
from runtime.files import atomic_output, atomic_write_text
from sim_bridge.world.episode import (
    CONTACT_TOLERANCE_M,
    SETTLE_DISTANCE_M,
    SETTLE_TICKS,
)
from sim_bridge.world.tasks import (
    AggregationParams,
    ChainParams,
    DispersionParams,
    SquareLatticeParams,
)

__all__ = [
    "FAILURE_CLASSES",
    "Recorder",
    "TailRobot",
    "classify_robot",
    "format_tail_table",
    "main",
    "run_tail",
    "tail_robots",
]

log = logging.getLogger(__name__)

# ---- thresholds (the one home of every number the classes use) --------------------------------------
#: the span the motion classes look at: the last 25 ticks (5 s) of the test
TAIL_WINDOW_TICKS = 25
#: a tail robot's final D_i is more than this many times the test's median D_i ...
TAIL_FACTOR = 4.0
#: ... and more than the task's floor: dispersion R (0.1 m)^2 = 30; chain R_d (0.1 m)^2 = 10;
#: square lattice R 2 (0.1 m)^2 = 20 (one side 0.1 m off); aggregation 60 (alone: ~85)
TAIL_FLOOR = {"dispersion": 30.0, "chain": 10.0, "square_lattice": 20.0, "aggregation": 60.0}
#: tasks without a floor of their own use this one
TAIL_FLOOR_DEFAULT = 30.0
#: aggregation: a robot whose nearest robot is farther than this (centre to centre; touching is
#: 0.074 m, rule:aggregation stops at 0.10 m) has not joined the cluster
AGGREGATION_TAIL_NEAREST_M = 0.20
#: groups are robots connected at this many times the task's spacing (aggregation: half the sensing range)
SPLIT_LINK_FACTOR = 2.0
SPLIT_MIN_ROBOTS = 2
#: stopped: over the last STILL_TICKS ticks (the settle rule's 10) its centre travelled less than
#: this (the settle rule's 1 cm) ...
STILL_TICKS = SETTLE_TICKS
STILL_PATH_M = SETTLE_DISTANCE_M
#: ... and it turned less than this
STILL_TURN_RAD = 0.2
#: spinning: displaced less than this while turning at least SPIN_MIN_TURN_RAD one way
SPIN_MAX_NET_M = 0.02
SPIN_MIN_TURN_RAD = math.pi / 2
#: oscillating: travelled (turned) at least this far but ended less than this fraction of it away
OSC_MIN_PATH_M = 0.02
OSC_MAX_NET_FRACTION = 0.3

#: a well placed robot's final step block within this (largest normalised feature difference:
#: 0.01 = 2 cm of neighbour distance, 1.8 degrees of bearing) of a tail robot's is its twin
TWIN_DISTANCE = 0.01

#: the classes, in the order they are tested
FAILURE_CLASSES = ("runaway", "split", "collision", "spinning", "oscillating", "stopped", "moving")


def task_spacing_m(task: str) -> float:
    """The distance the task wants between neighbours (aggregation: half its sensing range)."""
    spacing = {
        "dispersion": DispersionParams().target_distance_m,
        "chain": ChainParams().spacing_m,
        "square_lattice": SquareLatticeParams().side_m,
        "aggregation": AggregationParams().sensing_range_m / 2.0,
    }
    return spacing.get(task, DispersionParams().target_distance_m)


def policy_scores(policy: Any, windows: np.ndarray) -> tuple[str, np.ndarray] | None:
    """("q", Q-values [B, 5]) or ("p", action probabilities [B, 5]) of a policy that gives them; None for rules."""
    q_values = getattr(policy, "q_values", None)
    if q_values is not None:
        return "q", np.asarray(q_values(windows), dtype=np.float32)
    probabilities = getattr(policy, "action_probabilities", None)
    if probabilities is not None:
        return "p", np.asarray(probabilities(windows), dtype=np.float32)
    return None


class Recorder:
    """A :class:`training.evaluate.TickObserver` that keeps every tick of one test."""

    def __init__(self, policy: Any, *, keep_scores: bool = True) -> None:
        self.policy = policy
        self.keep_scores = keep_scores
        self.contract: Contract = CONTRACT_V1  # the environment's, from start()
        self.poses: list[np.ndarray] = []
        self.discrepancy: list[np.ndarray] = []
        self.windows: list[np.ndarray] = []
        self.chosen: list[np.ndarray] = []
        self.executed: list[np.ndarray] = []
        self.scores: list[np.ndarray] = []
        self.score_kind: str | None = None
        self.alive: np.ndarray | None = None

    def start(self, env: Any, obs: np.ndarray, info: dict) -> None:
        self.contract = env.contract
        self.poses = [np.asarray(info["poses"], dtype=np.float64).copy()]
        self.discrepancy = [np.asarray(info["discrepancy"], dtype=np.float64).copy()]
        self.alive = np.asarray(info["alive"], dtype=bool).copy()

    def tick(self, t: int, obs: np.ndarray, chosen: np.ndarray, executed: np.ndarray, info: dict) -> None:
        self.windows.append(np.asarray(obs, dtype=np.float32).copy())
        self.chosen.append(np.asarray(chosen, dtype=np.int64).copy())
        self.executed.append(np.asarray(executed, dtype=np.int64).copy())
        self.poses.append(np.asarray(info["poses"], dtype=np.float64).copy())
        self.discrepancy.append(np.asarray(info["discrepancy"], dtype=np.float64).copy())
        self.alive = np.asarray(info["alive"], dtype=bool).copy()
        if self.keep_scores:
            scored = policy_scores(self.policy, obs)
            if scored is not None:
                self.score_kind = scored[0]
                self.scores.append(scored[1])

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything recorded: poses [T+1, n, 3], discrepancy [T+1, n], windows [T, n, K, F], ..."""
        out = {
            "poses": np.asarray(self.poses), "discrepancy": np.asarray(self.discrepancy),
            "windows": np.asarray(self.windows), "chosen": np.asarray(self.chosen), "executed": np.asarray(self.executed),
            "alive": np.asarray(self.alive),
        }
        if self.scores:
            out["scores"] = np.asarray(self.scores)
        return out


@dataclass
class TailRobot:
    """One tail robot of one test, classified (see the module docstring)."""

    policy: str
    faults: str
    guarded: bool | str
    n: int
    run_seed: int
    test: int
    robot: int
    failure: str
    final_discrepancy: float  # D_i at the end
    share_of_test: float  # D_i / D_T at the end
    final_nearest_m: float  # true centre distance to the nearest robot
    window_nearest_m: float | None  # the final window's nearest neighbour (None: nobody heard)
    path_m: float
    net_m: float
    turn_rad: float
    turn_net_rad: float
    touched: bool
    chosen_last: dict[str, int] = field(default_factory=dict)  # action histogram of the span
    rule_moves_fraction: float = 0.0  # share of the span's windows on which the task's rule would move
    final_action: int = 0
    rule_final_action: int = 0
    score_kind: str | None = None
    final_scores: list[float] | None = None
    final_block: list[float] | None = None  # the newest step block of its final window
    twin_distance: float | None = None  # to the nearest well placed robot's final block (None: none to compare)


_ACTION_NAMES = ("stop", "forward", "backward", "ccw", "cw")


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _groups(xy: np.ndarray, link_m: float) -> np.ndarray:
    """[n] group index of each robot: connected components at ``link_m``."""
    n = xy.shape[0]
    near = np.linalg.norm(xy[:, None] - xy[None], axis=2) <= link_m
    label = np.full(n, -1)
    k = 0
    for s in range(n):
        if label[s] >= 0:
            continue
        stack = [s]
        label[s] = k
        while stack:
            i = stack.pop()
            for j in np.nonzero(near[i] & (label < 0))[0]:
                label[j] = k
                stack.append(int(j))
        k += 1
    return label


def classify_robot(poses: np.ndarray, touched: bool, *, runaway: bool, split: bool) -> tuple[str, dict[str, float]]:
    """(class, motion figures) of one robot from its poses [W+1, 3] over the span."""
    steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    path = float(steps.sum())
    dtheta = _wrap(np.diff(poses[:, 2]))
    last_path = float(steps[-STILL_TICKS:].sum())
    last_turn = float(np.abs(dtheta[-STILL_TICKS:]).sum())
    net = float(np.linalg.norm(poses[-1, :2] - poses[0, :2]))
    turn = float(np.abs(dtheta).sum())
    turn_net = float(abs(dtheta.sum()))
    figures = {"path_m": path, "net_m": net, "turn_rad": turn, "turn_net_rad": turn_net}
    if runaway:
        return "runaway", figures
    if split:
        return "split", figures
    if touched:
        return "collision", figures
    if net < SPIN_MAX_NET_M and turn_net >= SPIN_MIN_TURN_RAD:
        return "spinning", figures
    if (path >= OSC_MIN_PATH_M and net < OSC_MAX_NET_FRACTION * path) or (
        turn >= SPIN_MIN_TURN_RAD and turn_net < OSC_MAX_NET_FRACTION * turn
    ):
        return "oscillating", figures
    if last_path < STILL_PATH_M and last_turn < STILL_TURN_RAD:
        return "stopped", figures
    return "moving", figures


def _task_rule(task: str, contract: Contract) -> Any:
    """``rule:<task>``, or None for a registered task without a rule (no counterfactual then)."""
    from runtime.errors import UnknownNameError
    from runtime.rules import load_rule

    try:
        return load_rule(f"rule:{task}", contract)
    except UnknownNameError:
        return None


def _window_nearest_m(window: np.ndarray, contract: Contract) -> float | None:
    from runtime.rules import neighbour_positions

    pos, present = neighbour_positions(window[None, -1], contract)
    if not present[0, 0]:
        return None
    return float(np.hypot(*pos[0, 0]))


def tail_robots(
    task: str, arrays: dict[str, np.ndarray], contract: Contract, *, policy: str, faults: str, guarded: bool | str,
    run_seed: int, test: int, score_kind: str | None = None,
) -> list[TailRobot]:
    """The classified tail robots of one recorded test (see the module docstring)."""
    from training.evaluate import runaway_robots

    poses, disc, windows, chosen = arrays["poses"], arrays["discrepancy"], arrays["windows"], arrays["chosen"]
    alive = np.asarray(arrays["alive"], dtype=bool)
    n = poses.shape[1]
    final = disc[-1]
    live = final[alive]
    median = float(np.median(live)) if live.size else 0.0
    runaway = runaway_robots(poses[0, :, :2], poses[-1, :, :2], alive)
    threshold = max(TAIL_FLOOR.get(task, TAIL_FLOOR_DEFAULT), TAIL_FACTOR * median)
    span = min(TAIL_WINDOW_TICKS, poses.shape[0] - 1)
    groups = _groups(poses[-1, :, :2], SPLIT_LINK_FACTOR * task_spacing_m(task))
    sizes = np.bincount(groups)
    largest = int(np.argmax(sizes))
    # touching over the span: [W+1, n] (centres within a body diameter)
    last = poses[-span - 1:, :, :2]
    gap = np.linalg.norm(last[:, :, None] - last[:, None], axis=3)
    idx = np.arange(n)
    gap[:, idx, idx] = np.inf
    touching = (gap <= contract.body_diameter_m + CONTACT_TOLERANCE_M).any(axis=2)
    true_nearest = gap[-1].min(axis=1)
    apart = true_nearest > AGGREGATION_TAIL_NEAREST_M if task == "aggregation" else np.zeros(n, dtype=bool)
    tail = np.nonzero(alive & ((final > threshold) | runaway | apart))[0]
    if tail.size == 0:
        return []
    rule = _task_rule(task, contract)
    total = float(final.sum())
    scores = arrays.get("scores")
    out = []
    for i in tail.tolist():
        split = groups[i] != largest and sizes[groups[i]] >= SPLIT_MIN_ROBOTS
        cls, figures = classify_robot(poses[-span - 1:, i], bool(touching[:, i].any()), runaway=bool(runaway[i]), split=split)
        span_windows = windows[-span:, i] if windows.shape[0] else np.zeros((0, *contract.window_shape), np.float32)
        rule_actions = rule.act_batch(span_windows) if rule is not None and span_windows.shape[0] else np.zeros(0, np.int64)
        hist = np.bincount(chosen[-span:, i], minlength=contract.n_actions) if chosen.shape[0] else np.zeros(contract.n_actions, int)
        out.append(TailRobot(
            policy=policy, faults=faults, guarded=guarded, n=n, run_seed=run_seed, test=test, robot=i, failure=cls,
            final_discrepancy=float(final[i]), share_of_test=float(final[i] / total) if total > 0 else 0.0,
            final_nearest_m=float(true_nearest[i]),
            window_nearest_m=_window_nearest_m(windows[-1, i], contract) if windows.shape[0] else None,
            touched=bool(touching[:, i].any()),
            chosen_last={_ACTION_NAMES[a]: int(c) for a, c in enumerate(hist) if c},
            rule_moves_fraction=float(np.mean(rule_actions != Action.STOP)) if rule_actions.size else 0.0,
            final_action=int(chosen[-1, i]) if chosen.shape[0] else int(Action.STOP),
            rule_final_action=int(rule_actions[-1]) if rule_actions.size else int(Action.STOP),
            score_kind=score_kind,
            final_scores=[round(float(v), 4) for v in scores[-1, i]] if scores is not None and scores.shape[0] else None,
            final_block=[round(float(v), 6) for v in windows[-1, i, -1]] if windows.shape[0] else None,
            **figures,
        ))
    return out


def _geometric(contract: Contract) -> np.ndarray:
    """Indices of a step block's geometric features (everything but the previous action)."""
    return np.arange(contract.features_per_step - contract.n_actions)


def well_placed_blocks(task: str, arrays: dict[str, np.ndarray], contract: Contract, tail: Sequence[TailRobot]) -> np.ndarray:
    """[k, G] final step blocks (geometric features) of the test's well placed robots."""
    if not arrays["windows"].shape[0]:
        return np.zeros((0, len(_geometric(contract))), np.float32)
    final = arrays["discrepancy"][-1]
    # aggregation's D_i saturates: there "well placed" is "not a tail robot" (in the cluster)
    placed = final <= TAIL_FLOOR.get(task, TAIL_FLOOR_DEFAULT) if task != "aggregation" else np.ones(final.shape, bool)
    good = np.asarray(arrays["alive"], dtype=bool) & placed
    good[[t.robot for t in tail]] = False
    return arrays["windows"][-1, good, -1][:, _geometric(contract)].astype(np.float32)


def add_twin_distances(robots: Sequence[TailRobot], good: np.ndarray, contract: Contract) -> None:
    """Set each tail robot's ``twin_distance`` against the well placed blocks ``good`` [k, G]."""
    geo = _geometric(contract)
    for t in robots:
        if t.final_block is None or not good.shape[0]:
            continue
        mine = np.asarray(t.final_block, dtype=np.float32)[geo]
        t.twin_distance = round(float(np.abs(good - mine).max(axis=1).min()), 6)


# ---- the grid -----------------------------------------------------------------------------------------
def _tail_unit(unit: tuple) -> tuple[Any, list[TailRobot], np.ndarray]:
    """One test with the recorder: its TestResult, tail robots and well placed blocks (a worker of evaluate_grid)."""
    from training.evaluate import run_test, worker_grid, worker_policy

    label, faults, guard, seed, n, test = unit
    grid = worker_grid()
    policy = worker_policy(label)
    recorder = Recorder(policy)
    result = run_test(policy, grid.eval_config(seed, faults, guard), n, test, observer=recorder)
    result.policy = label
    robots = tail_robots(
        grid.task, recorder.arrays(), recorder.contract, policy=label, faults=faults, guarded=guard,
        run_seed=seed, test=test, score_kind=recorder.score_kind,
    )
    return result, robots, well_placed_blocks(grid.task, recorder.arrays(), recorder.contract, robots)


def _worst_unit(unit: tuple) -> tuple[Any, dict[str, np.ndarray], str | None, Contract]:
    """One test again, recorded in full (the worst tests' files)."""
    from training.evaluate import run_test, worker_grid, worker_policy

    label, faults, guard, seed, n, test = unit
    grid = worker_grid()
    policy = worker_policy(label)
    recorder = Recorder(policy)
    result = run_test(policy, grid.eval_config(seed, faults, guard), n, test, observer=recorder)
    result.policy = label
    return result, recorder.arrays(), recorder.score_kind, recorder.contract


def run_tail(specs: dict[str, str], grid: Any, *, jobs: int = 1, progress: bool = False) -> tuple[list[Any], list[TailRobot]]:
    """Every test of ``grid`` for each policy of ``specs``, recorded: (TestResults, tail robots).

    The TestResults are :func:`training.evaluate.evaluate_grid`'s, figure for figure.
    """
    from runtime.contract import CONTRACT_V1
    from training.evaluate import evaluate_grid

    triples = evaluate_grid(specs, grid, jobs=jobs, progress=progress, unit_fn=_tail_unit)
    results = [r for r, _, _ in triples]
    robots = [t for _, ts, _ in triples for t in ts]
    good = np.concatenate([g for _, _, g in triples]) if triples else np.zeros((0, 0), np.float32)
    add_twin_distances(robots, good, CONTRACT_V1)
    return results, robots


def worst_units(results: Sequence[Any], worst: int) -> list[tuple]:
    """The ``worst`` tests of each cell (policy, faults, guard, n) by final D_T/n, as grid units."""
    cells: dict[tuple, list[Any]] = {}
    for r in results:
        cells.setdefault((r.policy, r.faults, r.guarded, r.n), []).append(r)
    units = []
    for (label, faults, guard, n), mine in cells.items():
        mine = sorted(mine, key=lambda r: -r.final_discrepancy_per_robot)[:worst]
        units += [(label, faults, guard, r.run_seed, n, r.test) for r in mine]
    return units


def write_worst(specs: dict[str, str], grid: Any, units: list[tuple], out_dir: Path) -> list[str]:
    """Re-run ``units`` recorded in full; write ``<cell>.npz`` (every robot) and ``<cell>.json`` (tail robots)."""
    from training.evaluate import _init_worker, setting_label

    _init_worker(specs, grid.task, grid)  # one process: a handful of tests
    written = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for unit in units:
        result, arrays, kind, contract = _worst_unit(unit)
        label, faults, guard, seed, n, test = unit
        robots = tail_robots(grid.task, arrays, contract, policy=label, faults=faults, guarded=guard, run_seed=seed,
                             test=test, score_kind=kind)
        rule = _task_rule(grid.task, contract)
        if rule is not None:
            T, nr = arrays["chosen"].shape
            flat = arrays["windows"].reshape(T * nr, *contract.window_shape)
            arrays["rule_actions"] = rule.act_batch(flat).reshape(T, nr) if T else np.zeros((0, nr), np.int64)
        stem = f"{grid.task}_{label}_{faults}_guard{setting_label(guard)}_n{n}_seed{seed}_test{test + 1}"
        with atomic_output(out_dir / f"{stem}.npz") as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub types one keyword as bool
        series = []
        for t in robots:
            i = t.robot
            entry = asdict(t)
            entry["trajectory"] = np.round(arrays["poses"][:, i], 4).tolist()
            entry["discrepancy"] = np.round(arrays["discrepancy"][:, i], 3).tolist()
            entry["chosen"] = arrays["chosen"][:, i].tolist()
            entry["executed"] = arrays["executed"][:, i].tolist()
            if "rule_actions" in arrays:
                entry["rule_actions"] = arrays["rule_actions"][:, i].tolist()
            if "scores" in arrays:
                entry["scores"] = np.round(arrays["scores"][:, i], 4).tolist()
            entry["final_window"] = np.round(arrays["windows"][-1, i], 5).tolist() if arrays["windows"].shape[0] else None
            series.append(entry)
        payload = {
            "task": grid.task, "policy": specs[label], "label": label, "faults": faults, "guard": guard, "n": n,
            "run_seed": seed, "test": test, "final_discrepancy_per_robot": result.final_discrepancy_per_robot,
            "settled": result.settled, "steps_to_end": result.steps_to_end, "score_kind": kind,
            "arrays": f"{stem}.npz (poses [T+1, n, 3], discrepancy [T+1, n], windows [T, n, 4, 33], chosen/executed/"
                      "rule_actions [T, n], scores [T, n, 5], alive [n])",
            "tail_robots": series,
        }
        atomic_write_text(out_dir / f"{stem}.json", json.dumps(payload))
        written.append(stem)
    return written


# ---- tables -------------------------------------------------------------------------------------------
def class_table(results: Sequence[Any], robots: Sequence[TailRobot]) -> list[dict[str, Any]]:
    """One row per (policy, faults, guard): tests, mean D_T/n, tail robots per class and their share of the mean."""
    rows: dict[tuple, dict[str, Any]] = {}
    for r in results:
        key = (r.policy, r.faults, r.guarded)
        row = rows.setdefault(key, {"policy": r.policy, "faults": r.faults, "guard": r.guarded, "tests": 0, "sum_d": 0.0,
                                    "tests_with_tail": set(), "robots": {c: 0 for c in FAILURE_CLASSES},
                                    "d_per_robot": {c: 0.0 for c in FAILURE_CLASSES}, "with_twin": 0,
                                    "rule_would_move": 0})
        row["tests"] += 1
        row["sum_d"] += r.final_discrepancy_per_robot
    for t in robots:
        row = rows[(t.policy, t.faults, t.guarded)]
        row["robots"][t.failure] += 1
        row["d_per_robot"][t.failure] += t.final_discrepancy / t.n
        row["tests_with_tail"].add((t.run_seed, t.n, t.test))
        row["with_twin"] += int(t.twin_distance is not None and t.twin_distance < TWIN_DISTANCE)
        row["rule_would_move"] += int(t.rule_final_action != Action.STOP)
    out = []
    for row in rows.values():
        tests = row["tests"]
        mean = row["sum_d"] / tests
        held = {c: row["d_per_robot"][c] / tests for c in FAILURE_CLASSES}  # contribution to the mean D_T/n
        out.append({
            "policy": row["policy"], "faults": row["faults"], "guard": row["guard"], "tests": tests,
            "mean_final_discrepancy_per_robot": mean, "tests_with_tail": len(row["tests_with_tail"]),
            "tail_robots": sum(row["robots"].values()), "tail_share_of_mean": (sum(held.values()) / mean) if mean > 0 else 0.0,
            "robots": row["robots"], "mean_held": held, "with_twin": row["with_twin"],
            "rule_would_move": row["rule_would_move"],
        })
    return out


def format_tail_table(task: str, table: Sequence[dict[str, Any]], labels: dict[str, str] | None = None) -> str:
    """Failure classes per policy: robots of each class (their part of the mean final D_T/n)."""
    from training.evaluate import setting_label

    labels = labels or {}
    head = (f"{'policy':<18} {'faults':<6} {'guard':<8} {'tests':>5} {'mean':>8} {'tail':>8} {'share':>5} | "
            + " ".join(f"{c:>13}" for c in FAILURE_CLASSES) + f" | {'twin':>4} {'rule moves':>10}")
    lines = [
        (f"failure classes: {task}: tail robots of each class (their part of the mean final D_T/n); "
         "tail = tail robots / tests with one; share = the tail's part of the mean;"),
        (f"twin = tail robots whose final window a well placed robot also saw (within {TWIN_DISTANCE}); "
         "rule moves = tail robots on whose final window rule:<task> would not stop"),
        head, "-" * len(head),
    ]
    for row in table:
        name = Path(labels.get(row["policy"], row["policy"])).name[-18:]
        cells = " ".join(f"{row['robots'][c]:>4d} ({_short(row['mean_held'][c]):>6})" for c in FAILURE_CLASSES)
        lines.append(
            f"{name:<18} {row['faults']:<6} {setting_label(row['guard']):<8} {row['tests']:>5d} "
            f"{_short(row['mean_final_discrepancy_per_robot']):>8} {row['tail_robots']:>3d}/{row['tests_with_tail']:<4d} "
            f"{row['tail_share_of_mean'] * 100:>4.0f}% | {cells} | {row['with_twin']:>4d} {row['rule_would_move']:>10d}"
        )
    return "\n".join(lines)


def _short(x: float) -> str:
    return f"{x:.2f}" if abs(x) < 1e3 else f"{x:.3g}"


def write_tail_json(path: Path, task: str, grid: Any, models: dict[str, Any], table: Sequence[dict[str, Any]],
                    robots: Sequence[TailRobot], worst: list[str]) -> None:
    payload = {
        "task": task,
        "grid": asdict(grid),
        "models": models,
        "definitions": {
            "tail_robot": f"a live robot that is a runaway or whose final D_i > max({TAIL_FACTOR} x the test's median D_i, "
                          f"{TAIL_FLOOR.get(task, TAIL_FLOOR_DEFAULT)})"
                          + (f" or whose nearest robot ended > {AGGREGATION_TAIL_NEAREST_M} m away" if task == "aggregation" else ""),
            "span": f"the last {TAIL_WINDOW_TICKS} ticks of the test",
            "classes": {
                "runaway": "the evaluation's runaway robot (ended > 2 m from every other robot)",
                "split": f"in a group of >= {SPLIT_MIN_ROBOTS} robots (linked at {SPLIT_LINK_FACTOR} x {task_spacing_m(task)} m) "
                         "that is not the largest",
                "collision": "touched another robot during the span",
                "spinning": f"displaced < {SPIN_MAX_NET_M} m while turning >= {SPIN_MIN_TURN_RAD:.2f} rad one way",
                "oscillating": f"travelled >= {OSC_MIN_PATH_M} m (turned >= {SPIN_MIN_TURN_RAD:.2f} rad) but ended < "
                               f"{OSC_MAX_NET_FRACTION} of it away",
                "stopped": f"over the last {STILL_TICKS} ticks travelled < {STILL_PATH_M} m and turned < {STILL_TURN_RAD} rad",
                "moving": "none of the above (still travelling at the step limit)",
            },
            "mean_held": "the class's tail robots' final D_i / n summed over tests / tests: their part of the mean D_T/n",
            "rule_moves_fraction": "share of the span's windows on which rule:<task> (same window) would not stop",
            "twin_distance": "largest geometric-feature difference between the tail robot's final step block and the "
                             "nearest final step block of a well placed robot (not a tail robot, D_i <= the floor) of "
                             f"this evaluation; a twin is one closer than {TWIN_DISTANCE}",
        },
        "table": table,
        "worst_tests": worst,
        "tail_robots": [asdict(t) for t in robots],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(payload, indent=1))


# ---- command line ---------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """``python -m training.tail``: bad input is one line and exit 2 (:func:`runtime.cli_args.command`)."""
    from runtime.cli_args import command

    return command("python -m training.tail")(_main)(argv)


def _main(argv: list[str] | None) -> int:
    from runtime.cli_args import command_parser, fail, parse_int_list, setup_logging
    from runtime.errors import SwarmError

    prog = "python -m training.tail"
    parser = command_parser(prog, __doc__.split("\n\n")[0], quiet_help="warnings and errors only, no progress bar")
    parser.add_argument("--model", action="append", required=True,
                        help="a model (.onnx, .pt) or rule:<task>; repeat for several tasks")
    parser.add_argument("--seeds", default="100-102", help="run seeds (default 100-102: the validation seeds)")
    parser.add_argument("--faults", default="none", help="fault profiles, comma-separated (default none)")
    parser.add_argument("--robots", default=None, help="sizes (default: the thesis')")
    parser.add_argument("--tests", type=int, default=None, help="tests per size and seed (default: the thesis')")
    parser.add_argument("--guard", default="off", help="off, on, fallback, both, all or a comma list (swarm-eval's --guard)")
    parser.add_argument("--baseline", default="rule", choices=("rule", "none"), help="also classify the task's rule (default)")
    parser.add_argument("--worst", type=int, default=3, help="tests per cell written in full (default 3)")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True, help="folder: <task>.tail.json and worst/<task>_*.json|npz")
    args = parser.parse_args(argv)
    setup_logging(args, default=logging.WARNING)
    try:
        from training.evaluate import (
            GridConfig,
            load_policy,
            parse_guards,
            parse_robot_range,
        )

        seeds = parse_int_list(args.seeds, "--seeds")
        faults = tuple(f.strip() for f in args.faults.split(",") if f.strip())
        guards = parse_guards(args.guard)
        if args.worst < 0 or args.jobs < 1:
            return fail(prog, "--worst must be >= 0 and --jobs >= 1")
        outputs = []
        for spec in args.model:
            _, info = load_policy(spec)
            task = info["task"]
            specs = {"policy": spec}
            models = {"policy": info}
            if args.baseline == "rule" and spec != f"rule:{task}":
                specs["rule"] = f"rule:{task}"
                models["rule"] = {"path": f"rule:{task}", "format": "rule"}
            grid = GridConfig(task=task, seeds=seeds, faults=faults, guards=guards, tests=args.tests,
                              robots=parse_robot_range(args.robots) if args.robots else None)
            results, robots = run_tail(specs, grid, jobs=args.jobs, progress=not args.quiet)
            table = class_table(results, robots)
            worst = write_worst(specs, grid, worst_units(results, args.worst), args.out / "worst") if args.worst else []
            path = args.out / f"{task}.tail.json"
            write_tail_json(path, task, grid, models, table, robots, worst)
            print(format_tail_table(task, table, {k: v for k, v in specs.items()}))
            print(f"wrote {path} and {len(worst)} worst tests under {args.out / 'worst'}")
            outputs.append(path)
    except SwarmError as exc:
        return fail(prog, str(exc))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

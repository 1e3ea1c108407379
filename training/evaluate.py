"""The thesis' evaluation protocol (section 6.3, DESIGN.md section 6).

For each swarm size n, ``tests`` episodes from random starts (max pairwise distance
<= 3 d_r n, as in training) with greedy actions.  An episode ends when the swarm has
**settled** or at ``max_steps``.

Settled (our definition; the thesis says "all the agents stop moving around and
settle down at a particular position") and collisions (contact onsets) are defined once
in :mod:`sim_bridge.episode`, shared with the SIL bridge: no robot's centre moved more
than 1 cm over 10 ticks (2 s), rotating on the spot counts as settled, *steps to end* is
the tick at which the swarm last moved (``max_steps`` if it never settled).  Evaluation
never ends an episode on a collision (training does).

The policy is anything with ``q_values(windows [B, 4, 33]) -> [B, 5]``: a torch
model (``.pt``) or, with the export issue, an ONNX model (no torch needed).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from runtime.errors import ConfigError
from runtime.files import atomic_write_text
from sim_bridge.env import SwarmEnv, evaluation_seed
from sim_bridge.episode import SETTLE_DISTANCE_M, SETTLE_TICKS, EpisodeMonitor, evaluation_env_config
from sim_bridge.tasks import get_task

__all__ = ["EvalConfig", "EvalRow", "TestResult", "evaluate", "paper_rows", "format_table", "QPolicy", "PAPER_RESULTS"]

log = logging.getLogger(__name__)

# The thesis' Tables 6.6-6.9: n, tests, initial D_T/n, final D_T/n, collisions, steps to end.
PAPER_RESULTS: dict[str, list[tuple[int, int, float, float, int, int]]] = {
    "dispersion": [(3, 5, 79.40, 0.02, 0, 47), (4, 5, 76.29, 0.49, 0, 70), (5, 5, 79.75, 0.14, 0, 81), (6, 5, 74.16, 1.50, 1, 85), (7, 5, 81.21, 4.64, 0, 75), (8, 5, 78.76, 7.85, 1, 123), (9, 5, 75.10, 9.64, 1, 132)],
    "square_lattice": [(4, 10, 38.68, 0.80, 0, 88), (6, 10, 36.99, 5.12, 0, 255), (8, 10, 37.29, 7.33, 0, 490), (9, 5, 42.43, 7.25, 1, 740)],
    "aggregation": [(3, 5, 72.07, 10.61, 0, 49), (4, 5, 70.90, 22.74, 0, 56), (5, 5, 70.92, 22.77, 0, 79), (6, 5, 71.40, 29.76, 0, 96), (7, 5, 70.68, 30.51, 0, 92), (8, 5, 70.57, 27.19, 1, 95), (9, 5, 70.49, 36.95, 0, 99)],
    "chain": [(3, 5, 27.00, 0.35, 0, 93), (4, 5, 28.99, 6.44, 0, 153), (5, 5, 26.64, 8.30, 0, 251), (6, 5, 27.95, 2.52, 0, 346), (7, 5, 27.73, 5.83, 1, 288), (8, 5, 28.50, 4.99, 3, 538), (9, 5, 28.04, 7.02, 2, 680)],
}


class QPolicy(Protocol):
    def q_values(self, windows: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class EvalConfig:
    task: str
    robots: tuple[int, ...] | None = None  # None: the paper's sizes for the task
    tests: int | None = None  # None: the paper's tests per size
    seed: int = 0
    faults: str = "none"
    max_steps: int = 1000
    settle_ticks: int = SETTLE_TICKS
    settle_distance_m: float = SETTLE_DISTANCE_M
    snapshots: int = 5


@dataclass
class TestResult:
    n: int
    test: int
    seed: int
    initial_dt_per_robot: float
    final_dt_per_robot: float
    collisions: int
    steps_to_end: int
    settled: bool
    actions: list[list[int]] = field(default_factory=list, repr=False)
    trajectory: list[list[list[float]]] = field(default_factory=list, repr=False)


@dataclass
class EvalRow:
    n: int
    tests: int
    initial_dt_per_robot: float
    final_dt_per_robot: float
    collisions: int
    steps_to_end: float
    settled_tests: int
    paper: dict[str, float] | None


def paper_rows(task: str) -> dict[int, dict[str, float]]:
    return {
        r[0]: {"tests": r[1], "initial_dt_per_robot": r[2], "final_dt_per_robot": r[3], "collisions": r[4], "steps_to_end": r[5]}
        for r in PAPER_RESULTS.get(task, [])
    }


def run_test(policy: QPolicy, config: EvalConfig, n: int, test: int, *, record: bool = False) -> TestResult:
    seed = evaluation_seed(config.seed, n, test)
    with SwarmEnv(evaluation_env_config(config.task, n, config.max_steps, config.faults)) as env:
        obs, info = env.reset(seed=seed)
        initial = info["discrepancy_per_robot"]
        monitor = EpisodeMonitor(env.contract, config.settle_ticks, config.settle_distance_m)
        monitor.start(info["poses"])
        traj = [info["poses"].tolist()] if record else []
        actions_log: list[list[int]] = []
        for t in range(1, config.max_steps + 1):
            actions = np.argmax(policy.q_values(obs), axis=1).astype(np.int64)
            obs, _, truncated, info = env.step(actions)
            if record:
                traj.append(info["poses"].tolist())
                actions_log.append(actions.tolist())
            if monitor.update(t, info["poses"]) or truncated:
                break
        final = info["discrepancy_per_robot"]
    steps_to_end = monitor.steps_to_end if monitor.settled else config.max_steps
    return TestResult(n, test, seed, initial, final, monitor.collisions, steps_to_end, monitor.settled, actions_log, traj)


def evaluate(policy: QPolicy, config: EvalConfig, *, figures_dir: Path | None = None) -> tuple[list[EvalRow], list[TestResult]]:
    task = get_task(config.task)
    paper = paper_rows(config.task)
    sizes = config.robots if config.robots is not None else tuple(paper) or tuple(range(3, 10))
    for n in sizes:
        task.validate_robot_count(n)
    rows: list[EvalRow] = []
    results: list[TestResult] = []
    for n in sizes:
        tests = config.tests if config.tests is not None else int(paper.get(n, {}).get("tests", 5))
        mine = [run_test(policy, config, n, k, record=figures_dir is not None) for k in range(tests)]
        results.extend(mine)
        rows.append(
            EvalRow(
                n=n,
                tests=tests,
                initial_dt_per_robot=float(np.mean([r.initial_dt_per_robot for r in mine])),
                final_dt_per_robot=float(np.mean([r.final_dt_per_robot for r in mine])),
                collisions=int(sum(r.collisions for r in mine)),
                steps_to_end=float(np.mean([r.steps_to_end for r in mine])),
                settled_tests=int(sum(r.settled for r in mine)),
                paper=paper.get(n),
            )
        )
        log.info("n=%d: final D_T/n %.2f", n, rows[-1].final_dt_per_robot)
        if figures_dir is not None:
            from training.eval_figures import top_view_figure

            for r in mine:
                top_view_figure(r, config, Path(figures_dir) / f"{config.task}_n{n}_test{r.test + 1}.png")
    return rows, results


def format_table(task: str, rows: Sequence[EvalRow]) -> str:
    head = f"{'n':>3} {'tests':>5} | {'init D/n':>8} {'final D/n':>9} {'coll':>4} {'steps':>6} {'settled':>7} | {'paper final':>11} {'coll':>4} {'steps':>5} | {'final <= paper':>14}"
    lines = [f"swarm-eval: {task}", head, "-" * len(head)]
    for r in rows:
        p = r.paper
        if p:
            beat = "yes" if r.final_dt_per_robot <= p["final_dt_per_robot"] else "no"
            ptxt = f"{p['final_dt_per_robot']:>11.2f} {int(p['collisions']):>4d} {int(p['steps_to_end']):>5d}"
        else:
            beat, ptxt = "-", f"{'-':>11} {'-':>4} {'-':>5}"
        lines.append(
            f"{r.n:>3d} {r.tests:>5d} | {r.initial_dt_per_robot:>8.2f} {r.final_dt_per_robot:>9.2f} {r.collisions:>4d} "
            f"{r.steps_to_end:>6.1f} {r.settled_tests:>3d}/{r.tests:<3d} | {ptxt} | {beat:>14}"
        )
    return "\n".join(lines)


def write_json(path: Path, config: EvalConfig, model_info: dict[str, Any], rows: Sequence[EvalRow], results: Sequence[TestResult]) -> None:
    payload = {
        "task": config.task,
        "config": asdict(config),
        "model": model_info,
        "settled_definition": (
            f"no robot moved more than {config.settle_distance_m} m over {config.settle_ticks} ticks; "
            "steps_to_end = last tick with motion"
        ),
        "rows": [asdict(r) for r in rows],
        "tests": [
            {k: v for k, v in asdict(r).items() if k not in ("actions", "trajectory")} for r in results
        ],
    }
    atomic_write_text(path, json.dumps(payload, indent=2))


def parse_robot_range(text: str) -> tuple[int, ...]:
    """'3-9' -> (3..9); '4,6,8' -> (4, 6, 8)."""
    try:
        if "-" in text:
            lo, hi = (int(x) for x in text.split("-", 1))
            if lo > hi:
                raise ValueError
            return tuple(range(lo, hi + 1))
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"--robots must look like '3-9' or '4,6,8'; got {text!r}") from None

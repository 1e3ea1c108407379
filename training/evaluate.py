"""The thesis' evaluation protocol (section 6.3, DESIGN.md section 6).

For each swarm size n, ``tests`` episodes from random starts (max pairwise distance
<= 3 d_r n, as in training) with greedy actions.  An episode ends when the swarm has
**settled** or at ``max_steps``.

Settled (our definition; the thesis says "all the agents stop moving around and
settle down at a particular position") and collisions (contact onsets) are defined once
in :mod:`sim_bridge.world.episode`, shared with the SIL bridge: no robot's centre moved more
than 1 cm over 10 ticks (2 s), rotating on the spot counts as settled, *steps to end* is
the tick at which the swarm last moved (``max_steps`` if it never settled).  Evaluation
never ends an episode on a collision (training does).

The policy is anything with ``act_batch(windows [B, 4, 33]) -> [B]`` (an ONNX model, a
rule of :mod:`runtime.rules`; no torch needed) or ``q_values(windows) -> [B, 5]`` (a torch
``.pt``, greedy).  With ``EvalConfig.guard`` the runtime's :class:`runtime.guard.SafetyGuard`
sits between policy and wheels, as on a robot; with its ``fallback`` the task's rule acts
while the guard's condition holds (``fallback_ticks``: robot ticks the rule drove).

Beyond the thesis' figures each test records *runaway robots* (a live robot that ended
farther than 2 m, the contract's distance scale, from every other robot; one that started
that isolated counts only if its nearest robot ended more than 1 m farther away; a robot
the fault model failed never counts) and whether it
ended *worse* than it started.  :func:`evaluate_grid` runs a policy (and the rule baseline)
over run seeds x fault profiles x guard settings (off ``False``, on ``True``, ``"fallback"``) x sizes,
in parallel processes if asked, and
:func:`summarise_cells` reduces it to one :class:`Cell` per (policy, faults, guard, n): mean,
median, worst, sd over seeds, settled fraction, collisions, worse tests, runaways.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from runtime.cli_args import parse_int_list
from runtime.errors import ConfigError
from runtime.files import atomic_write_text
from runtime.guard import GuardConfig, SafetyGuard, guard_name
from sim_bridge.world.env import SwarmEnv, evaluation_seed
from sim_bridge.world.faults import load_fault_profile
from sim_bridge.world.episode import SETTLE_DISTANCE_M, SETTLE_TICKS, EpisodeMonitor, evaluation_env_config
from sim_bridge.world.tasks import get_task

__all__ = ["EvalConfig", "EvalRow", "TestResult", "TickObserver", "evaluate", "paper_rows", "format_table", "QPolicy", "PAPER_RESULTS"]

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


class ActionPolicy(Protocol):
    def act_batch(self, windows: np.ndarray) -> np.ndarray: ...


def greedy_actions(policy: QPolicy | ActionPolicy, windows: np.ndarray) -> np.ndarray:
    """Actions [B] of a policy for windows [B, 4, 33]: its ``act_batch`` (rules, ONNX) or argmax Q."""
    act_batch = getattr(policy, "act_batch", None)
    if act_batch is not None:
        return np.asarray(act_batch(windows), dtype=np.int64)
    return np.argmax(policy.q_values(windows), axis=1).astype(np.int64)


#: a robot has run away when it ends farther than this from every other robot (the contract's
#: distance scale: beyond it no robot can tell another's distance) ...
RUNAWAY_DISTANCE_M = 2.0
#: ... unless it started that isolated and its nearest robot is no more than this farther away
RUNAWAY_GROWTH_M = 1.0


def nearest_distances(xy: np.ndarray) -> np.ndarray:
    """[n] centre distance from each robot to its nearest other robot."""
    gap = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2)
    np.fill_diagonal(gap, np.inf)
    return gap.min(axis=1)


def runaway_robots(start_xy: np.ndarray, final_xy: np.ndarray, alive: np.ndarray | None = None) -> np.ndarray:
    """[n] bool: live robots that ended farther than 2 m from every other robot.

    A robot that *started* more than 2 m from everyone counts only when its nearest robot
    ended more than 1 m farther away than at the start (it drove off; it was not merely
    left alone by a sparse start).  A robot the fault model failed (``alive`` False) never
    counts: it cannot drive, it can only be left behind.
    """
    start, final = nearest_distances(start_xy), nearest_distances(final_xy)
    out = (final > RUNAWAY_DISTANCE_M) & ((start <= RUNAWAY_DISTANCE_M) | (final > start + RUNAWAY_GROWTH_M))
    return out if alive is None else out & np.asarray(alive, dtype=bool)


@dataclass(frozen=True)
class EvalConfig:
    task: str
    robots: tuple[int, ...] | None = None  # None: the paper's sizes for the task
    tests: int | None = None  # None: the paper's tests per size (tests_beyond_paper for other sizes)
    seed: int = 0
    faults: str = "none"
    max_steps: int | None = None  # None: max(1000, 60 n) (n = 50: 3000 steps)
    settle_ticks: int = SETTLE_TICKS
    settle_distance_m: float = SETTLE_DISTANCE_M
    snapshots: int = 5
    guard: GuardConfig | None = None  # the runtime's safety guard between policy and wheels
    tests_beyond_paper: int = 5  # tests per size the thesis did not evaluate (tests=None)

    def steps_for(self, n: int) -> int:
        return self.max_steps if self.max_steps is not None else max(1000, 60 * n)

    def tests_for(self, n: int) -> int:
        if self.tests is not None:
            return self.tests
        return int(paper_rows(self.task).get(n, {}).get("tests", self.tests_beyond_paper))


@dataclass
class TestResult:
    n: int
    test: int
    seed: int
    initial_discrepancy_per_robot: float
    final_discrepancy_per_robot: float
    collisions: int
    steps_to_end: int
    settled: bool
    actions: list[list[int]] = field(default_factory=list, repr=False)
    trajectory: list[list[list[float]]] = field(default_factory=list, repr=False)
    runaway_robots: int = 0
    guard_stops: int = 0  # actions the guard turned into stop (0 without a guard)
    run_seed: int = 0  # the --seed this test belongs to
    faults: str = "none"
    guarded: bool | str = False  # the guard setting: False (off), True (on) or "fallback"
    policy: str = "policy"  # which policy of a comparison ran it ("policy", "rule", ...)
    fallback_ticks: list[int] = field(default_factory=list)  # per robot: ticks the rule drove (guard "fallback" only)

    @property
    def worse(self) -> bool:
        """The swarm ended farther from the goal than it started."""
        return self.final_discrepancy_per_robot > self.initial_discrepancy_per_robot


@dataclass
class EvalRow:
    n: int
    tests: int
    initial_discrepancy_per_robot: float
    final_discrepancy_per_robot: float
    collisions: int
    steps_to_end: float
    settled_tests: int
    paper: dict[str, float] | None
    median_final_discrepancy_per_robot: float = float("nan")
    worst_final_discrepancy_per_robot: float = float("nan")
    worse_tests: int = 0
    runaway_robots: int = 0


def paper_rows(task: str) -> dict[int, dict[str, float]]:
    return {
        r[0]: {"tests": r[1], "initial_discrepancy_per_robot": r[2], "final_discrepancy_per_robot": r[3], "collisions": r[4], "steps_to_end": r[5]}
        for r in PAPER_RESULTS.get(task, [])
    }


class TickObserver(Protocol):
    """What :func:`run_test` shows an observer (the tail tool's recorder): every window and action."""

    def start(self, env: SwarmEnv, obs: np.ndarray, info: dict) -> None: ...

    def tick(self, t: int, obs: np.ndarray, chosen: np.ndarray, executed: np.ndarray, info: dict) -> None:
        """Tick ``t`` (1-based): ``obs`` the windows the actions were chosen on, ``chosen`` the
        policy's actions, ``executed`` what reached the wheels (after a guard), ``info`` after the step."""
        ...


def run_test(
    policy: QPolicy | ActionPolicy, config: EvalConfig, n: int, test: int, *, record: bool = False,
    observer: TickObserver | None = None,
) -> TestResult:
    seed = evaluation_seed(config.seed, n, test)
    max_steps = config.steps_for(n)
    with SwarmEnv(evaluation_env_config(config.task, n, max_steps, config.faults)) as env:
        obs, info = env.reset(seed=seed)
        guard = SafetyGuard(n, config.guard, env.contract, task=config.task) if config.guard is not None else None
        if (bind_env := getattr(policy, "bind_env", None)) is not None:  # a centralised expert reads the twin
            bind_env(env)
        initial = info["discrepancy_per_robot"]
        start_xy = info["poses"][:, :2].copy()
        monitor = EpisodeMonitor(env.contract, config.settle_ticks, config.settle_distance_m)
        monitor.start(info["poses"])
        traj = [info["poses"].tolist()] if record else []
        actions_log: list[list[int]] = []
        guard_stops = 0
        if observer is not None:
            observer.start(env, obs, info)
        for t in range(1, max_steps + 1):
            chosen = actions = greedy_actions(policy, obs)
            if guard is not None:
                actions, reasons = guard.filter(obs[:, -1], actions, obs)
                guard_stops += int(np.count_nonzero(reasons))
            seen = obs
            obs, _, truncated, info = env.step(actions)
            if observer is not None:
                observer.tick(t, seen, chosen, actions, info)
            if record:
                traj.append(info["poses"].tolist())
                actions_log.append(actions.tolist())
            if monitor.update(t, info["poses"]) or truncated:
                break
        final = info["discrepancy_per_robot"]
        runaway = int(runaway_robots(start_xy, info["poses"][:, :2], info["alive"]).sum())
    steps_to_end = monitor.steps_to_end if monitor.settled else max_steps
    return TestResult(
        n, test, seed, initial, final, monitor.collisions, steps_to_end, monitor.settled, actions_log, traj,
        runaway_robots=runaway, guard_stops=guard_stops, run_seed=config.seed, faults=str(config.faults),
        guarded=guard_setting(config.guard),
        fallback_ticks=guard.fallback_ticks.tolist() if guard is not None and guard.fallback else [],
    )


def _row(n: int, mine: Sequence[TestResult], paper: dict[str, float] | None) -> EvalRow:
    finals = [r.final_discrepancy_per_robot for r in mine]
    return EvalRow(
        n=n,
        tests=len(mine),
        initial_discrepancy_per_robot=float(np.mean([r.initial_discrepancy_per_robot for r in mine])),
        final_discrepancy_per_robot=float(np.mean(finals)),
        collisions=int(sum(r.collisions for r in mine)),
        steps_to_end=float(np.mean([r.steps_to_end for r in mine])),
        settled_tests=int(sum(r.settled for r in mine)),
        paper=paper,
        median_final_discrepancy_per_robot=float(np.median(finals)),
        worst_final_discrepancy_per_robot=float(np.max(finals)),
        worse_tests=int(sum(r.worse for r in mine)),
        runaway_robots=int(sum(r.runaway_robots for r in mine)),
    )


def sizes_of(config: EvalConfig) -> tuple[int, ...]:
    """The swarm sizes an evaluation runs, each checked against the task."""
    task = get_task(config.task)
    sizes = config.robots if config.robots is not None else tuple(paper_rows(config.task)) or tuple(range(3, 10))
    for n in sizes:
        task.validate_robot_count(n)
    return tuple(sizes)


def evaluate(policy: QPolicy | ActionPolicy, config: EvalConfig, *, figures_dir: Path | None = None) -> tuple[list[EvalRow], list[TestResult]]:
    """One run seed and one fault profile: a row per size (the thesis' Tables 6.6-6.9)."""
    paper = paper_rows(config.task)
    rows: list[EvalRow] = []
    results: list[TestResult] = []
    for n in sizes_of(config):
        mine = [run_test(policy, config, n, k, record=figures_dir is not None) for k in range(config.tests_for(n))]
        results.extend(mine)
        rows.append(_row(n, mine, paper.get(n)))
        log.info("n=%d: final D_T/n %.2f", n, rows[-1].final_discrepancy_per_robot)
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
            beat = "yes" if r.final_discrepancy_per_robot <= p["final_discrepancy_per_robot"] else "no"
            ptxt = f"{p['final_discrepancy_per_robot']:>11.2f} {int(p['collisions']):>4d} {int(p['steps_to_end']):>5d}"
        else:
            beat, ptxt = "-", f"{'-':>11} {'-':>4} {'-':>5}"
        lines.append(
            f"{r.n:>3d} {r.tests:>5d} | {r.initial_discrepancy_per_robot:>8.2f} {r.final_discrepancy_per_robot:>9.2f} {r.collisions:>4d} "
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
    """'3-9' -> (3..9); '4,6,8' -> (4, 6, 8); '3-9,20,50'."""
    return parse_int_list(text, "--robots", minimum=2)


# ================================================================================================
# Many seeds, fault profiles, sizes and policies: the grid behind the shipped tables
# ================================================================================================
def load_policy(spec: str | Path, task: str | None = None) -> tuple[Any, dict[str, Any]]:
    """A policy and a description of it from ``spec``: any ``--model`` (:func:`runtime.policies.open_policy`:
    ``rule:<task>...``, an ``.onnx``, a C export folder, a ``.pt``) or ``global:<task>`` (the expert).

    ``.onnx``, C exports and rules need no torch.  ``task`` (when given) must match the model's own.
    """
    import training.model_io  # noqa: F401  (registers .pt with runtime.policies)
    from runtime.policies import open_policy
    from training.experts import ExpertPolicy, is_expert_spec, load_expert

    if is_expert_spec(spec):  # global:<task>, the centralised expert (training.experts): a bar, not deployable
        expert_task = str(spec).partition(":")[2]
        load_expert(str(spec), task or expert_task)  # unknown or another task's: one line
        return ExpertPolicy(expert_task), {"path": str(spec), "task": expert_task, "format": "expert"}
    policy = open_policy(spec, task=task)
    info = policy.describe()
    if task is not None and policy.task and policy.task != task:
        what = "rule" if info["format"] == "rule" else "model"
        raise ConfigError(f"{spec} is {'the' if what == 'rule' else 'a'} {policy.task!r} {what}, not {task!r}")
    return policy, info


@dataclass(frozen=True)
class GridConfig:
    """Every cell of an evaluation: fault profiles x guard off/on x sizes, each over seeds."""

    task: str
    seeds: tuple[int, ...] = (0,)
    faults: tuple[str, ...] = ("none",)
    robots: tuple[int, ...] | None = None  # None: the paper's sizes
    tests: int | None = None  # None: the paper's tests per size (5 elsewhere)
    max_steps: int | None = None  # None: max(1000, 60 n)
    guards: tuple[bool | str, ...] = (False,)  # False: off, True: the guard, "fallback": guard + rule fallback
    tests_beyond_paper: int = 5

    def eval_config(self, seed: int, faults: str, guard: bool | str) -> EvalConfig:
        return EvalConfig(
            task=self.task, robots=self.robots, tests=self.tests, seed=seed, faults=faults,
            max_steps=self.max_steps, guard=guard_config(guard), tests_beyond_paper=self.tests_beyond_paper,
        )


#: ``swarm-eval --guard`` names -> grid guard settings (False, True, "fallback")
GUARD_SETTINGS: dict[str, bool | str] = {"off": False, "on": True, "fallback": "fallback"}
#: names that stand for several settings
GUARD_GROUPS: dict[str, tuple[bool | str, ...]] = {"both": (False, True), "all": (False, True, "fallback")}


def guard_config(setting: bool | str) -> GuardConfig | None:
    """A grid guard setting -> the EvalConfig's guard."""
    if setting == "fallback":
        return GuardConfig(fallback=True)
    return GuardConfig() if setting else None


def guard_setting(config: GuardConfig | None) -> bool | str:
    """An EvalConfig's guard -> its grid setting (what TestResult.guarded and Cell.guard hold)."""
    return GUARD_SETTINGS[guard_name(config)]


def setting_label(setting: bool | str) -> str:
    return "fallback" if setting == "fallback" else ("on" if setting else "off")


def parse_guards(text: str) -> tuple[bool | str, ...]:
    """``--guard off``, ``on``, ``fallback``, ``both`` (off,on), ``all`` or a comma list -> grid settings."""
    out: list[bool | str] = []
    for name in (part.strip() for part in text.split(",")):
        if name in GUARD_GROUPS:
            out += GUARD_GROUPS[name]
        elif name in GUARD_SETTINGS:
            out.append(GUARD_SETTINGS[name])
        else:
            raise ConfigError(f"--guard must be {', '.join([*GUARD_SETTINGS, *GUARD_GROUPS])} or a comma list of "
                              f"{', '.join(GUARD_SETTINGS)}; got {text!r}")
    return tuple(dict.fromkeys(out))


@dataclass
class Cell:
    """One (policy, faults, guard, n) cell, over every seed's tests."""

    policy: str
    faults: str
    guard: bool | str  # False (off), True (on), "fallback"
    n: int
    seeds: int
    tests: int
    initial_discrepancy_per_robot: float
    final_discrepancy_per_robot: float  # mean over all tests
    median_final_discrepancy_per_robot: float
    worst_final_discrepancy_per_robot: float
    sd_over_seeds: float  # sd of the per-seed means (ddof 0; 0 with one seed)
    settled_fraction: float
    collisions: int
    collisions_per_seed: float  # comparable with the paper's one run of its tests
    worse_tests: int
    runaway_robots: int
    steps_to_end: float
    guard_stops: int
    paper: dict[str, float] | None
    fallback_ticks: int = 0  # robot ticks the rule drove (guard "fallback" only)
    fallback_ticks_per_robot: float = 0.0  # ... per robot and test


_Unit = tuple[str, str, "bool | str", int, int, int]  # policy label, faults, guard setting, seed, n, test
_WORKER: dict[str, Any] = {}


def _grid_units(grid: GridConfig, labels: Sequence[str]) -> list[_Unit]:
    sizes = sizes_of(grid.eval_config(grid.seeds[0], grid.faults[0], False))
    for profile in grid.faults:
        load_fault_profile(profile)  # an unknown profile is refused before anything runs
    tests = grid.eval_config(0, "none", False)
    return [
        (label, faults, guard, seed, n, k)
        for label in labels
        for faults in grid.faults
        for guard in grid.guards
        for seed in grid.seeds
        for n in sizes
        for k in range(tests.tests_for(n))
    ]


def _init_worker(specs: dict[str, str], task: str, grid: GridConfig) -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # .onnx and rules need no torch
        pass
    _WORKER["policies"] = {label: load_policy(spec, task)[0] for label, spec in specs.items()}
    _WORKER["grid"] = grid


def _run_unit(unit: _Unit) -> TestResult:
    label, faults, guard, seed, n, test = unit
    grid: GridConfig = _WORKER["grid"]
    result = run_test(_WORKER["policies"][label], grid.eval_config(seed, faults, guard), n, test)
    result.policy = label
    return result


def worker_policy(label: str) -> Any:
    """The policy ``label`` as loaded in this (worker) process by :func:`evaluate_grid`."""
    return _WORKER["policies"][label]


def worker_grid() -> GridConfig:
    """The grid :func:`evaluate_grid` runs in this (worker) process."""
    return _WORKER["grid"]


class InterruptedGrid(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped :func:`evaluate_grid`: the tests it finished, in grid order.

    A KeyboardInterrupt, so a caller that does not look still stops as on Ctrl-C; ``cause`` is
    the original interrupt (``runtime.cli_args.Terminated`` after SIGTERM).
    """

    def __init__(self, results: list[Any], planned: int, cause: BaseException) -> None:
        super().__init__(f"interrupted after {len(results)} of {planned} tests")
        self.results, self.planned, self.cause = results, planned, cause


def _init_pool_worker(specs: dict[str, str], task: str, grid: GridConfig) -> None:
    # Ctrl-C (the terminal's whole process group) and SIGTERM (systemd's whole cgroup) are the
    # parent's to handle: it keeps what finished and kills the workers, instead of a worker dying
    # first and the pool breaking under the parent
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _init_worker(specs, task, grid)


def evaluate_grid(
    specs: dict[str, str], grid: GridConfig, *, jobs: int = 1, progress: bool = False,
    unit_fn: Callable[[_Unit], Any] | None = None,
) -> list[Any]:
    """Run every unit of ``grid`` for each policy in ``specs`` (label -> model path or rule name).

    ``jobs`` > 1 spreads the tests over that many processes (each loads every policy once);
    the results are the same, in the same order, whatever ``jobs`` is.  ``unit_fn`` (a
    module-level function of one unit ``(label, faults, guard, seed, n, test)``, run where the
    policies were loaded: :func:`worker_policy`) replaces the plain test run; it returns
    whatever the caller collects (the tail tool: a test and its failure records).  An interrupt
    raises :class:`InterruptedGrid` with the results finished so far (the workers are killed).
    """
    unit_fn = unit_fn or _run_unit
    units = _grid_units(grid, list(specs))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(units), desc=f"swarm-eval {grid.task}", unit="test", file=sys.stderr)
    results: list[TestResult] = []
    try:
        if jobs <= 1:
            _init_worker(specs, grid.task, grid)
            for unit in units:
                results.append(unit_fn(unit))
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            context = multiprocessing.get_context("fork")
            pool = ProcessPoolExecutor(jobs, mp_context=context, initializer=_init_pool_worker,
                                       initargs=(specs, grid.task, grid))
            try:
                # submit + result in order (pool.map's would cancel the queued futures on an interrupt,
                # which the pool's manager thread then trips over when the workers are killed)
                futures = [pool.submit(unit_fn, unit) for unit in units]
                for future in futures:
                    results.append(future.result())
                    if bar is not None:
                        bar.update(1)
            except BaseException:
                # no waiting for the queued tests: stop the workers now; the pool then fails what
                # was queued (BrokenProcessPool, never read) and its manager thread ends
                for worker in list((getattr(pool, "_processes", None) or {}).values()):
                    worker.kill()
                pool.shutdown(wait=True)
                raise
            pool.shutdown()
    except KeyboardInterrupt as exc:
        raise InterruptedGrid(results, len(units), exc) from exc
    finally:
        if bar is not None:
            bar.close()
    return results


def summarise_cells(task: str, results: Sequence[TestResult]) -> list[Cell]:
    """One :class:`Cell` per (policy, faults, guard, n), in the order the results came."""
    paper = paper_rows(task)
    groups: dict[tuple[str, str, bool | str, int], list[TestResult]] = {}
    for r in results:
        groups.setdefault((r.policy, r.faults, r.guarded, r.n), []).append(r)
    cells = []
    for (label, faults, guard, n), mine in groups.items():
        finals = np.array([r.final_discrepancy_per_robot for r in mine])
        per_seed: dict[int, list[float]] = {}
        for r in mine:
            per_seed.setdefault(r.run_seed, []).append(r.final_discrepancy_per_robot)
        seed_means = [float(np.mean(v)) for v in per_seed.values()]
        collisions = int(sum(r.collisions for r in mine))
        cells.append(
            Cell(
                policy=label, faults=faults, guard=guard, n=n, seeds=len(per_seed), tests=len(mine),
                initial_discrepancy_per_robot=float(np.mean([r.initial_discrepancy_per_robot for r in mine])),
                final_discrepancy_per_robot=float(finals.mean()),
                median_final_discrepancy_per_robot=float(np.median(finals)),
                worst_final_discrepancy_per_robot=float(finals.max()),
                sd_over_seeds=float(np.std(seed_means)),
                settled_fraction=float(np.mean([r.settled for r in mine])),
                collisions=collisions,
                collisions_per_seed=collisions / len(per_seed),
                worse_tests=int(sum(r.worse for r in mine)),
                runaway_robots=int(sum(r.runaway_robots for r in mine)),
                steps_to_end=float(np.mean([r.steps_to_end for r in mine])),
                guard_stops=int(sum(r.guard_stops for r in mine)),
                paper=paper.get(n),
                fallback_ticks=int(sum(sum(r.fallback_ticks) for r in mine)),
                fallback_ticks_per_robot=float(np.mean([sum(r.fallback_ticks) / r.n for r in mine])),
            )
        )
    return cells


def _fmt(x: float) -> str:
    return f"{x:.2f}" if abs(x) < 1e4 else f"{x:.3g}"


def format_grid_table(task: str, cells: Sequence[Cell], *, policy: str = "policy", baseline: str | None = "rule") -> str:
    """The per-cell comparison: the policy, the rule baseline and the paper, side by side."""
    index = {(c.policy, c.faults, c.guard, c.n): c for c in cells}
    mine = [c for c in cells if c.policy == policy]
    fallback = any(c.guard == "fallback" for c in mine)
    gw = 8 if fallback else 5  # the guard column fits "fallback"
    head = (
        f"{'faults':<6} {'guard':<{gw}} {'n':>3} {'tests':>5} | {'init':>7} {'mean':>8} {'sd':>7} {'median':>7} {'worst':>8} "
        f"{'settled':>7} {'coll':>5} {'worse':>5} {'run':>4}" + (f" {'fb/rob':>6}" if fallback else "") + " |"
        + (f" {'rule':>7} {'coll':>5} {'run':>4} |" if baseline else "")
        + f" {'paper':>6} {'coll':>4} | {'<=paper':>7}" + (f" {'<=rule':>6}" if baseline else "")
    )
    lines = [f"swarm-eval: {task}: final D_T/n per size; mean/sd/median/worst over every seed's tests, sd over seeds",
             head, "-" * len(head)]
    for c in mine:
        p = c.paper
        row = (
            f"{c.faults:<6} {setting_label(c.guard):<{gw}} {c.n:>3d} {c.tests:>5d} | {_fmt(c.initial_discrepancy_per_robot):>7} "
            f"{_fmt(c.final_discrepancy_per_robot):>8} {_fmt(c.sd_over_seeds):>7} {_fmt(c.median_final_discrepancy_per_robot):>7} "
            f"{_fmt(c.worst_final_discrepancy_per_robot):>8} {c.settled_fraction * 100:>6.0f}% {c.collisions:>5d} {c.worse_tests:>5d} "
            f"{c.runaway_robots:>4d}" + (f" {c.fallback_ticks_per_robot:>6.1f}" if fallback else "") + " |"
        )
        b = index.get((baseline, c.faults, c.guard, c.n)) if baseline else None
        if baseline:
            row += f" {_fmt(b.final_discrepancy_per_robot):>7} {b.collisions:>5d} {b.runaway_robots:>4d} |" if b else f" {'-':>7} {'-':>5} {'-':>4} |"
        row += f" {p['final_discrepancy_per_robot']:>6.2f} {int(p['collisions']):>4d} |" if p else f" {'-':>6} {'-':>4} |"
        row += f" {('yes' if p and c.final_discrepancy_per_robot <= p['final_discrepancy_per_robot'] else 'no' if p else '-'):>7}"
        if baseline:
            row += f" {('yes' if b and c.final_discrepancy_per_robot <= b.final_discrepancy_per_robot else 'no' if b else '-'):>6}"
        lines.append(row)
    return "\n".join(lines)


def write_grid_json(
    path: Path, grid: GridConfig, models: dict[str, dict[str, Any]], cells: Sequence[Cell], results: Sequence[TestResult],
    *, wall_s: float | None = None, interrupted: tuple[int, int] | None = None,
) -> None:
    """``interrupted``: (tests finished, tests planned) of a run stopped early; the file then says
    ``"partial": true`` and both counts (a complete run's file has no such keys)."""
    payload: dict[str, Any] = {
        "task": grid.task,
        "grid": asdict(grid),
        "models": models,
        "definitions": {**DEFINITIONS, **(FALLBACK_DEFINITIONS if any(c.guard == "fallback" for c in cells) else {})},
        "wall_s": wall_s,
        "rows": [_cell_json(c) for c in cells if c.policy == "policy"],
        "cells": [_cell_json(c) for c in cells],
        "tests": [_test_json(r) for r in results],
    }
    if interrupted is not None:
        payload = {"partial": True, "tests_done": interrupted[0], "tests_planned": interrupted[1], **payload}
    atomic_write_text(path, json.dumps(payload, indent=2))


_FALLBACK_KEYS = ("fallback_ticks", "fallback_ticks_per_robot")


def _cell_json(c: Cell) -> dict[str, Any]:
    """A cell as JSON; the fallback's counts only in fallback cells (the files without one keep their schema)."""
    out = asdict(c)
    if c.guard != "fallback":
        for key in _FALLBACK_KEYS:
            out.pop(key)
    return out


def _test_json(r: TestResult) -> dict[str, Any]:
    out = {k: v for k, v in asdict(r).items() if k not in ("actions", "trajectory")}
    if r.guarded != "fallback":
        out.pop("fallback_ticks")
    return out


#: what the fallback's words mean (written into a JSON with fallback cells; the others keep DEFINITIONS as it was)
FALLBACK_DEFINITIONS = {
    "guard_fallback": "guard \"fallback\": the task's rule acts instead of a stop while the guard's condition holds "
                      "(isolated: no fresh neighbour within 1.5 m for 3 ticks, until one is heard; obstacle: the policy's "
                      "translation toward a close obstacle)",
    "fallback_ticks": "robot ticks on which the fallback's rule drove (per robot in each test; per robot and test in a cell)",
}

#: what the table's words mean (written into every JSON)
DEFINITIONS = {
    "final_discrepancy_per_robot": "D_T/n when the test ended (the swarm settled or the step limit)",
    "settled": f"no robot centre moved more than {SETTLE_DISTANCE_M} m over {SETTLE_TICKS} ticks",
    "collisions": "contact onsets: a pair of robots touching at a tick that did not touch at the tick before",
    "worse": "a test that ended with a larger D_T/n than it started with",
    "runaway": (
        f"a live robot that ended farther than {RUNAWAY_DISTANCE_M} m from every other robot (if it started that far, "
        f"only when its nearest robot ended more than {RUNAWAY_GROWTH_M} m farther away); a failed robot never counts"
    ),
    "sd_over_seeds": "population sd of the per-seed mean final D_T/n",
    "guard": "runtime.guard.SafetyGuard between policy and wheels (isolation and obstacle stops)",
}


def grid_figure(task: str, cells: Sequence[Cell], path: Path) -> Path:
    """Final D_T/n against n: one panel per fault profile and guard setting; policy, rule, paper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from runtime.files import atomic_output

    order = {False: 0, True: 1, "fallback": 2}
    panels = sorted({(c.faults, c.guard) for c in cells}, key=lambda fg: (["none", "mild", "harsh"].index(fg[0]) if fg[0] in ("none", "mild", "harsh") else 9, order.get(fg[1], 3)))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    labels = list(dict.fromkeys(c.policy for c in cells))
    for ax, (faults, guard) in zip(axes[0], panels):
        for k, label in enumerate(labels):
            mine = [c for c in cells if c.policy == label and c.faults == faults and c.guard == guard]
            x = np.arange(len(mine)) + (k - (len(labels) - 1) / 2) * 0.18
            ax.errorbar(x, [c.final_discrepancy_per_robot for c in mine], yerr=[c.sd_over_seeds for c in mine], fmt="o", capsize=3, label=label)
        sizes = [c.n for c in cells if c.policy == labels[0] and c.faults == faults and c.guard == guard]
        paper = paper_rows(task)
        px = [i for i, n in enumerate(sizes) if n in paper]
        if px:
            ax.plot(px, [paper[sizes[i]]["final_discrepancy_per_robot"] for i in px], "k_", markersize=14, label="thesis")
        ax.set_xticks(range(len(sizes)), [str(n) for n in sizes])
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(bottom=0.0)  # D_T/n is never negative; sd bars below the mean are cut there
        ax.set_xlabel("robots")
        ax.set_title(f"faults {faults}, guard {setting_label(guard)}", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("final D_T/n (mean +- sd over seeds)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(task)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path

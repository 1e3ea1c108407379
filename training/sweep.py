"""``swarm-sweep``: many whole trainings (tasks x presets x seeds), each followed by its evaluation,
as Ray tasks on a local machine or a cluster, with one summary.

::

    plan = sweep_from_file("sweep.toml")            # or SweepPlan(tasks=..., presets=..., seeds=...)
    results = run_sweep(plan, Path("runs/sweep"), address=None)   # None: a local Ray
    write_summary(Path("runs/sweep"), plan, results)

Each run ``(task, preset, seed)`` trains into ``OUT/<task>/<preset>/seed-<seed>/`` exactly as
``swarm-train --task T --preset P --seed S --out ...`` would (``model.pt``, ``metrics.csv``,
checkpoints), then evaluates its ``model.pt`` on the plan's evaluation grid (``eval.json``, the
``swarm-eval`` format) and writes ``status.json`` last: ``done`` with its score, or ``failed``
with the one-line error.  A failed run does not stop the others.  Running the same sweep again
skips every run whose ``status.json`` says done and resumes a run that was cut off (its
checkpoint); failed runs are tried again.

The score of a run is the mean final D_T/n over the evaluation's cells (every size and fault
profile, the policy alone): lower is better, the number the shipped table reports.  Evaluate on
seeds you will not report (the default, 100-102, is the validation set ``scripts/ship_policies.py``
uses), so that picking the best preset does not pick on the reported figures.

Ray: each run is one task of one CPU; the head gathers results as they finish.  Every node needs
this package installed at the same path (the same virtual environment) and the output folder on a
shared file system, or each run folder stays on the node that ran it (the summary, built from the
results the tasks return, is complete either way).
"""

from __future__ import annotations

import json
import logging
import math
import time
import tomllib
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from runtime.cli_args import parse_int_list
from runtime.errors import ConfigError, SwarmError, check_known_keys
from runtime.files import atomic_write_text

__all__ = [
    "EvaluationPlan",
    "SweepPlan",
    "RunResult",
    "sweep_from_file",
    "check_plan",
    "run_sweep",
    "summarise",
    "write_summary",
    "format_table",
]

log = logging.getLogger(__name__)

#: evaluation run seeds by default: the validation seeds, never the ones a shipped table reports
DEFAULT_EVAL_SEEDS = (100, 101, 102)
STATUS_FILE = "status.json"


@dataclass(frozen=True)
class EvaluationPlan:
    """The evaluation every run gets (``swarm-eval`` settings; None = the thesis protocol's own)."""

    seeds: tuple[int, ...] = DEFAULT_EVAL_SEEDS
    faults: tuple[str, ...] = ("none",)
    robots: tuple[int, ...] | None = None  # None: the thesis' sizes of the task
    tests: int | None = None  # None: the thesis' tests per size
    max_steps: int | None = None  # None: max(1000, 60 n)

    def __post_init__(self) -> None:
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "faults", tuple(str(f) for f in self.faults))
        if self.robots is not None:
            object.__setattr__(self, "robots", tuple(int(r) for r in self.robots))
        if not self.seeds or not self.faults:
            raise ConfigError("the sweep's evaluation needs at least one seed and one fault profile")
        for name in ("tests", "max_steps"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConfigError(f"evaluation {name} must be an integer >= 1; got {value!r}")


@dataclass(frozen=True)
class SweepPlan:
    """Which trainings to run: every (task, preset, seed) combination, and how to evaluate them."""

    tasks: tuple[str, ...]
    presets: tuple[str, ...] = ("fast",)
    seeds: tuple[int, ...] = (1, 2, 3)
    evaluation: EvaluationPlan = field(default_factory=EvaluationPlan)

    def __post_init__(self) -> None:
        for name in ("tasks", "presets", "seeds"):
            values = tuple(getattr(self, name))
            if not values:
                raise ConfigError(f"a sweep needs at least one of {name}")
            if len(set(values)) != len(values):
                raise ConfigError(f"sweep {name} lists a value twice: {list(values)}")
            object.__setattr__(self, name, values)

    def runs(self) -> list[tuple[str, str, int]]:
        return [(t, p, s) for t in self.tasks for p in self.presets for s in self.seeds]


@dataclass(frozen=True)
class RunResult:
    """What one run of a sweep ended with (also its ``status.json``)."""

    task: str
    preset: str
    seed: int
    status: str  # "done" or "failed"
    score: float | None = None  # mean final D_T/n over the evaluation's cells (lower is better)
    error: str | None = None
    folder: str = ""
    train_wall_s: float = 0.0
    eval_wall_s: float = 0.0
    episodes: int = 0
    node: str = ""  # host name of the machine that ran it
    ray_node: str = ""  # the Ray node id that ran it (two nodes may share a host); "" outside Ray
    evaluation: dict[str, Any] = field(default_factory=dict)  # the EvaluationPlan the score is from
    skipped: bool = False  # already done before this sweep started (resume)


# ---- the plan ------------------------------------------------------------------------------------
_TOP_KEYS = ("tasks", "presets", "seeds", "evaluation")
_EVAL_KEYS = ("seeds", "faults", "robots", "tests", "max_steps")


def _int_list(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, str):
        return parse_int_list(value, where)
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,)
    if isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        return tuple(value)
    raise ConfigError(f"{where} must be a list of integers or a range like '1-5'; got {value!r}")


def _str_list(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise ConfigError(f"{where} must be a list of names; got {value!r}")


def plan_from_mapping(data: dict[str, Any], where: str = "sweep file") -> SweepPlan:
    """A :class:`SweepPlan` from a TOML-shaped mapping; unknown keys are refused with the closest valid one."""
    check_known_keys(data, _TOP_KEYS, where)
    if "tasks" not in data:
        raise ConfigError(f"the {where} needs 'tasks' (e.g. tasks = [\"dispersion\", \"chain\"])")
    evaluation = data.get("evaluation", {})
    if not isinstance(evaluation, dict):
        raise ConfigError(f"[evaluation] in the {where} must be a table")
    check_known_keys(evaluation, _EVAL_KEYS, f"{where} [evaluation]")
    eval_kwargs: dict[str, Any] = {}
    if "seeds" in evaluation:
        eval_kwargs["seeds"] = _int_list(evaluation["seeds"], "[evaluation] seeds")
    if "faults" in evaluation:
        eval_kwargs["faults"] = _str_list(evaluation["faults"], "[evaluation] faults")
    if "robots" in evaluation:
        eval_kwargs["robots"] = _int_list(evaluation["robots"], "[evaluation] robots")
    for name in ("tests", "max_steps"):
        if name in evaluation:
            eval_kwargs[name] = evaluation[name]
    kwargs: dict[str, Any] = {"tasks": _str_list(data["tasks"], "tasks"), "evaluation": EvaluationPlan(**eval_kwargs)}
    if "presets" in data:
        kwargs["presets"] = _str_list(data["presets"], "presets")
    if "seeds" in data:
        kwargs["seeds"] = _int_list(data["seeds"], "seeds")
    return SweepPlan(**kwargs)


def sweep_from_file(path: str | Path) -> SweepPlan:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"sweep file {path} is not valid TOML: {exc}") from None
    return plan_from_mapping(data, f"sweep file {path.name}")


def check_plan(plan: SweepPlan) -> None:
    """Refuse, before anything runs, a task, preset or fault profile that does not exist."""
    from sim_bridge.world.faults import load_fault_profile
    from training.config import load_preset

    for task in plan.tasks:
        for preset in plan.presets:
            load_preset(preset, task)  # names the valid tasks / presets when one is unknown
    for profile in plan.evaluation.faults:
        load_fault_profile(profile)
    if plan.evaluation.robots is not None:
        from sim_bridge.world.tasks import get_task

        for task in plan.tasks:
            for n in plan.evaluation.robots:
                get_task(task).validate_robot_count(n)


# ---- one run -------------------------------------------------------------------------------------
def run_folder(out: Path, task: str, preset: str, seed: int) -> Path:
    return out / task / preset / f"seed-{seed}"


def read_status(folder: Path) -> RunResult | None:
    try:
        data = json.loads((folder / STATUS_FILE).read_text())
        return RunResult(**data)
    except (OSError, ValueError, TypeError):
        return None


def _ray_node_id() -> str:
    """The id of the Ray node this process runs on; "" when it is no Ray worker."""
    import sys

    ray = sys.modules.get("ray")  # never import Ray here: a run outside a sweep must not need it
    if ray is None or not ray.is_initialized():
        return ""
    return str(ray.get_runtime_context().get_node_id())


def run_one(task: str, preset: str, seed: int, folder: str, evaluation: dict[str, Any], *,
            workers: int = 0, actor_priorities: bool = True) -> dict[str, Any]:
    """Train, evaluate and record one run; never raises (a failure is a ``failed`` result).

    Runs in a Ray worker (or in process); arguments and result are plain data so they cross
    process and machine boundaries. ``workers`` > 0 trains with that many actor processes
    (``swarm-train --workers N``; ``actor_priorities`` False stores their transitions at p_MAX);
    0 is the single-process, bit-reproducible runner.
    """
    import platform

    from training.config import load_preset
    from training.evaluate import GridConfig, evaluate_grid, summarise_cells, write_grid_json
    from training.runner import Trainer

    path = Path(folder)
    result = RunResult(task, preset, seed, "failed", folder=str(path), node=platform.node(), ray_node=_ray_node_id(),
                       evaluation=evaluation)
    started = time.monotonic()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        config = load_preset(preset, task, seed=seed)
        resume = (path / "checkpoint.pt").exists()
        if workers:
            from training.distributed import DistributedTrainer, WorkerConfig

            trainer: Trainer = DistributedTrainer(config, path, workers=WorkerConfig(workers=workers,
                                                                                     actor_priorities=actor_priorities),
                                                  resume=resume, force=not resume, progress=False)
        else:
            trainer = Trainer(config, path, resume=resume, force=not resume, progress=False)
        model = trainer.run()
        if model is None:
            raise SwarmError("training stopped before its last episode")
        result = replace(result, train_wall_s=time.monotonic() - started, episodes=len(trainer.metrics))
        eval_started = time.monotonic()
        plan = EvaluationPlan(**evaluation)
        grid = GridConfig(task=task, seeds=plan.seeds, faults=plan.faults, robots=plan.robots, tests=plan.tests,
                          max_steps=plan.max_steps)
        tests = evaluate_grid({"policy": str(model)}, grid, jobs=1)
        cells = [c for c in summarise_cells(task, tests) if c.policy == "policy"]
        score = float(sum(c.final_discrepancy_per_robot for c in cells) / len(cells))
        eval_wall_s = time.monotonic() - eval_started
        write_grid_json(path / "eval.json", grid, {"policy": {"path": str(model), "task": task, "format": "pt"}},
                        cells, tests, wall_s=eval_wall_s)
        result = replace(result, status="done", score=score, eval_wall_s=eval_wall_s)
    except Exception as exc:  # one run's failure must not end the sweep; its status says why
        detail = " ".join(str(exc).split()) or type(exc).__name__
        log.debug("run %s/%s/seed %d failed:\n%s", task, preset, seed, traceback.format_exc())
        result = replace(result, error=f"{type(exc).__name__}: {detail}", train_wall_s=time.monotonic() - started)
    try:
        atomic_write_text(path / STATUS_FILE, json.dumps(asdict(result), indent=1))
    except OSError as exc:
        log.warning("could not write %s: %s", path / STATUS_FILE, exc)
    return asdict(result)


# ---- the sweep -----------------------------------------------------------------------------------
def run_sweep(
    plan: SweepPlan,
    out: Path,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    on_result: Callable[[RunResult], None] | None = None,
) -> list[RunResult]:
    """Every run of ``plan`` as a Ray task (finished runs skipped); results in plan order."""
    from training.cluster import connect_ray

    out.mkdir(parents=True, exist_ok=True)
    results: dict[tuple[str, str, int], RunResult] = {}
    todo = []
    for task, preset, seed in plan.runs():
        folder = run_folder(out, task, preset, seed)
        previous = read_status(folder)
        # done, and scored by this plan's evaluation (another evaluation re-evaluates; training resumes as finished)
        if previous is not None and previous.status == "done" and previous.evaluation == _jsonish(plan.evaluation):
            results[(task, preset, seed)] = replace(previous, skipped=True)
            if on_result is not None:
                on_result(results[(task, preset, seed)])
        else:
            todo.append((task, preset, seed, folder))
    if todo:
        ray = connect_ray(address, num_cpus=num_cpus)
        remote = ray.remote(num_cpus=1, max_retries=0)(run_one)
        evaluation = asdict(plan.evaluation)
        pending = {
            remote.remote(task, preset, seed, str(folder.resolve()), evaluation): (task, preset, seed, folder)
            for task, preset, seed, folder in todo
        }
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            task, preset, seed, folder = pending.pop(done[0])
            try:
                result = RunResult(**ray.get(done[0]))
            except Exception as exc:  # the worker died (killed, out of memory): record it, go on
                detail = " ".join(str(exc).split())[:300]
                result = RunResult(task, preset, seed, "failed", error=f"{type(exc).__name__}: {detail}", folder=str(folder))
                if folder.is_dir():
                    atomic_write_text(folder / STATUS_FILE, json.dumps(asdict(result), indent=1))
            results[(task, preset, seed)] = result
            if on_result is not None:
                on_result(result)
    return [results[key] for key in plan.runs()]


def _jsonish(evaluation: EvaluationPlan) -> dict[str, Any]:
    """The plan as it reads back from a status.json (tuples become lists)."""
    return json.loads(json.dumps(asdict(evaluation)))


# ---- the summary ---------------------------------------------------------------------------------
def summarise(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """One row per (task, preset): runs done/failed, mean and sd (ddof 0) of the score over seeds, best run."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.task, r.preset), []).append(r)
    rows = []
    for (task, preset), runs in groups.items():
        done = [r for r in runs if r.status == "done" and r.score is not None]
        scores = [r.score for r in done]
        mean = sum(scores) / len(scores) if scores else math.nan
        sd = math.sqrt(sum((s - mean) ** 2 for s in scores) / len(scores)) if scores else math.nan
        best = min(done, key=lambda r: r.score) if done else None
        rows.append({
            "task": task, "preset": preset, "runs": len(runs), "done": len(done),
            "failed": [r.seed for r in runs if r.status != "done"],
            "mean_score": mean, "sd_score": sd, "scores": {str(r.seed): r.score for r in done},
            "best_seed": best.seed if best else None, "best_score": best.score if best else None,
            "best_folder": best.folder if best else None,
            "mean_train_wall_s": sum(r.train_wall_s for r in done) / len(done) if done else math.nan,
        })
    return rows


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    lines = [
        "| task | preset | runs done | final D_T/n mean (sd over seeds) | best run (seed: score) | failed seeds | train s/run |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        score = "-" if not r["done"] else f"{r['mean_score']:.3g} ({r['sd_score']:.2g})"
        best = "-" if r["best_seed"] is None else f"{r['best_seed']}: {r['best_score']:.3g}"
        failed = ", ".join(str(s) for s in r["failed"]) or "-"
        wall = "-" if not r["done"] else f"{r['mean_train_wall_s']:.0f}"
        lines.append(f"| {r['task']} | {r['preset']} | {r['done']}/{r['runs']} | {score} | {best} | {failed} | {wall} |")
    return "\n".join(lines)


def write_summary(out: Path, plan: SweepPlan, results: Sequence[RunResult], *, wall_s: float | None = None) -> dict[str, Path]:
    """``sweep_summary.json``, ``sweep_summary.md`` and ``sweep_summary.png`` in ``out``; their paths."""
    from runtime.files import atomic_output

    rows = summarise(results)
    payload = {
        "kind": "swarm-sweep summary",
        "plan": asdict(plan),
        "score": "mean final D_T/n over the evaluation's cells, policy alone (lower is better)",
        "wall_s": wall_s,
        "rows": rows,
        "runs": [asdict(r) for r in results],
    }
    paths = {"json": out / "sweep_summary.json", "table": out / "sweep_summary.md", "figure": out / "sweep_summary.png"}
    atomic_write_text(paths["json"], json.dumps(_finite(payload), indent=1))
    atomic_write_text(paths["table"], format_table(rows) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    width = 0.8 / max(1, len(presets))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(tasks) * max(1, len(presets)) ** 0.5), 3.8))
    for j, preset in enumerate(presets):
        xs, means, sds = [], [], []
        for i, task in enumerate(tasks):
            row = next((r for r in rows if r["task"] == task and r["preset"] == preset), None)
            if row is None or not row["done"]:
                continue
            xs.append(i + (j - (len(presets) - 1) / 2) * width)
            means.append(row["mean_score"])
            sds.append(row["sd_score"])
        ax.bar(xs, means, width, yerr=sds, capsize=3, label=preset)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("final D_T/n (mean +- sd over seeds)")
    ax.set_title("swarm-sweep: lower is better", fontsize=10)
    ax.legend(title="preset", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_output(paths["figure"]) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return paths


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value

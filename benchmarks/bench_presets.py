"""Wall time and evaluation of whole preset trainings: one process against ``--workers N``.

For each task and training seed this trains the preset twice -- the single-process runner
(``swarm-train``) and the actor/learner runner (``swarm-train --workers N``) -- and evaluates
both models the same way a sweep does (validation seeds 100-102, the thesis' sizes, no
faults: never the seeds a shipped table reports). It prints, per task, the training wall time
and the mean final D_T/n of each runner over the seeds, with the spread over seeds.

Runs are long (minutes each), so every run lives in its own folder under ``--out`` with a
``status.json``: an interrupted benchmark re-run skips what is finished and resumes the rest.
The wall time of a resumed run only counts the part after the resume; the table marks it.

    python benchmarks/bench_presets.py --tasks dispersion,chain --seeds 0-2 --workers 2
    python benchmarks/bench_presets.py --tasks square_lattice --seeds 0 --modes workers

Figures depend on what else runs on the machine: the script prints the load average before
and after each run; measure on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import asdict
from pathlib import Path

from training.sweep import EvaluationPlan, RunResult, _int_list, read_status, run_one

#: single: one process; workers: --workers N (Ape-X initial priorities from the actors);
#: workers-pmax: --workers N with new transitions at p_MAX, as the single-process runner stores them
MODES = ("single", "workers", "workers-pmax")


def _run(task: str, preset: str, seed: int, mode: str, workers: int, out: Path, evaluation: EvaluationPlan) -> RunResult:
    kind = {"single": "single", "workers": f"workers-{workers}", "workers-pmax": f"workers-{workers}-pmax"}[mode]
    folder = out / task / preset / kind / f"seed-{seed}"
    previous = read_status(folder)
    wanted = json.loads(json.dumps(asdict(evaluation)))
    if previous is not None and previous.status == "done" and previous.evaluation == wanted:
        return previous
    resumed = (folder / "checkpoint.pt").exists()
    load_before = os.getloadavg()[0]
    print(f"-- {task} {preset} seed {seed} {mode}{'' if mode == 'single' else f' x{workers}'}"
          f"{' (resumed)' if resumed else ''}: load {load_before:.2f} ...", flush=True)
    result = RunResult(**run_one(task, preset, seed, str(folder), asdict(evaluation),
                                 workers=0 if mode == "single" else workers, actor_priorities=mode == "workers"))
    note = {"load_before": load_before, "load_after": os.getloadavg()[0], "resumed": resumed}
    (folder / "bench.json").write_text(json.dumps(note))
    print(f"   {result.status}: train {result.train_wall_s:.0f} s, eval {result.eval_wall_s:.0f} s, "
          f"score {result.score if result.score is None else round(result.score, 3)}, load after {note['load_after']:.2f}"
          + (f", error {result.error}" if result.error else ""), flush=True)
    return result


def _spread(values: list[float]) -> str:
    if not values:
        return "-"
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:.3g} +- {sd:.2g}"


def _runaway_robots(run: RunResult) -> int:
    """Robots that drove away in the run's evaluation (one such robot dominates a mean D_T/n)."""
    try:
        cells = json.loads((Path(run.folder) / "eval.json").read_text())["cells"]
    except (OSError, ValueError, KeyError):
        return 0
    return sum(int(c.get("runaway_robots", 0)) for c in cells)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="dispersion,chain,square_lattice,aggregation")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--seeds", default="0-2", help="training seeds, e.g. 0-2")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--modes", default="single,workers", help=f"comma-separated, of {', '.join(MODES)}")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-presets"))
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    seeds = _int_list(args.seeds, "--seeds")
    modes = [m for m in args.modes.split(",") if m]
    if any(m not in MODES for m in modes):
        print(f"bench_presets: error: --modes takes {', '.join(MODES)}; got {args.modes}", file=sys.stderr)
        return 2
    evaluation = EvaluationPlan()
    results: dict[tuple[str, str], list[RunResult]] = {}
    started = time.monotonic()
    for task in tasks:
        for seed in seeds:
            for mode in modes:
                results.setdefault((task, mode), []).append(
                    _run(task, args.preset, seed, mode, args.workers, args.out, evaluation))
    print(f"\npreset {args.preset}, training seeds {list(seeds)}, evaluation seeds {list(evaluation.seeds)} "
          f"(faults {', '.join(evaluation.faults)}, the thesis' sizes); {os.cpu_count()} cores; "
          f"this invocation {time.monotonic() - started:.0f} s")
    print("| task | runner | runs done | train wall s (each) | mean final D_T/n over seeds | each run's | runaway robots (each run) |")
    print("|---|---|---|---|---|---|---|")
    for (task, mode), runs in results.items():
        done = [r for r in runs if r.status == "done"]
        walls = ", ".join(f"{r.train_wall_s:.0f}" for r in done)
        runner = {"single": "1 process", "workers": f"--workers {args.workers}",
                  "workers-pmax": f"--workers {args.workers}, new at p_MAX"}[mode]
        scores = [r.score for r in done if r.score is not None]
        each = ", ".join(f"{v:.3g}" for v in scores)
        runaways = ", ".join(str(_runaway_robots(r)) for r in done)
        print(f"| {task} | {runner} | {len(done)}/{len(runs)} | {walls} | {_spread(scores)} | {each} | {runaways} |")
    return 0 if all(r.status == "done" for runs in results.values() for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())

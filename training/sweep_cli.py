"""``swarm-sweep``: whole trainings over tasks x presets x seeds, each evaluated, on Ray (see :mod:`training.sweep`)."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from runtime.cli_args import EXIT_INTERNAL, command, command_parser, parse_int_list, positive_int, setup_logging
from runtime.errors import ConfigError

PROG = "swarm-sweep"

EPILOG = """\
a sweep file (TOML; every key optional but tasks):
  tasks = ["dispersion", "chain"]
  presets = ["fast"]                 # training/presets/<name>/
  seeds = "1-5"                      # training run seeds, or a list
  [evaluation]                       # swarm-eval settings for every run's model.pt
  seeds = [100, 101, 102]            # evaluation seeds (default: the validation seeds 100-102)
  faults = ["none", "mild"]
  robots = "3-9"                     # default: the thesis' sizes
  tests = 5                          # per size and seed (default: the thesis')
  max_steps = 600

examples:
  swarm-sweep --tasks dispersion,chain --presets fast --seeds 1-5 --out runs/sweep
  swarm-sweep sweep.toml --out runs/sweep --ray 10.0.0.5:6379     # on a cluster (ray start --head there)
  swarm-sweep sweep.toml --out runs/sweep                         # again: finished runs are skipped

Each run writes OUT/<task>/<preset>/seed-<seed>/ (model.pt, metrics.csv, eval.json, status.json);
the summary is OUT/sweep_summary.{md,json,png}: per task and preset the mean and sd over seeds of
the score (mean final D_T/n over the evaluation's cells; lower is better) and the best run.
Exit 0 when every run is done, 1 when any failed (the others still ran), 2 for refused input.
"""


def _parser():
    p = command_parser(PROG, "Train and evaluate every (task, preset, seed) of a sweep as Ray tasks; one summary.",
                       epilog=EPILOG, quiet_help="warnings and errors only, no line per finished run")
    p.add_argument("sweep", nargs="?", type=Path, help="a sweep file (TOML); or give --tasks/--presets/--seeds")
    p.add_argument("--out", type=Path, required=True, help="sweep folder (created; a re-run resumes it)")
    p.add_argument("--tasks", help="comma-separated tasks (overrides the file's)")
    p.add_argument("--presets", help="comma-separated presets, e.g. fast,paper (default fast)")
    p.add_argument("--seeds", help="training seeds, e.g. 1-5 (default 1-3)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="a Ray cluster (HOST:PORT, ray://HOST:PORT or auto); default: a local Ray on this machine")
    p.add_argument("--cpus", type=positive_int, default=None, metavar="N", help="local Ray: use at most N CPUs (runs at a time)")
    return p


@command(PROG, sigterm=True)
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args, default=logging.WARNING)
    from training.sweep import SweepPlan, check_plan, format_table, run_sweep, summarise, sweep_from_file, write_summary

    fields: dict = {}
    if args.sweep is not None:
        base = sweep_from_file(args.sweep)
        fields = {"tasks": base.tasks, "presets": base.presets, "seeds": base.seeds, "evaluation": base.evaluation}
    elif args.tasks is None:
        raise ConfigError("give a sweep file or --tasks (e.g. --tasks dispersion,chain --seeds 1-3)")
    if args.tasks is not None:  # flags override the file
        fields["tasks"] = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if args.presets is not None:
        fields["presets"] = tuple(p.strip() for p in args.presets.split(",") if p.strip())
    if args.seeds is not None:
        fields["seeds"] = parse_int_list(args.seeds, "--seeds")
    plan = SweepPlan(**fields)
    if args.cpus is not None and args.cpus < 1:
        raise ConfigError(f"--cpus must be >= 1; got {args.cpus}")
    if args.cpus is not None and args.ray is not None:
        raise ConfigError("--cpus caps a local Ray; a cluster (--ray) uses what its nodes offer")
    check_plan(plan)
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} is a file; give a folder")
    if not args.out.parent.is_dir():
        args.out.parent.mkdir(parents=True, exist_ok=True)

    runs = plan.runs()
    finished = [0]

    def on_result(r) -> None:
        finished[0] += 1
        if args.quiet:
            return
        what = "skipped (done before)" if r.skipped else (
            f"done, score {r.score:.3g}, {r.train_wall_s:.0f} s training" if r.status == "done" else f"FAILED: {r.error}"
        )
        print(f"[{finished[0]}/{len(runs)}] {r.task} {r.preset} seed {r.seed}: {what}", flush=True)

    started = time.monotonic()
    results = run_sweep(plan, args.out, address=args.ray, num_cpus=args.cpus, on_result=on_result)
    wall_s = time.monotonic() - started
    paths = write_summary(args.out, plan, results, wall_s=wall_s)
    print(format_table(summarise(results)))
    failed = [r for r in results if r.status != "done"]
    print(f"{len(results) - len(failed)}/{len(results)} runs done in {wall_s:.0f} s; summary {paths['table']}, "
          f"{paths['json']}, {paths['figure']}")
    if failed:
        print(f"{PROG}: error: {len(failed)} run(s) failed; see their status.json (run again to retry them)",
              file=sys.stderr)
        return EXIT_INTERNAL
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

"""``swarm-train`` and ``swarm-eval`` command lines."""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

from runtime.cli_args import (
    EXIT_INTERRUPTED, command, command_parser, fail, interrupt_exit_code, non_negative_int, positive_int, setup_logging,
)
from runtime.errors import ConfigError, SwarmError

log = logging.getLogger("swarm")

PPO = "ppo"
#: the learners of ``swarm-train --algo`` (ddqn: the thesis', the default)
ALGOS = ("ddqn", PPO)


@command("swarm-train", sigterm=True)
def train_main(argv: list[str] | None = None) -> int:
    parser = command_parser(
        "swarm-train", "Train a swarm policy in the PyBullet twin: the thesis' multi-stage Double DQN (--algo ddqn, "
        "the default) or shared-parameter PPO over several swarms (--algo ppo).",
        quiet_help="warnings and errors only, no progress bars",
    )
    parser.add_argument("--algo", default=None, metavar="ALGO",
                        help=f"the learner: {', '.join(ALGOS)} (default ddqn, the thesis'; ppo trains the presets in "
                             "training/presets/ppo/, one process, bit-reproducible per seed)")
    parser.add_argument("--task", help="dispersion, square_lattice, aggregation, chain (or a registered task)")
    parser.add_argument("--preset", default=None,
                        help="committed preset: fast (default; with --algo ppo: ppo), paper (the thesis' recipe with "
                             "its one documented departure, docs/paper_recipe.md), paper-raw (the thesis' recipe as "
                             "printed; does not train in this twin), tiny")
    parser.add_argument("--config", type=Path, help="a TOML file with the shape of the presets (instead of --preset)")
    parser.add_argument("--seed", type=non_negative_int, default=None, help="overrides the preset's seed")
    parser.add_argument("--expert", default=None, metavar="NAME",
                        help="learn from an expert first (DAgger with DQfD's losses), then the preset's RL stages: "
                             "global (the task's centralised expert, which reads the twin's ground truth), rule "
                             "(the task's rule), global:<task> or rule:<task>[:key=value,...]; the preset's [expert] "
                             "table (or the default recipe) says how; see training/imitation.py")
    parser.add_argument("--out", type=Path, required=True, help="output folder (metrics.csv, checkpoint, model.pt, plots)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--force", action="store_true", help="overwrite a finished or different run in --out")
    parser.add_argument("--max-episodes", type=positive_int, default=None, help="stop after this many episodes (checkpointed)")
    parser.add_argument("--workers", type=non_negative_int, default=None, metavar="N",
                        help="actor processes that play episodes while this process learns (default 0: one process, "
                             "bit-reproducible); with workers a run is NOT bit-reproducible, and so far it trains WORSE "
                             "(fast presets, seeds 0-2: 4 of 6 dispersion/chain runs left a robot that drives away, 0 "
                             "of 6 in one process): train policies you ship in one process (README). With --ray: the "
                             "number of Ray actors (default: the cluster's CPUs less one)")
    parser.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS",
                        help="run the actors on Ray: a local Ray without ADDRESS, else the cluster at ADDRESS "
                             "(HOST:PORT, ray://HOST:PORT or auto); needs the cluster extra")
    args = parser.parse_args(argv)
    setup_logging(args)
    if args.algo is not None and args.algo not in ALGOS:
        return fail("swarm-train", f"unknown --algo {args.algo!r}; valid: {', '.join(ALGOS)}")
    if args.workers is not None and args.workers < 0:
        return fail("swarm-train", f"--workers must be >= 0 (0: one process); got {args.workers}")
    if args.ray is not None and args.workers == 0:
        return fail("swarm-train", "--ray needs actors: give --workers N >= 1 or leave --workers out")
    if args.workers is not None and args.workers > (os.cpu_count() or 1):
        log.warning("--workers %d is more than this machine's %d cores: the actors and the learner will share them",
                    args.workers, os.cpu_count() or 1)
    trainer = None
    try:
        from training.config import load_config_file, load_preset
        from training.runner import Trainer

        if args.config is not None and args.preset is not None:
            return fail("swarm-train", "give either --preset or --config, not both")
        algo = args.algo or (checkpoint_algo(args.out) if args.resume else "ddqn")
        if algo == PPO:
            if args.expert is not None:
                return fail("swarm-train", "--expert seeds --algo ddqn runs (training/imitation.py); --algo ppo has no "
                                           "expert phase (its learner can call training.experts itself)")
            return _train_ppo(args)
        if args.config is not None:
            config = load_config_file(args.config, seed=args.seed)
            if args.task is not None and args.task != config.task:
                return fail("swarm-train", f"--task {args.task} differs from the config file's task {config.task!r}")
        else:
            if args.task is None:
                return fail("swarm-train", "--task is required with a preset")
            config = load_preset(args.preset or "fast", args.task, seed=args.seed)
        if args.expert is not None:
            config = _with_expert(config, args.expert)
        if (args.ray is not None or args.workers) and (config.expert is not None or config.shaping is not None
                                                       or config.learner.n_step > 1):
            return fail("swarm-train", "an [expert], [shaping] or n_step > 1 trains in one process only; "
                                       "leave out --workers and --ray")
        if args.ray is None and not args.workers:
            trainer = Trainer(config, args.out, resume=args.resume, force=args.force, progress=not args.quiet)
        else:
            from training.distributed import DistributedTrainer, WorkerConfig

            workers = WorkerConfig(workers=args.workers, use_ray=args.ray is not None,
                                   ray_address=args.ray if isinstance(args.ray, str) else None)
            trainer = DistributedTrainer(config, args.out, workers=workers, resume=args.resume, force=args.force,
                                         progress=not args.quiet)
        model = trainer.run(max_episodes=args.max_episodes)
    except SwarmError as exc:
        return fail("swarm-train", str(exc))
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (SLURM, systemd, docker stop): the same clean stop
        print(_interrupted_line(trainer, exc), file=sys.stderr)
        return interrupt_exit_code(exc)
    if model is None:
        again = "" if args.workers is None else f" --workers {args.workers}"
        if args.ray is not None:
            again += " --ray" if args.ray is True else f" --ray {args.ray}"
        print(f"stopped after --max-episodes;{_partial_model_note(trainer)} "
              f"continue with: swarm-train --out {args.out} --task {config.task} --resume{again}")
        return 0
    summary = trainer.metrics[-1]
    print(f"model: {model}  ({len(trainer.metrics)} episodes, {summary.wall_s:.0f} s)")
    return 0


def checkpoint_algo(out: Path) -> str:
    """The learner of the run in ``out`` (its checkpoint says ``algo``; DDQN checkpoints predate the key)."""
    path = out / "checkpoint.pt"
    if not path.is_file():
        return "ddqn"  # the runner names what is missing
    import torch

    try:
        return str(torch.load(path, map_location="cpu", weights_only=True).get("algo", "ddqn"))
    except Exception:
        return "ddqn"  # unreadable: the runner's own message says so


def _train_ppo(args) -> int:
    """``--algo ppo``: the PPO presets or a PPO config file, one process."""
    from training.ppo.config import PRESET, load_ppo_config_file, load_ppo_preset
    from training.ppo.runner import PPOTrainer

    if args.workers or args.ray is not None:
        return fail("swarm-train", "--algo ppo steps its swarms in one process ([ppo] swarms); --workers and --ray are "
                                   "for --algo ddqn")
    if args.preset not in (None, PRESET):
        return fail("swarm-train", f"--algo ppo trains the {PRESET!r} presets (training/presets/{PRESET}/<task>.toml) or "
                                   f"a --config file; --preset {args.preset} is a DDQN preset")
    if args.config is not None:
        config = load_ppo_config_file(args.config, seed=args.seed)
        if args.task is not None and args.task != config.task:
            return fail("swarm-train", f"--task {args.task} differs from the config file's task {config.task!r}")
    else:
        if args.task is None:
            return fail("swarm-train", "--task is required with a preset")
        config = load_ppo_preset(args.task, seed=args.seed)
    trainer = PPOTrainer(config, args.out, resume=args.resume, force=args.force, progress=not args.quiet)
    try:
        model = trainer.run(max_episodes=args.max_episodes)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (SLURM, systemd, docker stop): the same clean stop
        print(_interrupted_line(trainer, exc), file=sys.stderr)
        return interrupt_exit_code(exc)
    if model is None:
        print(f"stopped after --max-episodes;{_partial_model_note(trainer)} "
              f"continue with: swarm-train --algo ppo --out {args.out} --task {config.task} --resume")
        return 0
    print(f"model: {model}  ({trainer.episodes_planned} episodes in {len(trainer.metrics)} PPO updates, "
          f"{trainer.metrics[-1].wall_s:.0f} s)")
    return 0


def _with_expert(config, name: str):
    """``config`` learning from the expert ``name`` (checked against the task; one-line errors)."""
    import dataclasses

    from training.experts import load_expert
    from training.imitation import ExpertConfig

    load_expert(name, config.task)  # an unknown name or another task's expert: ConfigError, exit 2
    if not config.stages:
        raise ConfigError(f"--expert seeds the RL stages of a preset; {config.preset} has no RL stage ([[stages]]) to "
                          "seed (an imitation-only config names its expert in its [expert] table)")
    expert = dataclasses.replace(config.expert, name=name) if config.expert is not None else ExpertConfig(name=name)
    return dataclasses.replace(config, expert=expert)


def _interrupted_line(trainer, exc: BaseException) -> str:
    """What Ctrl-C or SIGTERM left: the files stay as the last checkpoint wrote them.

    ``model.pt``, ``metrics.csv`` and ``checkpoint.pt`` then agree (k episodes each) and
    ``--resume`` continues bit-exactly from there; the episodes since that checkpoint are lost
    (at most ``checkpoint_every_episodes`` - 1 and the one in flight).
    """
    stopped = "terminated (SIGTERM)" if interrupt_exit_code(exc) != EXIT_INTERRUPTED else "interrupted"
    if trainer is not None and not (trainer.out_dir / "checkpoint.pt").exists():
        return f"swarm-train: {stopped}; nothing was checkpointed yet, so there is nothing to resume"
    return f"swarm-train: {stopped};{_partial_model_note(trainer)} continue with --resume"


def _partial_model_note(trainer) -> str:
    """' partial model: PATH (k of N episodes);' for the stop message ('' when there is none)."""
    if trainer is None:
        return ""
    path = trainer.out_dir / "model.pt"
    if not path.exists():
        return ""
    done = _episodes_in(path)
    if done is None:
        done = getattr(trainer, "episodes_done", len(trainer.metrics))  # a PPO run's rows are updates, not episodes
    return f" partial model: {path} ({done} of {trainer.episodes_planned} episodes);"


def _episodes_in(path: Path) -> int | None:
    """``episodes_done`` of a model.pt on disk (what the message must name, not the run's memory)."""
    try:
        import torch

        return int(torch.load(path, weights_only=True, map_location="cpu")["episodes_done"])
    except (OSError, RuntimeError, KeyError, TypeError, ValueError):
        return None


EVAL_EPILOG = """\
examples:
  swarm-eval --model models/dispersion.pt                          # thesis protocol, seed 0, vs the rule and the paper
  swarm-eval --model runtime/models/chain.onnx --seeds 1-5 --faults none,mild,harsh --robots 3-9,20,50 --jobs 2
  swarm-eval --model rule:aggregation --seeds 1-5                  # a rule baseline on its own
  swarm-eval --model models/chain.pt --guard both --json chain.json --figure chain.png

columns: faults = fault profile; guard = safety guard off/on/fallback; n = robots; tests = tests of the cell
(every seed); init = mean D_T/n at the start; mean/median/worst = final D_T/n over every seed's tests;
sd = sd of the per-seed means; settled = share of tests that settled before the step limit;
coll = collision onsets (all seeds); worse = tests that ended above their start; run = runaway robots
(ended > 2 m from every other robot); fb/rob = ticks per robot and test the fallback's rule drove;
rule ... = the same figures of the task's rule policy;
paper = the thesis' final D_T/n and collisions (Tables 6.6-6.9); <=paper, <=rule = mean at or below it.
"""


def _eval_epilog() -> str:
    """The examples and columns, then the terms every episode table uses (D_T/n, settled, collision onset)."""
    from sim_bridge.world.glossary import EPISODE_TERMS, help_section

    return EVAL_EPILOG + "\n" + help_section("terms", EPISODE_TERMS)


@command("swarm-eval", sigterm=True)
def eval_main(argv: list[str] | None = None) -> int:
    prog = "swarm-eval"
    parser = command_parser(
        prog,
        "Evaluate a policy on the thesis protocol (random starts, greedy actions, until settled) "
        "over seeds, fault profiles and sizes, beside the rule baseline and the paper.",
        epilog=_eval_epilog(), quiet_help="warnings and errors only, no progress bar",
    )
    parser.add_argument("--model", required=True,
                        help="model.pt (swarm-train), model.onnx (swarm-export), a C export folder (swarm-export "
                             "--target c99), a rule: rule:dispersion, rule:chain, ..., or a centralised expert "
                             "(reads the twin's ground truth; a bar, not deployable): global:dispersion, global:chain, ...")
    parser.add_argument("--task", default=None, help="task to evaluate (default: the model's own)")
    parser.add_argument("--json", type=Path, default=None, help="write every cell and every test here")
    parser.add_argument("--figure", type=Path, default=None, help="write the comparison figure (PNG) here")
    parser.add_argument("--robots", default=None, help="sizes, e.g. 3-9, 4,6,8,9 or 3-9,20,50 (default: the paper's)")
    parser.add_argument("--tests", type=positive_int, default=None, help="tests per size and seed (default: the paper's; 5 elsewhere)")
    parser.add_argument("--seeds", default=None, help="run seeds, e.g. 1-5 or 0,3,7 (default 0)")
    parser.add_argument("--seed", type=non_negative_int, default=None, help="one run seed (same as --seeds S)")
    parser.add_argument("--faults", default="none", help="fault profiles, comma-separated: none, mild, harsh or TOML files")
    parser.add_argument("--guard", default="off",
                        help="the runtime's safety guard between policy and wheels: off (default: the policy alone), on, "
                             "fallback (the task's rule acts instead of a stop while the guard's condition holds), "
                             "both (off,on), all (off,on,fallback) or a comma list, each its own cells")
    parser.add_argument("--baseline", default="rule", help="rule (the task's rule policy, default), none, or a rule: name")
    parser.add_argument("--max-steps", type=positive_int, default=None, help="step limit per test (default max(1000, 60 n))")
    parser.add_argument("--jobs", type=positive_int, default=1, help="processes to spread the tests over (default 1)")
    parser.add_argument("--figures", type=Path, default=None, help="folder for top-view figures of the first seed's tests")
    parser.add_argument("--animation", type=Path, default=None, metavar="FILE.gif|mp4",
                        help="write the table's first test (the policy, first fault profile, guard, seed and size, "
                             "test 1) as an animation: GIF, or MP4 with ffmpeg")
    parser.add_argument("--tail", type=Path, default=None, metavar="DIR",
                        help="also find the tail: classify every test's stuck or lost robots (training.tail), print the "
                             "failure classes and write DIR/<task>.tail.json and the worst tests of each cell in full")
    parser.add_argument("--tail-worst", type=positive_int, default=3, metavar="K", help="with --tail: tests per cell written in full (default 3)")
    args = parser.parse_args(argv)
    setup_logging(args, default=logging.WARNING)
    try:
        from runtime.cli_args import parse_int_list
        from runtime.files import check_output_path
        from runtime.rules import is_rule_spec, load_rule, rule_names
        from training.evaluate import (
            EvalConfig, GridConfig, InterruptedGrid, evaluate, evaluate_grid, format_grid_table, grid_figure, load_policy,
            parse_guards, parse_robot_range, summarise_cells, write_grid_json,
        )

        if args.seed is not None and args.seeds is not None:
            return fail(prog, "give --seeds or --seed, not both")
        seeds = parse_int_list(args.seeds, "--seeds") if args.seeds is not None else (args.seed if args.seed is not None else 0,)
        for flag, value in (("--jobs", args.jobs), ("--tests", args.tests), ("--max-steps", args.max_steps)):
            if value is not None and value < 1:
                return fail(prog, f"{flag} must be >= 1; got {value}")
        faults = tuple(f.strip() for f in args.faults.split(",") if f.strip())
        if not faults:
            return fail(prog, "--faults names no profile; give e.g. none or none,mild,harsh")
        policy, model_info = load_policy(args.model, args.task)
        from training.partial import partial_note, training_summary_of

        if (note := partial_note(training_summary_of(policy), args.model)) is not None:
            log.warning("%s", note)
            model_info["partial"] = True
        task = args.task or model_info["task"]
        specs = {"policy": str(args.model)}
        models = {"policy": model_info}
        if args.baseline != "none":
            baseline = f"rule:{task}" if args.baseline == "rule" else args.baseline
            if not is_rule_spec(baseline):
                return fail(prog, f"--baseline must be rule, none or one of {', '.join(rule_names())}; got {args.baseline!r}")
            rule = load_rule(baseline)
            if baseline != str(args.model):
                specs["rule"] = baseline
                models["rule"] = {"path": rule.path, "task": rule.task, "format": "rule"}
        for path in (args.json, args.figure):
            if path is not None:
                check_output_path(path)
        if args.animation is not None:
            from sim_bridge.world.animation import check_animation_path

            check_animation_path(args.animation)
        grid = GridConfig(
            task=task, seeds=seeds, faults=faults,
            robots=parse_robot_range(args.robots) if args.robots else None,
            tests=args.tests, max_steps=args.max_steps,
            guards=parse_guards(args.guard),
        )
        started = time.monotonic()
        if args.tail is None:
            try:
                results = evaluate_grid(specs, grid, jobs=args.jobs, progress=not args.quiet)
            except InterruptedGrid as stop:
                return _interrupted_evaluation(prog, stop, task, specs, grid, models, args.json,
                                               wall_s=time.monotonic() - started)
        else:
            from training.tail import class_table, run_tail, worst_units, write_tail_json, write_worst

            if args.tail_worst < 0:
                return fail(prog, f"--tail-worst must be >= 0; got {args.tail_worst}")
            results, tail = run_tail(specs, grid, jobs=args.jobs, progress=not args.quiet)
            tail_table = class_table(results, tail)
            worst = write_worst(specs, grid, worst_units(results, args.tail_worst), args.tail / "worst")
            write_tail_json(args.tail / f"{task}.tail.json", task, grid, models, tail_table, tail, worst)
        wall_s = time.monotonic() - started
        cells = summarise_cells(task, results)
        if args.figures is not None:
            _phase(args, f"top-view figures of seed {seeds[0]}'s tests into {args.figures}")
            args.figures.mkdir(parents=True, exist_ok=True)
            evaluate(policy, EvalConfig(task=task, robots=grid.robots, tests=args.tests, seed=seeds[0], faults=faults[0],
                                        max_steps=args.max_steps), figures_dir=args.figures)
        if args.animation is not None:
            from training.eval_animation import animate_first_test

            _phase(args, f"the animation {args.animation}")
            animation, animated = animate_first_test(policy, grid, args.animation)
    except SwarmError as exc:
        return fail(prog, str(exc))
    print(format_grid_table(task, cells, baseline="rule" if "rule" in specs else None))
    print(f"{len(results)} tests in {wall_s:.0f} s ({args.jobs} job{'s' if args.jobs > 1 else ''})")
    if args.tail is not None:
        from training.tail import format_tail_table

        print(format_tail_table(task, tail_table, specs))
        print(f"wrote {args.tail / f'{task}.tail.json'} and {len(worst)} worst tests under {args.tail / 'worst'}")
    if args.json is not None:
        write_grid_json(args.json, grid, models, cells, results, wall_s=wall_s)
        print(f"wrote {args.json}")
    if args.figure is not None:
        grid_figure(task, cells, args.figure)
        print(f"wrote {args.figure}")
    if args.animation is not None:
        print(f"wrote {animation} (n={animated.n}, seed {animated.run_seed}, test 1, faults {animated.faults}: "
              f"D_T/n {animated.initial_discrepancy_per_robot:.2f} -> {animated.final_discrepancy_per_robot:.2f})")
    return 0


def _phase(args, what: str) -> None:
    """One stderr line before a phase that is silent for tens of seconds (not with -q)."""
    if not args.quiet:
        print(f"swarm-eval: writing {what} ...", file=sys.stderr, flush=True)


def _interrupted_evaluation(prog: str, stop, task: str, specs: dict, grid, models: dict, json_path: Path | None,
                            *, wall_s: float) -> int:
    """Ctrl-C or SIGTERM during the tests: the table and JSON of the tests that finished, marked partial."""
    from training.evaluate import format_grid_table, summarise_cells, write_grid_json

    done, planned = len(stop.results), stop.planned
    stopped = "terminated (SIGTERM)" if interrupt_exit_code(stop.cause) != EXIT_INTERRUPTED else "interrupted"
    if done:
        cells = summarise_cells(task, stop.results)
        print(f"PARTIAL: {done} of {planned} tests finished before the run was {stopped.split()[0]}; "
              "cells may hold fewer tests than planned")
        print(format_grid_table(task, cells, baseline="rule" if "rule" in specs else None))
        if json_path is not None:
            write_grid_json(json_path, grid, models, cells, stop.results, wall_s=wall_s, interrupted=(done, planned))
            print(f"wrote {json_path} (partial: {done} of {planned} tests)")
    print(f"{prog}: {stopped} after {done} of {planned} tests", file=sys.stderr)
    return interrupt_exit_code(stop.cause)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(train_main())

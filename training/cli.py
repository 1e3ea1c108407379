"""``swarm-train`` and ``swarm-eval`` command lines."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from runtime.errors import SwarmError

log = logging.getLogger("swarm")


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def train_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="swarm-train",
        description="Train a swarm policy with the thesis' multi-stage Double DQN in the PyBullet twin.",
    )
    parser.add_argument("--task", help="dispersion, square_lattice, aggregation, chain (or a registered task)")
    parser.add_argument("--preset", default=None, help="committed preset: paper or fast (default fast)")
    parser.add_argument("--config", type=Path, help="a TOML file with the shape of the presets (instead of --preset)")
    parser.add_argument("--seed", type=int, default=None, help="overrides the preset's seed")
    parser.add_argument("--out", type=Path, required=True, help="output folder (metrics.csv, checkpoint, model.pt, plots)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--force", action="store_true", help="overwrite a finished or different run in --out")
    parser.add_argument("--max-episodes", type=int, default=None, help="stop after this many episodes (checkpointed)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if not args.quiet else logging.WARNING, format="%(message)s")
    try:
        from training.config import load_config_file, load_preset
        from training.runner import Trainer

        if args.config is not None and args.preset is not None:
            return _fail("give either --preset or --config, not both")
        if args.config is not None:
            config = load_config_file(args.config, seed=args.seed)
            if args.task is not None and args.task != config.task:
                return _fail(f"--task {args.task} differs from the config file's task {config.task!r}")
        else:
            if args.task is None:
                return _fail("--task is required with a preset")
            config = load_preset(args.preset or "fast", args.task, seed=args.seed)
        trainer = Trainer(config, args.out, resume=args.resume, force=args.force, progress=not args.quiet)
        model = trainer.run(max_episodes=args.max_episodes)
    except SwarmError as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print("interrupted: continue with --resume", file=sys.stderr)
        return 130
    if model is None:
        print(f"stopped after --max-episodes; continue with: swarm-train --out {args.out} --task {config.task} --resume")
        return 0
    summary = trainer.metrics[-1]
    print(f"model: {model}  ({len(trainer.metrics)} episodes, {summary.wall_s:.0f} s)")
    return 0


def eval_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="swarm-eval",
        description="Evaluate a policy on the thesis protocol (random starts, greedy actions, until settled).",
    )
    parser.add_argument("--model", type=Path, required=True, help="model.pt from swarm-train (or model.onnx from swarm-export)")
    parser.add_argument("--task", default=None, help="task to evaluate (default: the model's own)")
    parser.add_argument("--json", type=Path, default=None, help="write the rows and per-test results here")
    parser.add_argument("--robots", default=None, help="sizes, e.g. 3-9 or 4,6,8,9 (default: the paper's)")
    parser.add_argument("--tests", type=int, default=None, help="tests per size (default: the paper's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--faults", default="none", help="fault profile: none, mild, harsh or a TOML file")
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--figures", type=Path, default=None, help="folder for top-view figures (5 snapshots per test)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        from runtime.files import check_output_path
        from training.evaluate import EvalConfig, evaluate, format_table, parse_robot_range, write_json

        policy, model_info = _load_policy(args.model, args.task)
        task = args.task or model_info["task"]
        if args.json is not None:
            check_output_path(args.json)
        if args.figures is not None:
            args.figures.mkdir(parents=True, exist_ok=True)
        config = EvalConfig(
            task=task,
            robots=parse_robot_range(args.robots) if args.robots else None,
            tests=args.tests,
            seed=args.seed,
            faults=args.faults,
            max_steps=args.max_steps,
        )
        rows, results = evaluate(policy, config, figures_dir=args.figures)
    except SwarmError as exc:
        return _fail(str(exc))
    print(format_table(task, rows))
    if args.json is not None:
        write_json(args.json, config, model_info, rows, results)
        print(f"wrote {args.json}")
    return 0


def _load_policy(path: Path, task: str | None):
    """A policy with q_values() from a .pt (torch) or .onnx (onnxruntime, no torch) file."""
    from runtime.errors import ConfigError

    if not path.exists():
        raise ConfigError(f"model file {path} does not exist")
    if path.suffix == ".onnx":
        from runtime.policy import OnnxPolicy

        policy = OnnxPolicy(path)
        if task is not None and policy.task and policy.task != task:
            raise ConfigError(f"{path} is a {policy.task!r} model, not {task!r}")
        return policy, {"path": str(path), "task": policy.task, "format": "onnx", "fingerprint": policy.contract_fingerprint}
    from training.model_io import TorchPolicy, load_model

    model = load_model(path, task=task)
    return TorchPolicy(model), {"path": str(path), "task": model.task, "format": "pt", "preset": model.preset, "seed": model.seed}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(train_main())

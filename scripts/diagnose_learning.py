"""Train a preset with overrides and print what the learner does, one line per episode.

Why: ``--preset paper`` diverged in this twin and nobody knew which setting was to blame.  This
runs the real :class:`training.runner.Trainer` (same code path as ``swarm-train``) and, per
episode, reports the learner's Q magnitude (acting and learning), targets, TD error and gradient
norm next to the episode's outcome, so one variable at a time can be changed and its effect seen::

    python scripts/diagnose_learning.py --task dispersion --preset paper --episodes 30 \\
        --set learner.target_copy_steps=200 --out runs/diag-copy200

``--set KEY=VALUE`` (repeatable) edits the loaded config: ``learner.X``, ``replay.X``, ``runner.X``,
``stages.N.X`` (N from 0) or ``stages.*.X`` (every stage); VALUE is read as TOML (``adam``,
``1e-3``, ``true``, ``[\"none\"]``).  ``--stages N`` keeps the first N stages.  The per-episode
table is also written to ``<out>/learner.csv``.

``--greedy MODEL`` instead plays three 300-step episodes with the model's greedy actions (no
exploration, collisions do not end them) and prints how often each action was chosen, the mean
Q per action and the final D_T/n: a policy whose Q does not depend on the state picks one action.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from training.config import (
    config_from_mapping,
    config_to_dict,
    load_config_file,
    load_preset,
)
from training.runner import EpisodeMetrics, Trainer

COLUMNS = ("stage", "episode", "steps", "end", "dt_per_robot", "reward", "updates", "q_act_mean", "q_act_absmax",
           "q_learn_mean", "target_mean", "abs_td_mean", "abs_td_max", "grad_norm_mean", "grad_norm_max", "loss", "wall_s")


def apply_overrides(config_dict: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``config_dict`` with each ``KEY=VALUE`` of ``overrides`` set (see the module docstring)."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: give KEY=VALUE")
        value = tomllib.loads(f"v = {raw}")["v"] if raw not in ("adam", "sgd", "boltzmann", "epsilon_greedy") else raw
        parts = key.split(".")
        if parts[0] == "stages":
            stages = config_dict["stages"]
            targets = stages if parts[1] == "*" else [stages[int(parts[1])]]
            for stage in targets:
                stage[parts[2]] = value
        else:
            config_dict.setdefault(parts[0], {})[parts[1]] = value
    return config_dict


class DiagnosingTrainer(Trainer):
    """The runner, with the learner's statistics of each episode kept and printed."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._stats: list[dict[str, Any]] = []
        self._q_act: list[np.ndarray] = []
        self.rows: list[dict[str, Any]] = []
        update, q_values = self.algo.update, self.algo.q_values

        def recording_update(batch: Any) -> dict[str, Any]:
            stats = update(batch)
            self._stats.append({k: stats[k] for k in ("mean_q", "mean_target", "mean_abs_td", "grad_norm", "loss")}
                               | {"max_abs_td": float(np.abs(stats["td_errors"]).max())})
            return stats

        def recording_q(windows: Any) -> np.ndarray:
            q = q_values(windows)
            self._q_act.append(q)
            return q

        self.algo.update = recording_update  # type: ignore[method-assign]
        self.algo.q_values = recording_q  # type: ignore[method-assign]

    def _run_episode(self, stage_idx: int, episode: int, started: float) -> EpisodeMetrics:
        self._stats.clear()
        self._q_act.clear()
        m = super()._run_episode(stage_idx, episode, started)
        q = np.concatenate(self._q_act) if self._q_act else np.zeros((1, 1))
        s = {k: np.array([st[k] for st in self._stats]) for k in (self._stats[0] if self._stats else {})}

        def agg(key: str, fn: Any) -> float:
            return float(fn(s[key])) if key in s and s[key].size else float("nan")

        row = {"stage": m.stage, "episode": m.episode, "steps": m.steps, "end": m.end_reason,
               "dt_per_robot": m.mean_discrepancy_per_robot, "reward": m.mean_joint_reward, "updates": len(self._stats),
               "q_act_mean": float(q.mean()), "q_act_absmax": float(np.abs(q).max()),
               "q_learn_mean": agg("mean_q", np.mean), "target_mean": agg("mean_target", np.mean),
               "abs_td_mean": agg("mean_abs_td", np.mean), "abs_td_max": agg("max_abs_td", np.max),
               "grad_norm_mean": agg("grad_norm", np.mean), "grad_norm_max": agg("grad_norm", np.max),
               "loss": agg("loss", np.mean), "wall_s": m.wall_s}
        self.rows.append(row)
        print(" ".join(f"{k}={_fmt(row[k])}" for k in COLUMNS), flush=True)
        return m


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def greedy_histogram(model_path: Path, robots: int, episodes: int = 3, steps: int = 300) -> str:
    """The greedy action counts, mean Q per action and final D_T/n of ``model_path`` (see above)."""
    import json

    import torch

    from sim_bridge.world.env import EnvConfig, SwarmEnv
    from training.modules import LSTMQNetwork, QNetworkConfig

    state = torch.load(model_path, map_location="cpu", weights_only=True)
    net_fields = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(state["network_json"]).items()}
    net = LSTMQNetwork(QNetworkConfig(**net_fields))  # type: ignore[arg-type]
    net.load_state_dict(state["weights"])
    net.eval()
    env = SwarmEnv(EnvConfig(task=state["task"], n_robots=robots, max_steps=steps, end_on_collision=False))
    counts, qs, finals = np.zeros(net.config.n_actions, dtype=int), [], []
    for episode in range(episodes):
        obs, info = env.reset(seed=1000 + episode)
        for _ in range(steps):
            with torch.no_grad():
                q = net(torch.from_numpy(obs)).numpy()  # [n, A]
            actions = q.argmax(axis=1)
            counts += np.bincount(actions, minlength=net.config.n_actions)
            qs.append(q)
            obs, terminated, truncated, info = env.step(actions)
            if terminated or truncated:
                break
        finals.append(info["discrepancy_per_robot"])
    env.close()
    mean_q = np.concatenate(qs).mean(axis=0)
    return (f"{model_path} ({robots} robots): greedy actions {'/'.join(map(str, counts))} (by action index), "
            f"mean Q {[round(float(x), 2) for x in mean_q]}, final D_T/n {', '.join(f'{d:.3g}' for d in finals)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="dispersion")
    p.add_argument("--preset", default="paper")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--stages", type=int, default=None, help="keep only the first N stages")
    p.add_argument("--episodes", type=int, default=None, help="stop after this many episodes")
    p.add_argument("--out", type=Path)
    p.add_argument("--greedy", type=Path, metavar="MODEL", help="only print MODEL's greedy action histogram")
    p.add_argument("--robots", type=int, default=3, help="swarm size for --greedy")
    p.add_argument("--resume", action="store_true", help="continue the run in --out (its checkpoint's config)")
    args = p.parse_args(argv)
    if args.greedy is not None:
        print(greedy_histogram(args.greedy, args.robots))
        return 0
    if args.out is None:
        p.error("--out is required to train")
    base = load_config_file(args.config, seed=args.seed) if args.config else load_preset(args.preset, args.task, seed=args.seed)
    data = apply_overrides(config_to_dict(base), args.overrides)
    if args.stages is not None:
        data["stages"] = data["stages"][: args.stages]
    # unchanged preset: the run is that preset's own (swarm-train --resume continues it)
    edited = bool(args.overrides) or args.stages is not None
    config = config_from_mapping(data, preset=f"{base.preset}+diag" if edited else base.preset)
    print("config:", {k: v for k, v in dataclasses.asdict(config.learner).items() if k != "network"},
          "stages:", [(s.robots, s.episodes, s.learning_rate) for s in config.stages], "overrides:", args.overrides, flush=True)
    started = time.monotonic()
    trainer = DiagnosingTrainer(config, args.out, force=not args.resume, resume=args.resume)
    trainer.run(max_episodes=args.episodes)
    with open(args.out / "learner.csv", "a" if args.resume else "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        if not args.resume:
            writer.writeheader()
        writer.writerows(trainer.rows)
    print(f"done: {len(trainer.rows)} episodes in {time.monotonic() - started:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The PPO training runner: stages of PPO iterations over several swarms, into one output folder.

::

    for stage j in curriculum:                      # robots, episodes, steps, lr
        actor and critic carry on from stage j-1 (PPO has no target network); lr = stage's
        for iteration u in ceil(episodes / swarms):
            every swarm plays one episode (swarms.py): sampled actions of the ONE shared actor
            PPO update (learner.py); metrics row; checkpoint every K iterations (atomic)

Output folder (``--out``), as the DDQN runner's: ``metrics.csv`` (one row per iteration),
``checkpoint.pt`` (actor, critic, optimiser, the generator, counters, metrics), ``model.pt``
(the deliverable, the DDQN's model format: ``weights`` are the ACTOR's, ``algo: "ppo"`` and
``outputs: "logits"`` say how to read them; ``swarm-eval``, ``swarm-export`` and the runtime take
it as they take a DDQN model), ``training.png``.  Until the run ends every checkpoint also writes
a partial ``model.pt``.  A resumed run continues from the last checkpoint and plays what the
uninterrupted run plays (iterations start from fresh episodes), so it is bit-reproducible too.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from runtime.contract import CONTRACT_V1, Contract, contract_diff
from runtime.errors import ConfigError
from runtime.files import atomic_output, atomic_write_text
from sim_bridge.world.tasks import get_task
from training.ppo.config import ALGO, PPOTrainConfig, ppo_config_from_mapping, ppo_config_to_dict
from training.ppo.learner import PPO
from training.ppo.swarms import SwarmSet
from training.provenance import source_commit
from training.runner import (
    CHECKPOINT_FORMAT, MODEL_FORMAT, _load_torch, _metrics_csv, _metrics_from_csv, reward_task,
)

__all__ = ["PPOTrainer", "PPOMetrics", "OUTPUTS"]

log = logging.getLogger(__name__)

#: what the actor's outputs are (model.pt ``outputs``, ONNX ``swarm.outputs``): argmax is the action
OUTPUTS = "logits"


@dataclass(frozen=True)
class PPOMetrics:
    """One row of ``metrics.csv``: one PPO iteration (the four D_T/n/reward columns as the DDQN's)."""

    stage: int
    update: int
    robots: int
    episodes: int  # episodes finished or cut in this iteration
    mean_joint_reward: float  # mean over the episodes of (summed reward / ticks)
    mean_discrepancy_per_robot: float
    min_discrepancy_per_robot: float
    max_discrepancy_per_robot: float
    final_discrepancy_per_robot: float  # mean over episodes of the last tick's D_T/n
    collisions: int
    collision_ends: int
    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clipfrac: float
    explained_variance: float
    samples: int
    wall_s: float

    def row(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _csv(rows: list[PPOMetrics]) -> str:
    return _metrics_csv(rows, PPOMetrics)  # type: ignore[arg-type]  # the DDQN runner's writer, any row type


def _rows(text: str) -> list[PPOMetrics]:
    return _metrics_from_csv(text, PPOMetrics)  # type: ignore[arg-type, return-value]


class PPOTrainer:
    """Runs a :class:`PPOTrainConfig` into an output folder; see the module docstring."""

    metrics_type = PPOMetrics

    def __init__(self, config: PPOTrainConfig, out_dir: str | os.PathLike[str], *, resume: bool = False,
                 force: bool = False, progress: bool = False, contract: Contract = CONTRACT_V1) -> None:
        self.out_dir = Path(out_dir)
        self.contract = contract
        self.progress = progress
        self.commit = source_commit()
        task = get_task(config.task)
        for stage in config.stages:
            task.validate_robot_count(stage.robots)
        self._prepare_out_dir(resume=resume, force=force)
        if resume:
            config = self._checkpoint_config(config)
        self.config = config
        torch.set_num_threads(config.runner.torch_threads)
        self.algo = PPO(config.ppo, config.network, seed=config.seed, learning_rate=config.stages[0].learning_rate)
        self.rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0x990]))
        self.reward_task = reward_task(task, config.reward_task_params)
        self.metrics: list[PPOMetrics] = []
        self.next_stage = 0
        self.next_update = 0
        self._wall_offset_s = 0.0
        if resume:
            self._load_checkpoint()

    @property
    def finished(self) -> bool:
        return self.next_stage >= len(self.config.stages)

    @property
    def episodes_planned(self) -> int:
        return self.config.updates_planned * self.config.ppo.swarms

    @property
    def episodes_done(self) -> int:
        return len(self.metrics) * self.config.ppo.swarms  # rounds of swarms (restarts inside one not counted)

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, *, max_episodes: int | None = None) -> Path | None:
        """Train to the end, or stop (checkpointed) once ``max_episodes`` more episodes were played."""
        started = time.monotonic()
        played = 0
        for stage_idx in range(self.next_stage, len(self.config.stages)):
            stage = self.config.stages[stage_idx]
            self.algo.set_learning_rate(stage.learning_rate)
            log.info("ppo stage %d: %d robots, %d updates of %d swarms x %d steps, lr=%s", stage_idx + 1, stage.robots,
                     self.config.updates_in(stage), self.config.ppo.swarms, stage.steps_per_episode, stage.learning_rate)
            swarms = SwarmSet(self.config, self.contract, stage_idx, self.rng, self.reward_task)
            # episodes already started in this stage (a resumed run draws the same seeds)
            swarms.episodes_started = self._stage_episodes_started(stage_idx)
            try:
                for update in range(self.next_update, self.config.updates_in(stage)):
                    if max_episodes is not None and played >= max_episodes:
                        if self.next_update % self.config.runner.checkpoint_every_updates:
                            self.save_checkpoint()
                        return None
                    row = self._iteration(swarms, stage_idx, update, started)
                    self.metrics.append(row)
                    played += self.config.ppo.swarms
                    self.next_update = update + 1
                    last = self.next_update == self.config.updates_in(stage)
                    if last:
                        self.next_stage, self.next_update = stage_idx + 1, 0
                    log.info("stage %d update %d/%d: D_T/n %.2f final %.2f reward %.2f entropy %.3f kl %.4f (%.0f s)",
                                stage_idx + 1, update + 1, self.config.updates_in(stage), row.mean_discrepancy_per_robot,
                                row.final_discrepancy_per_robot, row.mean_joint_reward, row.entropy, row.approx_kl, row.wall_s)
                    if last or self.next_update % self.config.runner.checkpoint_every_updates == 0:
                        self.save_checkpoint()
            finally:
                swarms.close()
        model = self.save_model()
        self._write_plot()
        return model

    def _stage_episodes_started(self, stage_idx: int) -> int:
        # every episode started is one row entry: finished, or cut by the iteration's end
        return int(sum(m.episodes for m in self.metrics if m.stage == stage_idx + 1))

    def _iteration(self, swarms: SwarmSet, stage_idx: int, update: int, started: float) -> PPOMetrics:
        rollout, episodes = swarms.rollout(self.algo)
        stats = self.algo.update(rollout, self.rng)
        dts = [d for ep in episodes for d in ep.discrepancies]
        return PPOMetrics(
            stage=stage_idx + 1,
            update=update + 1,
            robots=swarms.stage.robots,
            episodes=len(episodes),
            mean_joint_reward=float(np.mean([ep.reward_sum / max(ep.steps, 1) for ep in episodes])),
            mean_discrepancy_per_robot=float(np.mean(dts)),
            min_discrepancy_per_robot=float(np.min(dts)),
            max_discrepancy_per_robot=float(np.max(dts)),
            final_discrepancy_per_robot=float(np.mean([ep.discrepancies[-1] for ep in episodes])),
            collisions=int(sum(ep.collisions for ep in episodes)),
            collision_ends=int(sum(ep.end_reason == "collision" for ep in episodes)),
            policy_loss=stats["policy_loss"],
            value_loss=stats["value_loss"],
            entropy=stats["entropy"],
            approx_kl=stats["approx_kl"],
            clipfrac=stats["clipfrac"],
            explained_variance=stats["explained_variance"],
            samples=int(stats["samples"]),
            wall_s=self._wall_offset_s + (time.monotonic() - started),
        )

    # ---- files -------------------------------------------------------------------------------
    def _prepare_out_dir(self, *, resume: bool, force: bool) -> None:
        out = self.out_dir
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} is a file; give a folder")
        markers = [p for p in ("checkpoint.pt", "model.pt", "metrics.csv") if (out / p).exists()]
        if resume:
            if not (out / "checkpoint.pt").exists():
                raise ConfigError(f"--resume: {out} holds no checkpoint.pt to resume from")
            return
        if markers and not force:
            raise ConfigError(f"{out} already holds a training run ({', '.join(markers)}); use --resume to continue it "
                              "or --force to overwrite it")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {out}: {exc.strerror or exc}") from None
        for name in ("checkpoint.pt", "model.pt", "metrics.csv", "training.png"):
            (out / name).unlink(missing_ok=True)

    def _checkpoint_config(self, requested: PPOTrainConfig) -> PPOTrainConfig:
        state = _load_torch(self.out_dir / "checkpoint.pt")
        if state.get("algo") != ALGO:
            raise ConfigError(f"--resume: {self.out_dir} holds a {state.get('algo', 'ddqn')!r} run; resume it with "
                              f"--algo {state.get('algo', 'ddqn')}")
        saved = ppo_config_from_mapping(json.loads(state["config_json"]), preset=state.get("preset", "custom"))
        if saved.task != requested.task:
            raise ConfigError(f"--resume: {self.out_dir} holds a {saved.task!r} run, not {requested.task!r}")
        if state.get("contract_fingerprint") != self.contract.fingerprint():
            fields = contract_diff(self.contract.to_dict(), json.loads(state.get("contract_json", "{}")))
            raise ConfigError(f"--resume: the checkpoint was made with another contract (fields differ: {', '.join(fields)})")
        if ppo_config_to_dict(saved) != ppo_config_to_dict(dataclasses.replace(requested, preset=saved.preset)):
            log.warning("--resume: continuing with the checkpoint's own config, not the one given")
        return saved

    def save_checkpoint(self) -> None:
        state = {
            "format": CHECKPOINT_FORMAT,
            "kind": "swarm-train-checkpoint",
            "algo": ALGO,
            "task": self.config.task,
            "preset": self.config.preset,
            "config_json": json.dumps(ppo_config_to_dict(self.config)),
            "contract_fingerprint": self.contract.fingerprint(),
            "contract_json": self.contract.to_json(),
            "learner": self.algo.state_dict(),
            "rng": json.dumps(self.rng.bit_generator.state),
            "next_stage": self.next_stage,
            "next_update": self.next_update,
            "metrics_csv": _csv(self.metrics),
        }
        with atomic_output(self.out_dir / "checkpoint.pt") as tmp:
            torch.save(state, tmp)
        atomic_write_text(self.out_dir / "metrics.csv", _csv(self.metrics))
        if not self.finished:
            self.save_model(partial=True)

    def _load_checkpoint(self) -> None:
        state = _load_torch(self.out_dir / "checkpoint.pt")
        self.algo.load_state_dict(state["learner"])
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.next_stage, self.next_update = int(state["next_stage"]), int(state["next_update"])
        self.metrics = _rows(state["metrics_csv"])
        if self.metrics:
            self._wall_offset_s = self.metrics[-1].wall_s
        log.info("resumed %s at stage %d update %d", self.out_dir, self.next_stage + 1, self.next_update + 1)

    def save_model(self, *, partial: bool = False) -> Path:
        """model.pt in the DDQN's format; ``weights`` = the actor's, read as logits (``algo``, ``outputs``)."""
        summary = {**self._summary(), "partial": partial, "episodes_planned": self.episodes_planned,
                   "algo": ALGO, "outputs": OUTPUTS}
        state = {
            "format": MODEL_FORMAT,
            "kind": "swarm-model",
            "algo": ALGO,
            "outputs": OUTPUTS,
            "task": self.config.task,
            "preset": self.config.preset,
            "seed": self.config.seed,
            "config_json": json.dumps(ppo_config_to_dict(self.config)),
            "network_json": json.dumps(dataclasses.asdict(self.config.network)),
            "contract_fingerprint": self.contract.fingerprint(),
            "contract_json": self.contract.to_json(),
            "weights": {k: v.clone() for k, v in self.algo.actor.state_dict().items()},
            "metrics_summary_json": json.dumps(summary),
            "commit": self.commit,
            "partial": partial,
            "episodes_done": self.episodes_done,
            "episodes_planned": self.episodes_planned,
        }
        path = self.out_dir / "model.pt"
        with atomic_output(path) as tmp:
            torch.save(state, tmp)
        if not partial:
            atomic_write_text(self.out_dir / "metrics.csv", _csv(self.metrics))
        return path

    def _summary(self) -> dict[str, Any]:
        if not self.metrics:
            return {"episodes": 0}
        last = [m for m in self.metrics if m.stage == self.metrics[-1].stage][-10:]
        return {
            "episodes": self.episodes_done,
            "updates": len(self.metrics),
            "wall_s": self.metrics[-1].wall_s,
            "final_stage": self.metrics[-1].stage,
            "last10_mean_joint_reward": float(np.mean([m.mean_joint_reward for m in last])),
            "last10_mean_discrepancy_per_robot": float(np.mean([m.mean_discrepancy_per_robot for m in last])),
            "last10_final_discrepancy_per_robot": float(np.mean([m.final_discrepancy_per_robot for m in last])),
            "collision_episodes": int(sum(m.collision_ends for m in self.metrics)),
        }

    def _write_plot(self) -> None:
        from training.plots import training_figure

        try:
            training_figure(self.metrics, self.out_dir / "training.png", title=f"{self.config.task} (ppo)")
        except Exception as exc:  # a plot must never lose a finished model
            log.warning("could not write training.png: %s", exc)

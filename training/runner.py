"""The multi-stage training runner (thesis Algorithm 4), readable top to bottom.

::

    for stage j in curriculum:                      # robots, episodes, steps, T_B, lr
        j > 1: online = target = stage j-1's target weights; lr reduced
        replay memory kept (never reset between stages; p_MAX = 1 again)
        for episode e:
            T = T_B * linear decay to 0 at the last episode
            obs = env.reset(seed(run seed, j, e))
            for t in steps:
                a = Boltzmann(Q_online(obs), T)          # one shared network, every robot
                obs', D, collisions = env.step(a)
                r = thesis reward (sigma, U_M, U_C, sgn of "only i moved")
                every live robot's (obs, a, r, obs', terminated) -> replay at p_MAX
                updates_per_step x: sample B with beta (0.1 -> 1 within the stage),
                                    Double-DQN step, priorities |delta| + xi
            metrics row; checkpoint every K episodes (atomic), replay included

Output folder (``--out``): ``metrics.csv`` (one row per episode), ``checkpoint.pt`` and
``replay-NNNNNN.npz`` (resume state: the replay memory is saved first, named by the number of
episodes done, then the checkpoint that names it, then older replay files are removed; a crash in
between leaves the previous pair valid), ``model.pt`` (the deliverable: target weights, config,
contract, metrics summary; ``torch.load(weights_only=True)``), ``training.png`` (thesis Figure 6.3
style).  Until the last episode, every checkpoint also writes a *partial* ``model.pt`` (the target
weights of that checkpoint, ``partial: True`` and ``episodes_done``), so a run stopped by
``--max-episodes``, Ctrl-C, SIGTERM or kill -9 still leaves a model that ``swarm-eval`` and
``swarm-export`` take; after any interruption ``model.pt``, ``metrics.csv`` and ``checkpoint.pt``
say the same episodes (an interrupt writes nothing newer; a resume rewrites the first two from the
checkpoint).  The finished run replaces it with the complete one (``partial: False``).  Writing it draws no random number, so a seeded run
stays bit-reproducible.

Resume: ``Trainer(..., resume=True)`` restores learner, replay, generators and metrics
from the last checkpoint and continues with the next episode, so a killed run loses at
most the episodes since the last checkpoint (``checkpoint_every_episodes``, 1 = only the
episode in flight).  Each episode's start comes from a seed derived from (run seed,
stage, episode), so a resumed run plays the same episodes as an uninterrupted one.

This runner is one process and bit-reproducible.  :mod:`training.distributed` runs the same
stages with actor processes or Ray actors playing the episodes (``swarm-train --workers N``,
``--ray``), into the same files; such a run is not bit-reproducible.

Departures from the thesis, all deliberate:

* Transitions of a failed robot (fault profiles) are not stored: it cannot act.
* The first learner step waits until the memory holds one batch (thesis: unspecified).
* ``updates_per_step`` and a smaller batch / Adam are runner settings used by the
  ``fast`` presets; the ``paper`` presets keep 1 update per step, B = 2000, SGD.
* ``reward_task_params`` (preset table) recomputes the reward's discrepancy with other
  task parameters (the aggregation ``fast`` preset reads the packing density's x as
  100 m); metrics, episode ends and evaluation keep the task's own discrepancy.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import os
import time
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from runtime.contract import CONTRACT_V1, Contract, contract_diff
from runtime.errors import ConfigError
from runtime.files import atomic_output, atomic_write_text
from sim_bridge.world.env import SwarmEnv
from sim_bridge.world.rewards import RewardConfig
from sim_bridge.world.tasks import TaskSpec, get_task
from training.acting import EpisodeReward, choose_actions, draw_episode_conditions, make_env
from training.algorithm import DoubleDQN
from training.config import TrainConfig, check_known_keys, config_from_mapping, config_to_dict
from training.provenance import source_commit
from training.exploration import linear_temperature
from training.imitation import mix_actions, scramble_previous_action
from training.nstep import NStepFolder
from training.replay import PrioritizedReplay, linear_beta, read_replay_file
from training.shaping import shaping_terms

__all__ = ["Trainer", "EpisodeMetrics", "METRIC_FIELDS", "CHECKPOINT_FORMAT", "MODEL_FORMAT", "episode_seed"]

log = logging.getLogger(__name__)

#: Bumped when the checkpoint/model layout changes; loaders refuse newer formats.
CHECKPOINT_FORMAT = 1
MODEL_FORMAT = 1


@dataclass(frozen=True)
class EpisodeMetrics:
    """One row of ``metrics.csv``: the columns are these fields, in this order."""

    stage: int
    episode: int
    robots: int
    mean_joint_reward: float  # mean over steps of the swarm's summed reward
    mean_discrepancy_per_robot: float
    min_discrepancy_per_robot: float
    max_discrepancy_per_robot: float
    steps: int
    collisions: int
    end_reason: str
    temperature: float
    fault_profile: str
    mean_loss: float
    wall_s: float

    def row(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: the columns of metrics.csv
METRIC_FIELDS = tuple(f.name for f in dataclasses.fields(EpisodeMetrics))
#: how each column is read back: its field's type (resolved, not the annotation's text)
_METRIC_TYPES: dict[str, type] = typing.get_type_hints(EpisodeMetrics)


def episode_seed(run_seed: int, stage: int, episode: int) -> int:
    """The environment seed of one episode: independent of everything that ran before it."""
    return int(np.random.SeedSequence([run_seed, stage, episode]).generate_state(1)[0])


def reward_task(task: TaskSpec, overrides: dict[str, float]) -> TaskSpec | None:
    """``task`` with its params updated by ``overrides`` (None when there are none).

    Unknown parameter names are refused with the task's valid ones.
    """
    if not overrides:
        return None
    check_known_keys(overrides, [f.name for f in dataclasses.fields(task.params)], f"{task.name} reward_task_params")
    kinds = {f.name: type(getattr(task.params, f.name)) for f in dataclasses.fields(task.params)}
    values = {k: kinds[k](v) if kinds[k] in (int, float) else v for k, v in overrides.items()}
    return dataclasses.replace(task, params=dataclasses.replace(task.params, **values))


class Trainer:
    """Runs a :class:`TrainConfig` into an output folder; see the module docstring."""

    #: the type of a metrics.csv row (a runner that records more per episode subclasses it)
    metrics_type: type[EpisodeMetrics] = EpisodeMetrics

    def __init__(
        self,
        config: TrainConfig,
        out_dir: str | os.PathLike[str],
        *,
        resume: bool = False,
        force: bool = False,
        progress: bool = False,
        contract: Contract = CONTRACT_V1,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.contract = contract
        self.progress = progress
        self.commit = source_commit()  # the code this run starts from (recorded in model.pt)
        for stage in config.stages:
            get_task(config.task).validate_robot_count(stage.robots)
        self.expert = None
        if config.expert is not None:  # refuses an unknown expert or one of another task, before any file is touched
            from training.experts import load_expert

            self.expert = load_expert(config.expert.name, config.task, contract)
            for robots in config.expert.dagger_robots:
                get_task(config.task).validate_robot_count(robots)
        self._prepare_out_dir(resume=resume, force=force)
        if resume:
            config = self._checkpoint_config(config)
        self.config = config
        torch.set_num_threads(config.runner.torch_threads)
        torch.manual_seed(config.seed)
        self.algo = DoubleDQN(config.learner, seed=config.seed)
        root = np.random.SeedSequence(config.seed)
        replay_seq, explore_seq = root.spawn(2)
        self.replay = PrioritizedReplay(
            config.replay.capacity,
            contract.window_shape,
            alpha=config.replay.alpha,
            xi=config.replay.xi,
            rng=np.random.default_rng(replay_seq),
            labelled=self.expert is not None,
        )
        self.explore_rng = np.random.default_rng(explore_seq)
        # the imitation phase's own stream (a third child: the first two are as without an expert)
        self.expert_rng = np.random.default_rng(root.spawn(1)[0])
        self.imitation_done = 0  # imitation episodes played (stage 0 of metrics.csv)
        self._prev_slice = contract.feature_slices()["previous_action"]
        self.metrics: list[EpisodeMetrics] = []
        self.next_stage = 0
        self.next_episode = 0
        self._wall_offset_s = 0.0
        self._envs: dict[tuple[int, int, str, float | None], SwarmEnv] = {}
        task = get_task(config.task)
        self.reward_config = RewardConfig(moving_penalty=task.moving_penalty, collision_penalty=task.collision_penalty)
        self.reward_task = reward_task(task, config.reward_task_params)
        if resume:
            self._load_checkpoint()

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, *, max_episodes: int | None = None) -> Path | None:
        """Train to the end (or ``max_episodes`` more episodes); returns model.pt when done."""
        started = time.monotonic()
        done_here = 0
        try:
            if self.expert is not None and self.imitation_done < self.config.expert.dagger_episodes:
                done_here = self._run_imitation(started, max_episodes)
                if self.imitation_done < self.config.expert.dagger_episodes:
                    return None
            for stage_idx in range(self.next_stage, len(self.config.stages)):
                stage = self.config.stages[stage_idx]
                if self.next_episode == 0:
                    self._begin_stage(stage_idx)
                bar = self._progress_bar(stage_idx)
                for episode in range(self.next_episode, stage.episodes):
                    if max_episodes is not None and done_here >= max_episodes:
                        if self.next_episode % self.config.runner.checkpoint_every_episodes:
                            self.save_checkpoint()  # not on a checkpoint boundary: keep what ran
                        return None
                    row = self._run_episode(stage_idx, episode, started)
                    self.metrics.append(row)
                    done_here += 1
                    self.next_episode = episode + 1
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix({"reward": f"{row.mean_joint_reward:.2f}", "D_T/n": f"{row.mean_discrepancy_per_robot:.1f}",
                                         "end": row.end_reason})
                    last = episode + 1 == stage.episodes
                    if last:
                        self.next_stage, self.next_episode = stage_idx + 1, 0
                    if last or self.next_episode % self.config.runner.checkpoint_every_episodes == 0:
                        self.save_checkpoint()
                if bar is not None:
                    bar.close()
        finally:
            for env in self._envs.values():
                env.close()
            self._envs.clear()
        model = self.save_model()
        self._write_plot()
        return model

    def _begin_stage(self, stage_idx: int) -> None:
        stage = self.config.stages[stage_idx]
        for env in self._envs.values():  # a stage's worlds are not used by the next one
            env.close()
        self._envs.clear()
        if stage_idx > 0:
            # thesis 5.1: stage j starts from the TARGET network of stage j-1
            self.algo.load_target_into_both({k: v.clone() for k, v in self.algo.target.state_dict().items()})
        self.algo.set_learning_rate(stage.learning_rate)
        self.replay.begin_stage()
        log.info("stage %d: %d robots, %d episodes x %d steps, T_B=%s, lr=%s", stage_idx + 1, stage.robots,
                 stage.episodes, stage.steps_per_episode, stage.initial_temperature, stage.learning_rate)

    def _env(self, stage_idx: int, profile: str, spread: float | None) -> SwarmEnv:
        stage = self.config.stages[stage_idx]
        key = (stage.robots, stage.steps_per_episode, profile, spread)
        if key not in self._envs:
            self._envs[key] = make_env(self.config, self.contract, stage, profile, spread)
        return self._envs[key]

    def _run_episode(self, stage_idx: int, episode: int, started: float) -> EpisodeMetrics:
        cfg = self.config
        stage = cfg.stages[stage_idx]
        runner = cfg.runner
        temperature = linear_temperature(stage.initial_temperature, episode, stage.episodes)
        profile, spread = draw_episode_conditions(self.explore_rng, runner, stage)
        env = self._env(stage_idx, profile, spread)
        margin = cfg.expert.rl_margin_weight if cfg.expert is not None else 0.0
        return self._play(
            env, episode_seed(cfg.seed, stage_idx, episode), stage.steps_per_episode,
            act=lambda q, labels: choose_actions(q, temperature, self.explore_rng, runner),
            beta_at=lambda t: linear_beta((episode + t / stage.steps_per_episode) / stage.episodes,
                                          cfg.replay.beta_start, cfg.replay.beta_end),
            updates_per_step=runner.updates_per_step, margin_weight=margin,
            row=dict(stage=stage_idx + 1, episode=episode + 1, robots=stage.robots, temperature=temperature,
                     fault_profile=profile), started=started,
        )

    def _play(self, env: SwarmEnv, seed: int, max_steps: int, *, act, beta_at, updates_per_step: int,
              margin_weight: float, row: dict, started: float, log_agreement: bool = False,
              td_weight: float = 1.0) -> EpisodeMetrics:
        """One episode: act, store every live robot's transition, learn; the metrics row.

        ``act(q [n, A], labels [n] or None)`` chooses the actions; labels are the expert's, asked
        for while it has a use (the imitation phase, or ``rl_margin_weight`` > 0).
        """
        cfg = self.config
        runner = cfg.runner
        obs, info = env.reset(seed=seed)
        batch_size = cfg.learner.batch_size
        warmup = max(batch_size, runner.min_replay_before_learning)
        rewards_sum, dts, losses, collisions, agreements = 0.0, [], [], 0, []
        step_reward = EpisodeReward(self.reward_task, self.reward_config, info)
        shaping = cfg.shaping if cfg.shaping is not None and cfg.shaping.active else None
        folder = NStepFolder(cfg.learner.n_step, cfg.learner.gamma) if cfg.learner.n_step > 1 else None
        want_labels = self.expert is not None and margin_weight > 0.0
        end_reason, steps = "step_limit", 0
        for t in range(max_steps):
            q = self.algo.q_values(obs)  # [n, 5]
            labels = self.expert.actions(env, obs) if want_labels else None  # [n] the expert, on the ground truth
            if labels is not None and log_agreement:
                agreements.append(float(np.mean(q.argmax(axis=1) == labels)))
            actions = act(q, labels)
            alive = info["alive"]
            prev_positions = info["poses"][:, :2]
            next_obs, terminated, truncated, info = env.step(actions)
            reward = step_reward.step(prev_positions, info)  # [n]
            if shaping is not None:
                reward = reward + shaping_terms(shaping, cfg.learner.gamma, info["discrepancy_prev"],
                                                info["discrepancy"], next_obs, self.contract)
            live = np.flatnonzero(alive)
            if folder is None:
                self.replay.add_batch(obs[live], actions[live], reward[live], next_obs[live], np.full(live.size, terminated),
                                      **({} if labels is None else {"expert_action": labels[live]}))
            else:
                for f in folder.push(obs, actions, reward, next_obs, alive, labels, terminated):
                    self.replay.add_batch(f.obs, f.action, f.reward, f.next_obs, f.terminated,
                                          **({} if f.expert_action is None else {"expert_action": f.expert_action}))
            beta = beta_at(t)
            if len(self.replay) >= warmup:
                for _ in range(updates_per_step):
                    batch = self.replay.sample(batch_size, beta)
                    if margin_weight > 0.0:
                        share = cfg.expert.scramble_previous_action
                        margin_obs = (scramble_previous_action(batch.obs, share, self.expert_rng, self._prev_slice)
                                      if share > 0.0 else None)
                        stats = self.algo.update(batch, margin_weight=margin_weight, margin_m=cfg.expert.margin_m,
                                                 td_weight=td_weight, margin_obs=margin_obs)
                    else:
                        stats = self.algo.update(batch)
                    self.replay.update_priorities(batch.indices, stats["td_errors"])
                    losses.append(stats["loss"])
            rewards_sum += float(reward[live].sum())
            dts.append(info["discrepancy_per_robot"])
            collisions += int(info["collided"].sum() > 0)
            obs = next_obs
            steps = t + 1
            if terminated or truncated:
                end_reason = info["end_reason"]
                break
        if agreements:
            log.info("imitation episode %d: the student's greedy action was the expert's %.0f%% of the time",
                     row["episode"], 100 * np.mean(agreements))
        return EpisodeMetrics(
            **row,
            mean_joint_reward=rewards_sum / max(steps, 1),
            mean_discrepancy_per_robot=float(np.mean(dts)),
            min_discrepancy_per_robot=float(np.min(dts)),
            max_discrepancy_per_robot=float(np.max(dts)),
            steps=steps,
            collisions=collisions,
            end_reason=end_reason,
            mean_loss=float(np.mean(losses)) if losses else float("nan"),
            wall_s=self._wall_offset_s + (time.monotonic() - started),
        )

    # ---- the imitation phase (training.imitation) ------------------------------------------------
    def _run_imitation(self, started: float, max_episodes: int | None) -> int:
        """DAgger episodes (metrics stage 0) until done or ``max_episodes``; returns how many ran."""
        cfg, ex = self.config, self.config.expert
        assert ex is not None and self.expert is not None
        self.algo.set_learning_rate(ex.dagger_learning_rate)
        done_here = 0
        default_robots = cfg.stages[0].robots if cfg.stages else 2
        while self.imitation_done < ex.dagger_episodes:
            if max_episodes is not None and done_here >= max_episodes:
                self.save_checkpoint()
                return done_here
            k = self.imitation_done
            robots, mix = ex.robots(k, default_robots), ex.mix(k)
            profiles, spreads = ex.dagger_fault_profiles or cfg.runner.fault_profiles, ex.dagger_spread_factors
            profile = profiles[int(self.expert_rng.integers(len(profiles)))] if len(profiles) > 1 else profiles[0]
            spread = spreads[int(self.expert_rng.integers(len(spreads)))] if spreads else None
            env = self._imitation_env(robots, profile, spread)
            row = self._play(
                env, int(np.random.SeedSequence([cfg.seed, 0x1A17, k]).generate_state(1)[0]), ex.dagger_steps,
                act=lambda q, labels: mix_actions(labels, q.argmax(axis=1), mix, self.expert_rng),  # student: greedy
                beta_at=lambda t: linear_beta((k + t / ex.dagger_steps) / ex.dagger_episodes,
                                              cfg.replay.beta_start, cfg.replay.beta_end),
                updates_per_step=ex.dagger_updates_per_step, margin_weight=ex.margin_weight, td_weight=ex.dagger_td_weight,
                row=dict(stage=0, episode=k + 1, robots=robots, temperature=0.0, fault_profile=profile),
                started=started, log_agreement=True,
            )
            self.metrics.append(row)
            self.imitation_done += 1
            done_here += 1
            if self.imitation_done == ex.dagger_episodes:
                self.algo.sync_target()  # the RL stages (or the deliverable) start from the imitation's network
                for env in self._envs.values():
                    env.close()
                self._envs.clear()
                self.save_checkpoint()
            elif self.imitation_done % cfg.runner.checkpoint_every_episodes == 0:
                self.save_checkpoint()
        return done_here

    def _imitation_env(self, robots: int, profile: str, spread: float | None) -> SwarmEnv:
        key = (robots, -1, profile, spread)  # -1: not a stage's step limit (imitation episodes)
        if key not in self._envs:
            stage = dataclasses.replace(self.config.stages[0], robots=robots) if self.config.stages else None
            if stage is None:
                from training.config import StageConfig

                stage = StageConfig(robots=robots, episodes=1, steps_per_episode=1, initial_temperature=0.0, learning_rate=1e-3)
            stage = dataclasses.replace(stage, steps_per_episode=self.config.expert.dagger_steps)
            self._envs[key] = make_env(self.config, self.contract, stage, profile, spread)
        return self._envs[key]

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
            raise ConfigError(
                f"{out} already holds a training run ({', '.join(markers)}); use --resume to continue it "
                "or --force to overwrite it"
            )
        try:  # runs/chain in a fresh checkout: runs/ is made too
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {out}: {exc.strerror or exc}") from None
        for name in ("checkpoint.pt", "model.pt", "metrics.csv", "training.png"):
            (out / name).unlink(missing_ok=True)
        for old in out.glob("replay-*.npz"):
            old.unlink(missing_ok=True)

    def _checkpoint_config(self, requested: TrainConfig) -> TrainConfig:
        state = _load_torch(self.out_dir / "checkpoint.pt")
        saved = config_from_mapping(json.loads(state["config_json"]), preset=state.get("preset", "custom"))
        if saved.task != requested.task:
            raise ConfigError(f"--resume: {self.out_dir} holds a {saved.task!r} run, not {requested.task!r}")
        if state.get("contract_fingerprint") != self.contract.fingerprint():
            fields = contract_diff(self.contract.to_dict(), json.loads(state.get("contract_json", "{}")))
            raise ConfigError(f"--resume: the checkpoint was made with another contract (fields differ: {', '.join(fields)})")
        if config_to_dict(saved) != config_to_dict(dataclasses.replace(requested, preset=saved.preset)):
            log.warning("--resume: continuing with the checkpoint's own config, not the one given")
        return saved

    def save_checkpoint(self) -> None:
        """Replay first, then the checkpoint that names it: a crash between leaves the old pair valid."""
        generation = len(self.metrics)
        replay_name = f"replay-{generation:06d}.npz"
        with atomic_output(self.out_dir / replay_name) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **self.replay.state_dict())
        state = {
            "format": CHECKPOINT_FORMAT,
            "kind": "swarm-train-checkpoint",
            "task": self.config.task,
            "preset": self.config.preset,
            "config_json": json.dumps(config_to_dict(self.config)),
            "contract_fingerprint": self.contract.fingerprint(),
            "contract_json": self.contract.to_json(),
            "learner": self.algo.state_dict(),
            "explore_rng": json.dumps(self.explore_rng.bit_generator.state),
            "replay_file": replay_name,
            "next_stage": self.next_stage,
            "next_episode": self.next_episode,
            "metrics_csv": _metrics_csv(self.metrics, self.metrics_type),
        }
        if self.expert is not None:  # absent without an expert: such checkpoints are as before
            state["imitation_done"] = self.imitation_done
            state["expert_rng"] = json.dumps(self.expert_rng.bit_generator.state)
        with atomic_output(self.out_dir / "checkpoint.pt") as tmp:
            torch.save(state, tmp)
        atomic_write_text(self.out_dir / "metrics.csv", _metrics_csv(self.metrics, self.metrics_type))
        for old in self.out_dir.glob("replay-*.npz"):
            if old.name != replay_name:
                old.unlink(missing_ok=True)
        if not self.finished:  # the finished run writes the complete model.pt next
            self.save_model(partial=True)

    def _load_checkpoint(self) -> None:
        state = _load_torch(self.out_dir / "checkpoint.pt")
        self.algo.load_state_dict(state["learner"])
        self.replay.load_state_dict(read_replay_file(self.out_dir / state["replay_file"]))
        self.explore_rng.bit_generator.state = json.loads(state["explore_rng"])
        self.next_stage = int(state["next_stage"])
        self.next_episode = int(state["next_episode"])
        if self.expert is not None:
            self.imitation_done = int(state.get("imitation_done", 0))
            if "expert_rng" in state:
                self.expert_rng.bit_generator.state = json.loads(state["expert_rng"])
        self.metrics = _metrics_from_csv(state["metrics_csv"], self.metrics_type)
        if self.metrics:
            self._wall_offset_s = self.metrics[-1].wall_s
        # a kill between the checkpoint's own writes (checkpoint.pt, metrics.csv, model.pt) may have
        # left the other two a checkpoint behind: from the resume on, all three say what it says
        atomic_write_text(self.out_dir / "metrics.csv", _metrics_csv(self.metrics, self.metrics_type))
        if not self.finished and self.metrics:
            self.save_model(partial=True)
        log.info("resumed %s at stage %d episode %d", self.out_dir, self.next_stage + 1, self.next_episode + 1)

    @property
    def finished(self) -> bool:
        """Every stage (and the imitation phase) has played all its episodes."""
        imitation = self.config.expert.dagger_episodes if self.config.expert is not None else 0
        return self.next_stage >= len(self.config.stages) and self.imitation_done >= imitation

    @property
    def episodes_planned(self) -> int:
        imitation = self.config.expert.dagger_episodes if self.config.expert is not None else 0
        return imitation + sum(stage.episodes for stage in self.config.stages)

    def save_model(self, *, partial: bool = False) -> Path:
        """model.pt: the deployable target network plus everything needed to trust it.

        ``partial``: the run has not played every episode yet (``--max-episodes``, a checkpoint, an
        interrupt); the file says so (``partial``, ``episodes_done`` of ``episodes_planned``) and is
        otherwise the same model, which every reader of model.pt accepts.
        """
        summary = {**summarise(self.metrics), "partial": partial, "episodes_planned": self.episodes_planned}
        state = {
            "format": MODEL_FORMAT,
            "kind": "swarm-model",
            "task": self.config.task,
            "preset": self.config.preset,
            "seed": self.config.seed,
            "config_json": json.dumps(config_to_dict(self.config)),
            "network_json": json.dumps(dataclasses.asdict(self.config.learner.network)),
            "contract_fingerprint": self.contract.fingerprint(),
            "contract_json": self.contract.to_json(),
            "weights": {k: v.clone() for k, v in self.algo.target.state_dict().items()},
            "metrics_summary_json": json.dumps(summary),
            "commit": self.commit,
            "partial": partial,
            "episodes_done": len(self.metrics),
            "episodes_planned": self.episodes_planned,
        }
        path = self.out_dir / "model.pt"
        with atomic_output(path) as tmp:
            torch.save(state, tmp)
        if not partial:  # a partial model comes with a checkpoint, which wrote metrics.csv
            atomic_write_text(self.out_dir / "metrics.csv", _metrics_csv(self.metrics, self.metrics_type))
        return path

    def _write_plot(self) -> None:
        from training.plots import training_figure

        try:
            training_figure(self.metrics, self.out_dir / "training.png", title=f"{self.config.task} ({self.config.preset})")
        except Exception as exc:  # a plot must never lose a finished model
            log.warning("could not write training.png: %s", exc)

    def _progress_bar(self, stage_idx: int):
        if not self.progress:
            return None
        from tqdm import tqdm

        stage = self.config.stages[stage_idx]
        return tqdm(total=stage.episodes, initial=self.next_episode, desc=f"stage {stage_idx + 1} ({stage.robots} robots)", unit="ep")


def summarise(metrics: list[EpisodeMetrics]) -> dict[str, Any]:
    if not metrics:
        return {"episodes": 0}
    last = [m for m in metrics if m.stage == metrics[-1].stage][-10:]
    return {
        "episodes": len(metrics),
        "wall_s": metrics[-1].wall_s,
        "final_stage": metrics[-1].stage,
        "last10_mean_joint_reward": float(np.mean([m.mean_joint_reward for m in last])),
        "last10_mean_discrepancy_per_robot": float(np.mean([m.mean_discrepancy_per_robot for m in last])),
        "last10_min_discrepancy_per_robot": float(np.mean([m.min_discrepancy_per_robot for m in last])),
        "collision_episodes": int(sum(m.collisions > 0 for m in metrics)),
    }


def _metrics_csv(metrics: list[EpisodeMetrics], row_type: type[EpisodeMetrics] = EpisodeMetrics) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[f.name for f in dataclasses.fields(row_type)], lineterminator="\n")
    writer.writeheader()
    for m in metrics:
        writer.writerow(m.row())
    return buf.getvalue()


def _metrics_from_csv(text: str, row_type: type[EpisodeMetrics] = EpisodeMetrics) -> list[EpisodeMetrics]:
    """The rows :func:`_metrics_csv` wrote, each column parsed by its name (any column order).

    A column whose field has a default may be missing (rows of a runner that recorded less).
    """
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None:
        return []
    fields = dataclasses.fields(row_type)
    required = {f.name for f in fields if f.default is dataclasses.MISSING}
    if not required <= set(reader.fieldnames) <= {f.name for f in fields}:
        raise ConfigError(f"metrics columns {reader.fieldnames} are not this runner's {[f.name for f in fields]}")
    types = _METRIC_TYPES if row_type is EpisodeMetrics else typing.get_type_hints(row_type)
    return [row_type(**{k: types[k](v) for k, v in row.items()}) for row in reader]


def _load_torch(path: Path) -> dict[str, Any]:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist") from None
    except Exception as exc:
        raise ConfigError(f"{path} is not a readable swarm checkpoint ({type(exc).__name__})") from None

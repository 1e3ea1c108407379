"""Training on every core (``swarm-train --workers N``) or on Ray actors (``--ray [ADDRESS]``).

The learner stays in this process; N actors (:mod:`training.actors`) play the episodes, each with
its own environment and copy of the networks, and send their transitions with initial priorities
(Ape-X, Horgan et al. 2018: the actor's |TD error|) into the learner's prioritized replay::

    learner (this process)                                   actors 1..N (processes or Ray)
      for stage j in curriculum:                               loop:
        j > 1: online = target = stage j-1's target              take a ticket (stage, episode,
        publish weights; tickets 0..E-1 of stage j  ------->       T, fault profile, spread, seed)
        until E episodes ended (counted as actors end them):     play it chunk by chunk with the
          chunks -> replay (|delta| + xi), beta as the runner      newest weights, Boltzmann at T
          updates while owed (replay ratio, below)   <-------      chunk: transitions + TD errors
          every K updates: publish weights                        last chunk: the episode's figures
          a metrics row per ended episode (+ the worker)
          checkpoint every K episodes, as the runner does
        pay the updates still owed; the stage ends

What stays as in the single-process runner (:class:`~training.runner.Trainer`, whose files and
helpers this class shares): the stages in order, each from the previous stage's target network;
the replay memory never reset (p_MAX = 1 again at a stage start); each stage's episode budget,
every episode's temperature (from its index in the stage), fault profile and spread drawn from the
run's generator, start from :func:`~training.runner.episode_seed`; ``metrics.csv`` (one row per
episode, in the order episodes ended, with the ``worker`` column: 1..N, 0 for rows of a
single-process run resumed here); the checkpoint (replay first, kill -9 safe; on resume the
actors start from the learner's weights; the episodes in flight are played again); ``model.pt``,
``training.png`` and the progress bars.

What differs: **a run with workers is not bit-reproducible** -- which weights an actor acts with,
and the order chunks reach the replay, depend on timing.  Episodes end out of order, so the
``episode`` column counts episodes ended in the stage, not the index their start came from.

Replay ratio (the preset's ``updates_per_step``, U): every environment step that reaches the
learner once the replay holds its warm-up (as the runner: a batch, or
``min_replay_before_learning``) earns U learner updates.  The learner makes an update while it
owes at least one, so it never runs ahead of the data (slow actors make it wait), and it reads
new chunks only while it owes at most ``max_owed_updates`` updates (a slow learner leaves the
actors' bounded queues full, and they wait).  Updates therefore stay within ``max_owed_updates``
(plus the chunks read at once) of U x environment steps, and a stage's owed updates are made
before the next stage starts.  With a learner slower than the actors (batch 128 on one core:
100-150 updates/s against ~2,000 env steps/s per actor), holding the ratio means the learner
sets the pace, as in one process: workers then gain only the time the learner no longer spends
stepping the world (``benchmarks/bench_workers.py``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from training.actor_pools import ActorPool, ProcessActorPool, RayActorPool
from training.actors import ActorFailure, EpisodeTicket, TransitionChunk, flat_weights
from training.acting import draw_episode_conditions
from training.config import TrainConfig
from training.exploration import linear_temperature
from training.replay import linear_beta
from training.runner import EpisodeMetrics, Trainer, episode_seed

__all__ = ["WorkerConfig", "ReplayRatio", "ActorEpisodeMetrics", "DistributedTrainer"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerConfig:
    """How a run with workers uses its processes; none of these change the algorithm's definition."""

    workers: int | None  # actors; None with Ray: one per CPU the cluster offers, less one (the learner's)
    use_ray: bool = False  # False: processes on this machine; True: Ray actors
    ray_address: str | None = None  # with use_ray: None for a Ray started here, else ray.init(address=...)
    weight_refresh_learner_steps: int = 20  # K: the actors' copy is at most this many updates old (+ a chunk)
    chunk_env_steps: int = 16  # environment steps an actor sends at once
    queue_chunks_per_worker: int = 2  # chunks an actor may have waiting for the learner
    tickets_per_worker: int = 2  # the episode an actor plays and the next one, so it never waits between them
    max_owed_updates: float | None = None  # updates owed before actors wait; None: U x chunk_env_steps x workers
    # True: new transitions enter the replay at the actor's |TD error| + xi (Ape-X); False: at
    # p_MAX, as the single-process runner (the thesis' Algorithm 4) stores them
    actor_priorities: bool = True

    def __post_init__(self) -> None:
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1):
            raise ConfigError(f"workers must be an integer >= 1 (0 is the single-process runner); got {self.workers!r}")
        if self.workers is None and not self.use_ray:
            raise ConfigError("give the number of workers (only Ray can count them itself)")
        if self.ray_address is not None and not self.use_ray:
            raise ConfigError("a Ray address needs use_ray")
        for name in ("weight_refresh_learner_steps", "chunk_env_steps", "queue_chunks_per_worker", "tickets_per_worker"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1; got {value!r}")
        if self.max_owed_updates is not None and not self.max_owed_updates >= 1.0:
            raise ConfigError(f"max_owed_updates must be >= 1 update or None; got {self.max_owed_updates}")


class ReplayRatio:
    """Learner updates per environment step held near ``updates_per_step``; the module docstring has the rule."""

    def __init__(self, updates_per_step: int, max_lag: float) -> None:
        self.updates_per_step = int(updates_per_step)
        self.max_lag = float(max_lag)
        self.earned = 0
        self.made = 0

    def credit(self, env_steps: int) -> None:
        self.earned += self.updates_per_step * int(env_steps)

    def record_update(self) -> None:
        self.made += 1

    @property
    def owed(self) -> int:
        return self.earned - self.made

    @property
    def may_update(self) -> bool:
        return self.owed >= 1

    @property
    def may_ingest(self) -> bool:
        return self.owed <= self.max_lag


@dataclass(frozen=True)
class ActorEpisodeMetrics(EpisodeMetrics):
    """A metrics.csv row of a run with workers: the runner's columns plus the worker that played it."""

    worker: int = 0  # 1..N; 0: the learner's own process (rows of a single-process run resumed with workers)


@dataclass
class _InFlight:
    """A ticket handed to a worker and not yet ended."""

    ticket: EpisodeTicket
    worker: int
    env_steps: int = 0
    loss_sum_at_start: float | None = None
    loss_count_at_start: int = 0


class DistributedTrainer(Trainer):
    """The multi-stage runner with actors; see the module docstring.  Same files as :class:`Trainer`."""

    metrics_type = ActorEpisodeMetrics

    def __init__(self, config: TrainConfig, out_dir: str | os.PathLike[str], *, workers: WorkerConfig,
                 resume: bool = False, force: bool = False, progress: bool = False, contract: Contract = CONTRACT_V1) -> None:
        super().__init__(config, out_dir, resume=resume, force=force, progress=progress, contract=contract)
        self.worker_config = workers
        self.env_steps_received = 0  # environment steps whose transitions reached the replay
        self.restarts = 0
        self._weights_version = 0
        # the weights a stage's tickets wait for: those published when the stage began (a resumed
        # stage: the first ones)
        self._stage_weights_version = 0
        self._published_at_step = 0
        self._loss_sum, self._loss_count = 0.0, 0
        self._pool: ActorPool | None = None
        self._ray: Any = None
        self._ratio: ReplayRatio | None = None
        self._in_flight: dict[int, list[_InFlight]] = {}
        self._requeued: deque[EpisodeTicket] = deque()

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, *, max_episodes: int | None = None) -> Path | None:
        """Train to the end (or ``max_episodes`` more episodes); returns model.pt when done."""
        started = time.monotonic()
        cfg = self.config
        remaining = max_episodes
        try:
            pool = self._open_pool()
            self._in_flight = {worker: [] for worker in range(1, pool.workers + 1)}
            lag = self.worker_config.max_owed_updates
            if lag is None:
                lag = float(cfg.runner.updates_per_step * self.worker_config.chunk_env_steps * pool.workers)
            self._ratio = ReplayRatio(cfg.runner.updates_per_step, lag)
            log.info("training with %d %s actors (%d update(s) per env step, at most %.0f owed)", pool.workers,
                     "Ray" if self.worker_config.use_ray else "process", cfg.runner.updates_per_step, lag)
            pool.start(self._weights_version, flat_weights(self.algo))
            for stage_idx in range(self.next_stage, len(cfg.stages)):
                stage_budget = cfg.stages[stage_idx].episodes - self.next_episode
                to_play = stage_budget if remaining is None else min(stage_budget, remaining)
                if to_play == 0:
                    return None  # --max-episodes ended with the previous stage, whose end is checkpointed
                if self.next_episode == 0:
                    self._begin_stage(stage_idx)
                    self._publish()
                self._play_stage(stage_idx, to_play, started)
                if remaining is not None:
                    remaining -= to_play
                if to_play < stage_budget:
                    self.save_checkpoint()  # --max-episodes: keep what ran, the last updates included
                    return None
        finally:
            self._close_pool()
            self._log_throughput(time.monotonic() - started)
        model = self.save_model()
        self._write_plot()
        return model

    def _log_throughput(self, elapsed_s: float) -> None:
        if self._ratio is not None:
            log.info("%d env steps and %d learner updates in %.0f s (%.0f steps/s, %.1f updates/s), %d actor restart(s)",
                     self.env_steps_received, self._ratio.made, elapsed_s, self.env_steps_received / max(elapsed_s, 1e-9),
                     self._ratio.made / max(elapsed_s, 1e-9), self.restarts)

    def _play_stage(self, stage_idx: int, to_play: int, started: float) -> None:
        """Hand out ``to_play`` tickets of the stage and learn until that many episodes ended."""
        stage = self.config.stages[stage_idx]
        ratio = self._ratio
        pool = self._pool
        bar = self._progress_bar(stage_idx)
        next_index, last_index = self.next_episode, self.next_episode + to_play
        ended, next_health_check = 0, 0.0
        try:
            while ended < to_play:
                for worker, held in self._in_flight.items():
                    while len(held) < self.worker_config.tickets_per_worker and (self._requeued or next_index < last_index):
                        if self._requeued:
                            ticket = self._requeued.popleft()
                        else:
                            ticket, next_index = self._new_ticket(stage_idx, next_index), next_index + 1
                        pool.assign(worker, ticket)
                        held.append(_InFlight(ticket, worker))
                if ratio.may_ingest:
                    for item in pool.receive(0.0 if ratio.may_update else 0.02):
                        ended += self._ingest(item, stage_idx, started, bar)
                if ratio.may_update:
                    self._learn(stage_idx)
                if time.monotonic() >= next_health_check:
                    self._restart_dead_workers()
                    next_health_check = time.monotonic() + 0.5
            while ratio.may_update:  # the stage's updates are made before the next stage starts
                self._learn(stage_idx)
        finally:
            if bar is not None:
                bar.close()
        if self.next_episode == stage.episodes:
            self.next_stage, self.next_episode = stage_idx + 1, 0
            self.save_checkpoint()

    def _new_ticket(self, stage_idx: int, index: int) -> EpisodeTicket:
        stage = self.config.stages[stage_idx]
        profile, spread = draw_episode_conditions(self.explore_rng, self.config.runner, stage)
        return EpisodeTicket(
            stage_index=stage_idx,
            episode_index=index,
            temperature=linear_temperature(stage.initial_temperature, index, stage.episodes),
            fault_profile=profile,
            start_spread_factor=spread,
            env_seed=episode_seed(self.config.seed, stage_idx, index),
            weights_version=self._stage_weights_version,
        )

    def _ingest(self, item: TransitionChunk | ActorFailure, stage_idx: int, started: float, bar: Any) -> int:
        """Store a chunk; returns 1 when it ended an episode (a metrics row was added)."""
        if isinstance(item, ActorFailure):  # bad input is refused as one process would; anything else is a defect
            raise (ConfigError if item.refused_input else RuntimeError)(f"worker {item.worker}: {item.error}")
        held = self._in_flight[item.worker]
        entry = next((e for e in held if e.ticket == item.ticket), None)
        if entry is None or item.ticket.stage_index != stage_idx:
            return 0  # a ticket that was handed out again after its worker died
        if item.obs.shape[0]:
            rows = self.replay.add_batch(item.obs, item.action, item.reward, item.next_obs, item.terminated)
            if self.worker_config.actor_priorities:
                self.replay.update_priorities(rows, item.td_errors)  # Ape-X: the actor's |delta| + xi, not p_MAX
        self.env_steps_received += item.env_steps
        if len(self.replay) >= max(self.config.learner.batch_size, self.config.runner.min_replay_before_learning):
            self._ratio.credit(item.env_steps)
        if entry.loss_sum_at_start is None:
            entry.loss_sum_at_start, entry.loss_count_at_start = self._loss_sum, self._loss_count
        entry.env_steps += item.env_steps
        if item.outcome is None:
            return 0
        held.remove(entry)
        stage = self.config.stages[stage_idx]
        self.next_episode += 1
        losses = self._loss_count - entry.loss_count_at_start
        row = ActorEpisodeMetrics(
            stage=stage_idx + 1,
            episode=self.next_episode,
            robots=stage.robots,
            **dataclasses.asdict(item.outcome),
            temperature=item.ticket.temperature,
            fault_profile=item.ticket.fault_profile,
            mean_loss=(self._loss_sum - entry.loss_sum_at_start) / losses if losses else float("nan"),
            wall_s=self._wall_offset_s + (time.monotonic() - started),
            worker=item.worker,
        )
        self.metrics.append(row)
        if bar is not None:
            bar.update(1)
            bar.set_postfix({"reward": f"{row.mean_joint_reward:.2f}", "D_T/n": f"{row.mean_discrepancy_per_robot:.1f}",
                             "end": row.end_reason, "worker": row.worker})
        last = self.next_episode == stage.episodes
        if not last and self.next_episode % self.config.runner.checkpoint_every_episodes == 0:
            self.save_checkpoint()  # the stage's last checkpoint waits for its owed updates
        return 1

    def _learn(self, stage_idx: int) -> None:
        """One learner step, with beta at the stage's progress (ended episodes plus those in flight)."""
        cfg = self.config
        stage = cfg.stages[stage_idx]
        playing = sum(e.env_steps for held in self._in_flight.values() for e in held) / stage.steps_per_episode
        beta = linear_beta((self.next_episode + playing) / stage.episodes, cfg.replay.beta_start, cfg.replay.beta_end)
        batch = self.replay.sample(cfg.learner.batch_size, beta)
        stats = self.algo.update(batch)
        self.replay.update_priorities(batch.indices, stats["td_errors"])
        self._loss_sum += stats["loss"]
        self._loss_count += 1
        self._ratio.record_update()
        if self.algo.learner_steps - self._published_at_step >= self.worker_config.weight_refresh_learner_steps:
            self._publish()

    def _publish(self) -> None:
        self._weights_version += 1
        self._published_at_step = self.algo.learner_steps
        self._pool.publish(self._weights_version, flat_weights(self.algo))

    def _begin_stage(self, stage_idx: int) -> None:
        super()._begin_stage(stage_idx)
        self._stage_weights_version = self._weights_version + 1  # _publish follows at once

    def _restart_dead_workers(self) -> None:
        for worker in self._pool.dead_workers():
            self.restarts += 1
            if self.restarts > 3 * self._pool.workers:
                raise RuntimeError(f"actors died {self.restarts} times (worker {worker} last); see the log above")
            unfinished = self._in_flight[worker]
            self._requeued.extendleft(reversed([e.ticket for e in unfinished]))
            unfinished.clear()
            self._pool.restart(worker)

    # ---- the pool ----------------------------------------------------------------------------
    def _open_pool(self) -> ActorPool:
        wc = self.worker_config
        common = dict(chunk_env_steps=wc.chunk_env_steps, queue_chunks_per_worker=wc.queue_chunks_per_worker)
        if not wc.use_ray:
            self._pool = ProcessActorPool(self.config, self.contract, workers=wc.workers,
                                          tickets_per_worker=wc.tickets_per_worker,
                                          weights_size=flat_weights(self.algo).shape[0], **common)
            return self._pool
        from training.cluster import connect_ray

        was_connected = _ray_connected()
        ray = connect_ray(wc.ray_address)
        self._ray = None if was_connected else ray  # shut down at the end only what this run connected
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        workers = wc.workers if wc.workers is not None else max(1, int(cpus) - 1)
        per_worker = 1.0 if workers <= cpus else cpus / workers
        if per_worker < 1.0:
            log.warning("%d Ray actors on %.0f CPUs: each gets %.2f CPU", workers, cpus, per_worker)
        self._pool = RayActorPool(ray, self.config, self.contract, workers=workers, cpus_per_worker=per_worker, **common)
        return self._pool

    def _close_pool(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        if self._ray is not None:
            self._ray.shutdown()
            self._ray = None


def _ray_connected() -> bool:
    import sys

    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized()

"""The actor side of a training run with workers (``swarm-train --workers N`` or ``--ray``).

An actor plays whole episodes that the learner hands it as :class:`EpisodeTicket` s, on its own
copy of the Q-networks, and sends what it saw in :class:`TransitionChunk` s of at most
``chunk_env_steps`` environment steps.  The episode is played as the single-process runner plays
it (:mod:`training.acting`: the same world, fault profile and start spread, the same
exploration at the ticket's temperature, the same thesis reward, transitions of failed robots
left out), with two differences:

* the actor does not learn; the learner (:mod:`training.distributed`) refreshes the actor's
  online and target weights every few learner steps (:meth:`EpisodeActor.set_weights`);
* every transition carries its initial priority, as in Ape-X (Horgan et al. 2018): the
  Double-DQN TD error of the actor's own copy, ``z - Q(s, a)`` with
  ``z = r + gamma (1 - terminated) Q_target(s', argmax_a Q_online(s', a))``; the learner stores
  ``|delta| + xi`` (instead of ``p_MAX``).

An episode's exploration draws come from a generator seeded by (run seed, stage, episode) and
its start from the runner's :func:`~training.runner.episode_seed`, so a ticket replayed after a
restart starts the same way; what it then does depends on the weights the actor holds, which
depend on timing: a run with workers is not bit-reproducible.

Two hosts run an :class:`EpisodeActor`: :func:`run_actor_process` (a ``multiprocessing``
process: tickets and chunks through bounded queues, weights through :class:`SharedWeights`) and
:class:`RayActorShell` (a Ray actor the learner calls chunk by chunk).  Both set torch to one
thread.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from runtime.contract import Contract
from runtime.errors import SwarmError
from sim_bridge.world.env import SwarmEnv
from sim_bridge.world.rewards import RewardConfig
from sim_bridge.world.tasks import TaskSpec, get_task
from training.acting import EpisodeReward, choose_actions, make_env
from training.algorithm import DoubleDQN
from training.config import TrainConfig
from training.runner import reward_task

__all__ = [
    "EpisodeTicket",
    "EpisodeOutcome",
    "TransitionChunk",
    "ActorFailure",
    "EpisodeActor",
    "SharedWeights",
    "flat_weights",
    "run_actor_process",
    "RayActorShell",
]

log = logging.getLogger(__name__)

#: how often a waiting actor process looks whether its learner is still there
_PARENT_CHECK_S = 0.2


@dataclass(frozen=True)
class EpisodeTicket:
    """One episode the learner wants played: everything that decides how it starts."""

    stage_index: int  # 0-based
    episode_index: int  # 0-based within the stage: decides the temperature and the start
    temperature: float
    fault_profile: str
    start_spread_factor: float | None  # None: the task's own
    env_seed: int
    weights_version: int  # played with weights at least this new (a new stage's start)

    @property
    def key(self) -> tuple[int, int]:
        return (self.stage_index, self.episode_index)


@dataclass(frozen=True)
class EpisodeOutcome:
    """What the actor measured over a whole episode (the metrics row's episode columns)."""

    mean_joint_reward: float  # mean over steps of the swarm's summed reward
    mean_discrepancy_per_robot: float
    min_discrepancy_per_robot: float
    max_discrepancy_per_robot: float
    steps: int
    collisions: int
    end_reason: str


@dataclass(frozen=True)
class TransitionChunk:
    """Consecutive steps of one episode: the live robots' transitions with their TD errors."""

    worker: int
    ticket: EpisodeTicket
    env_steps: int  # environment steps in this chunk (each gives one transition per live robot)
    obs: np.ndarray  # [m, K, F] float32
    action: np.ndarray  # [m] int64
    reward: np.ndarray  # [m] float32
    next_obs: np.ndarray  # [m, K, F] float32
    terminated: np.ndarray  # [m] bool
    td_errors: np.ndarray  # [m] float64, from the actor's copy of the networks
    outcome: EpisodeOutcome | None  # set on the episode's last chunk


@dataclass(frozen=True)
class ActorFailure:
    """An actor stopped on an exception; the learner stops the run with its text."""

    worker: int
    error: str
    refused_input: bool  # a SwarmError (bad input, as a one-process run would refuse it), not a defect

    @classmethod
    def of(cls, worker: int, exc: BaseException) -> "ActorFailure":
        frames = traceback.extract_tb(exc.__traceback__)
        where = f" (at {frames[-1].filename}:{frames[-1].lineno})" if frames else ""
        return cls(worker, f"{type(exc).__name__}: {' '.join(str(exc).split())}{where}", isinstance(exc, SwarmError))


def flat_weights(algo: DoubleDQN) -> np.ndarray:
    """Online then target parameters as one float32 vector (what actors receive)."""
    tensors = [*algo.online.state_dict().values(), *algo.target.state_dict().values()]
    return torch.cat([t.detach().reshape(-1).to(torch.float32) for t in tensors]).numpy()


def _load_flat_weights(algo: DoubleDQN, flat: np.ndarray) -> None:
    offset = 0
    for net in (algo.online, algo.target):
        state = {}
        for name, tensor in net.state_dict().items():
            n = tensor.numel()
            state[name] = torch.from_numpy(np.array(flat[offset : offset + n], dtype=np.float32)).reshape(tensor.shape)
            offset += n
        net.load_state_dict(state)
    if offset != flat.shape[0]:
        raise ValueError(f"weight vector has {flat.shape[0]} values; the networks hold {offset}")


class _Episode:
    """One episode in flight: the world, the last observation and the running sums."""

    def __init__(self, ticket: EpisodeTicket, env: SwarmEnv, reward_task: TaskSpec | None, reward_config: RewardConfig,
                 seed: int) -> None:
        self.ticket = ticket
        self.env = env
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, ticket.stage_index, ticket.episode_index]))
        self.obs, self.info = env.reset(seed=ticket.env_seed)
        self.reward = EpisodeReward(reward_task, reward_config, self.info)
        self.t = 0
        self.rewards_sum = 0.0
        self.dts: list[float] = []
        self.collisions = 0
        self.end_reason = "step_limit"
        self.done = False

    def outcome(self) -> EpisodeOutcome:
        return EpisodeOutcome(
            mean_joint_reward=self.rewards_sum / max(self.t, 1),
            mean_discrepancy_per_robot=float(np.mean(self.dts)),
            min_discrepancy_per_robot=float(np.min(self.dts)),
            max_discrepancy_per_robot=float(np.max(self.dts)),
            steps=self.t,
            collisions=self.collisions,
            end_reason=self.end_reason,
        )


class EpisodeActor:
    """Plays tickets chunk by chunk on its own copy of the networks; see the module docstring."""

    def __init__(self, config: TrainConfig, contract: Contract, worker: int, chunk_env_steps: int) -> None:
        self.config = config
        self.contract = contract
        self.worker = worker
        self.chunk_env_steps = int(chunk_env_steps)
        self.algo = DoubleDQN(config.learner)  # weights arrive from the learner before any episode
        self.weights_version = -1
        task = get_task(config.task)
        # how the runner scores a step (its Trainer builds the same two)
        self._reward_task = reward_task(task, config.reward_task_params)
        self._reward_config = RewardConfig(moving_penalty=task.moving_penalty, collision_penalty=task.collision_penalty)
        self._tickets: deque[EpisodeTicket] = deque()
        self._episode: _Episode | None = None
        self._envs: dict[tuple[int, str, float | None], SwarmEnv] = {}
        self._envs_stage = -1

    # ---- what the host asks -------------------------------------------------------------------
    def set_weights(self, version: int, flat: np.ndarray) -> None:
        _load_flat_weights(self.algo, flat)
        self.weights_version = int(version)

    def assign(self, ticket: EpisodeTicket) -> None:
        self._tickets.append(ticket)

    @property
    def has_work(self) -> bool:
        return self._episode is not None or bool(self._tickets)

    @property
    def waiting_for_weights(self) -> bool:
        """True when the next episode needs newer weights than the ones held."""
        return self._episode is None and bool(self._tickets) and self._tickets[0].weights_version > self.weights_version

    def play_chunk(self) -> TransitionChunk | None:
        """Up to ``chunk_env_steps`` steps of the current episode (starting the next ticket if
        none is in flight); None when there is no ticket or its weights have not arrived."""
        if self._episode is None:
            if not self._tickets or self.waiting_for_weights:
                return None
            self._episode = self._start(self._tickets.popleft())
        episode = self._episode
        stage = self.config.stages[episode.ticket.stage_index]
        runner = self.config.runner
        start_t = episode.t
        parts: list[tuple[np.ndarray, ...]] = []
        while not episode.done and episode.t - start_t < self.chunk_env_steps:
            q = self.algo.q_values(episode.obs)  # [n, 5]
            actions = choose_actions(q, episode.ticket.temperature, episode.rng, runner)
            alive = episode.info["alive"]
            prev_positions = episode.info["poses"][:, :2]
            next_obs, terminated, truncated, info = episode.env.step(actions)
            reward = episode.reward.step(prev_positions, info)  # [n]
            live = np.flatnonzero(alive)
            parts.append((episode.obs[live], actions[live], reward[live], next_obs[live], np.full(live.size, terminated)))
            episode.rewards_sum += float(reward[live].sum())
            episode.dts.append(info["discrepancy_per_robot"])
            episode.collisions += int(info["collided"].sum() > 0)
            episode.obs, episode.info = next_obs, info
            episode.t += 1
            if terminated or truncated or episode.t >= stage.steps_per_episode:
                if terminated or truncated:
                    episode.end_reason = info["end_reason"]
                episode.done = True
        obs, action, reward, next_obs, terminated = (np.concatenate(column) for column in zip(*parts))
        outcome = episode.outcome() if episode.done else None
        if episode.done:
            self._episode = None
        return TransitionChunk(
            worker=self.worker,
            ticket=episode.ticket,
            env_steps=episode.t - start_t,
            obs=obs.astype(np.float32, copy=False),
            action=action.astype(np.int64, copy=False),
            reward=reward.astype(np.float32),
            next_obs=next_obs.astype(np.float32, copy=False),
            terminated=terminated.astype(bool, copy=False),
            td_errors=self.td_errors(obs, action, reward, next_obs, terminated),
            outcome=outcome,
        )

    def td_errors(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
                  terminated: np.ndarray) -> np.ndarray:
        """Double-DQN TD errors [m] of transitions under this actor's online and target networks."""
        if obs.shape[0] == 0:
            return np.zeros(0)
        obs_t = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        with torch.no_grad():
            z = self.algo.compute_targets(
                torch.as_tensor(reward, dtype=torch.float32),
                torch.from_numpy(np.ascontiguousarray(next_obs, dtype=np.float32)),
                torch.as_tensor(terminated, dtype=torch.bool),
            )
            q = self.algo.online(obs_t).gather(1, torch.as_tensor(action, dtype=torch.int64)[:, None]).squeeze(1)
        return (z - q).numpy().astype(np.float64)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    # ---- episodes -----------------------------------------------------------------------------
    def _start(self, ticket: EpisodeTicket) -> _Episode:
        if ticket.stage_index != self._envs_stage:  # a stage's worlds are not used by the next one
            self.close()
            self._envs_stage = ticket.stage_index
        stage = self.config.stages[ticket.stage_index]
        key = (stage.robots, ticket.fault_profile, ticket.start_spread_factor)
        if key not in self._envs:
            self._envs[key] = make_env(self.config, self.contract, stage, ticket.fault_profile, ticket.start_spread_factor)
        return _Episode(ticket, self._envs[key], self._reward_task, self._reward_config, self.config.seed)


# ---- host 1: a multiprocessing process -------------------------------------------------------
class SharedWeights:
    """The learner's latest weights in shared memory: a float32 vector and its version.

    Only the learner writes (:meth:`publish`); each actor process copies the vector when the
    version is newer than its own (:meth:`refresh`), so a refresh costs one comparison when
    nothing changed.  No lock: a sequence number, odd while the learner writes, tells a reader
    to copy again (a lock held by an actor killed mid-copy would stop the learner for good).
    """

    def __init__(self, context: Any, size: int) -> None:
        self._values = context.RawArray("f", int(size))
        self._version = context.RawValue("q", -1)
        self._sequence = context.RawValue("q", 0)

    def publish(self, version: int, flat: np.ndarray) -> None:
        self._sequence.value += 1  # odd: being written
        np.frombuffer(self._values, dtype=np.float32)[:] = flat
        self._version.value = int(version)
        self._sequence.value += 1  # even: whole

    def refresh(self, actor: EpisodeActor) -> None:
        if self._version.value <= actor.weights_version:
            return
        for _ in range(1000):  # a learner killed mid-write leaves the sequence odd: give up, keep the old copy
            before = self._sequence.value
            if before % 2 == 0:
                flat = np.frombuffer(self._values, dtype=np.float32).copy()
                version = int(self._version.value)
                if self._sequence.value == before:
                    actor.set_weights(version, flat)
                    return
            time.sleep(0.0005)


def _parent_alive() -> bool:
    parent = multiprocessing.parent_process()
    return parent is None or parent.is_alive()


def run_actor_process(worker: int, config: TrainConfig, contract: Contract, chunk_env_steps: int,
                      tickets: Any, chunks: Any, weights: SharedWeights, stop: Any) -> None:
    """An actor process: take tickets, play them, put chunks; ends on a None ticket, the stop
    event or its learner's death (a killed learner leaves no actor behind)."""
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the learner stops its actors
    actor = EpisodeActor(config, contract, worker, chunk_env_steps)
    try:
        while not stop.is_set() and _parent_alive():
            weights.refresh(actor)
            if not actor.has_work:
                try:
                    ticket = tickets.get(timeout=_PARENT_CHECK_S)
                except queue.Empty:
                    continue
                if ticket is None:
                    break
                actor.assign(ticket)
                continue
            if actor.waiting_for_weights:
                time.sleep(0.005)
                continue
            chunk = actor.play_chunk()
            while chunk is not None:  # a full queue: the learner is behind, so wait (bounded queue)
                try:
                    chunks.put(chunk, timeout=_PARENT_CHECK_S)
                    break
                except queue.Full:
                    if stop.is_set() or not _parent_alive():
                        return
    except Exception as exc:  # report it; the learner stops the run with this text
        log.debug("worker %d failed", worker, exc_info=True)
        try:
            chunks.put(ActorFailure.of(worker, exc), timeout=5)
        except queue.Full:
            pass
        raise SystemExit(1) from None
    finally:
        actor.close()
        chunks.cancel_join_thread()  # never block this process's exit on a queue nobody reads


# ---- host 2: a Ray actor ---------------------------------------------------------------------
class RayActorShell:
    """An :class:`EpisodeActor` as a Ray actor (``ray.remote(RayActorShell)``): the learner assigns
    tickets and asks for one chunk at a time, passing new weights along with the request."""

    def __init__(self, config: TrainConfig, contract: Contract, worker: int, chunk_env_steps: int) -> None:
        torch.set_num_threads(1)
        self.actor = EpisodeActor(config, contract, worker, chunk_env_steps)

    def assign(self, ticket: EpisodeTicket) -> None:
        self.actor.assign(ticket)

    def play(self, version: int | None, flat: np.ndarray | None) -> TransitionChunk | None:
        if version is not None and flat is not None:
            self.actor.set_weights(version, flat)
        return self.actor.play_chunk()

"""Several swarms stepped together in one process: the rollouts of one PPO iteration.

Each of the ``swarms`` worlds is a :class:`sim_bridge.world.env.SwarmEnv` (the PyBullet twin,
the fault model and the contract, exactly what DDQN training and evaluation use), made for the
episode's drawn fault profile and start spread (:func:`training.acting.make_env`).  Every tick
the windows of all E x n robots go through the actor as one batch; then each world steps.

An iteration starts every swarm on a fresh episode and runs ``steps_per_episode`` ticks, so a
checkpoint between iterations holds no world state and a resumed run plays what an
uninterrupted one plays.  An episode that ends early (collision, completed, diverged) is
followed at once by the next one, which the iteration's end cuts (bootstrapped).  Episode seeds
come from (run seed, stage, number of episodes started in the stage), in swarm order.

Reward per robot: the thesis reward of the task's discrepancy (:class:`training.acting.EpisodeReward`,
with the preset's ``reward_task_params``), plus ``potential_coef`` shaping (see
:class:`training.ppo.config.PPOConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.contract import Contract
from sim_bridge.world.env import SwarmEnv
from sim_bridge.world.rewards import RewardConfig
from sim_bridge.world.tasks import TaskSpec, get_task
from training.acting import EpisodeReward, make_env
from training.config import RunnerConfig, StageConfig, TrainConfig
from training.ppo.config import PPOStageConfig, PPOTrainConfig
from training.ppo.learner import PPO, Rollout
from training.ppo.networks import privileged_features

__all__ = ["EpisodeStats", "SwarmSet"]


@dataclass
class EpisodeStats:
    """One finished (or cut) training episode."""

    steps: int = 0
    reward_sum: float = 0.0  # summed over robots and ticks (thesis reward + shaping)
    discrepancies: list[float] = field(default_factory=list)  # D_T/n after every tick
    collisions: int = 0  # ticks with a collision onset
    end_reason: str = "cut"
    fault_profile: str = "none"


def _seed(run_seed: int, stage: int, episode: int) -> int:
    from training.runner import episode_seed

    return episode_seed(run_seed, stage, episode)


class SwarmSet:
    """The E worlds of one stage and the rollout they play; see the module docstring."""

    def __init__(self, config: PPOTrainConfig, contract: Contract, stage_idx: int, rng: np.random.Generator,
                 reward_task: TaskSpec | None) -> None:
        self.config = config
        self.contract = contract
        self.stage_idx = stage_idx
        self.stage: PPOStageConfig = config.stages[stage_idx]
        self.rng = rng
        task = get_task(config.task)
        self.reward_config = RewardConfig(moving_penalty=task.moving_penalty, collision_penalty=task.collision_penalty)
        self.reward_task = reward_task
        self.episodes_started = 0
        self.envs: list[SwarmEnv | None] = [None] * config.ppo.swarms

    def close(self) -> None:
        for k, env in enumerate(self.envs):
            if env is not None:
                env.close()
            self.envs[k] = None

    # ---- episodes ----------------------------------------------------------------------------
    def _start(self, e: int) -> tuple[np.ndarray, dict, EpisodeReward, EpisodeStats]:
        """A new episode in swarm ``e``: profile and spread drawn, a fresh world, reset with its seed."""
        stage, runner = self.stage, self.config.runner
        profiles = runner.fault_profiles
        profile = profiles[int(self.rng.integers(len(profiles)))] if len(profiles) > 1 else profiles[0]
        spreads = stage.start_spread_factors
        spread = spreads[int(self.rng.integers(len(spreads)))] if spreads else stage.start_spread_factor
        old = self.envs[e]
        if old is not None:
            old.close()
        self.envs[e] = env = make_env(self._ddqn_view(), self.contract, self._ddqn_stage(), profile, spread)
        obs, info = env.reset(seed=_seed(self.config.seed, self.stage_idx, self.episodes_started))
        self.episodes_started += 1
        return obs, info, EpisodeReward(self.reward_task, self.reward_config, info), EpisodeStats(fault_profile=profile)

    def _ddqn_stage(self) -> StageConfig:
        s = self.stage  # make_env reads robots and steps_per_episode only
        return StageConfig(robots=s.robots, episodes=s.episodes, steps_per_episode=s.steps_per_episode,
                           initial_temperature=0.0, learning_rate=s.learning_rate)

    def _ddqn_view(self) -> TrainConfig:
        r = self.config.runner  # make_env reads the task and the episode-end rules only
        return TrainConfig(task=self.config.task, stages=(self._ddqn_stage(),), runner=RunnerConfig(
            end_on_collision=r.end_on_collision, completed_total=r.completed_total, fault_profiles=r.fault_profiles))

    def _privileged(self, info: dict, tick: int, ppo: PPO) -> np.ndarray:
        n = self.stage.robots
        if not ppo.privileged:
            return np.zeros((n, 0), dtype=np.float32)
        return privileged_features(info["poses"], info["discrepancy"], info["alive"], tick / self.stage.steps_per_episode)

    def _shaping(self, info_prev: dict, info: dict, terminated: bool) -> np.ndarray:
        coef = self.config.ppo.potential_coef
        if coef == 0.0:
            return 0.0  # type: ignore[return-value]
        phi_prev = -coef * np.log1p(np.maximum(info_prev["discrepancy"], 0.0))
        phi_now = 0.0 if terminated else -coef * np.log1p(np.maximum(info["discrepancy"], 0.0))
        return self.config.ppo.gamma * phi_now - phi_prev  # [n]

    # ---- one iteration -------------------------------------------------------------------------
    def rollout(self, ppo: PPO) -> tuple[Rollout, list[EpisodeStats]]:
        E, n, T = self.config.ppo.swarms, self.stage.robots, self.stage.steps_per_episode
        k, f = self.contract.window_shape
        P = ppo.privileged
        gamma = self.config.ppo.gamma
        buf = Rollout(
            obs=np.zeros((T, E, n, k, f), np.float32), privileged=np.zeros((T, E, n, P), np.float32),
            actions=np.zeros((T, E, n), np.int64), logprobs=np.zeros((T, E, n), np.float32),
            values=np.zeros((T, E, n), np.float32), rewards=np.zeros((T, E, n), np.float32),
            ends=np.zeros((T, E), bool), live=np.zeros((T, E, n), bool), next_values=np.zeros((E, n), np.float32),
        )
        state = [self._start(e) for e in range(E)]  # (obs, info, reward, stats) per swarm
        ticks = [0] * E
        finished: list[EpisodeStats] = []
        bootstrap: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (t, e, last obs, its privileged)
        for t in range(T):
            for e, (obs, info, _, _) in enumerate(state):
                buf.obs[t, e] = obs
                buf.privileged[t, e] = self._privileged(info, ticks[e], ppo)
                buf.live[t, e] = info["alive"]
            actions, logp = ppo.act(buf.obs[t].reshape(E * n, k, f), self.rng)
            buf.actions[t], buf.logprobs[t] = actions.reshape(E, n), logp.reshape(E, n)
            for e in range(E):
                obs, info, reward_fn, stats = state[e]
                env = self.envs[e]
                assert env is not None  # _start made it
                next_obs, terminated, truncated, next_info = env.step(buf.actions[t, e])
                reward = reward_fn.step(info["poses"][:, :2], next_info) + self._shaping(info, next_info, terminated)
                ticks[e] += 1
                stats.steps += 1
                stats.discrepancies.append(next_info["discrepancy_per_robot"])
                stats.collisions += int(next_info["collided"].any())
                live = buf.live[t, e]
                stats.reward_sum += float(reward[live].sum())
                ended = terminated or truncated
                if truncated and not terminated:  # the step limit is not terminal: bootstrap V(s_last) below
                    bootstrap.append((t, e, next_obs, self._privileged(next_info, ticks[e], ppo)))
                buf.rewards[t, e] = reward
                if ended:
                    buf.ends[t, e] = True
                    stats.end_reason = str(next_info["end_reason"])
                    finished.append(stats)
                    if t + 1 < T:
                        state[e] = self._start(e)
                        ticks[e] = 0
                    else:
                        state[e] = (next_obs, next_info, reward_fn, stats)
                else:
                    state[e] = (next_obs, next_info, reward_fn, stats)
        for e, (obs, info, _, stats) in enumerate(state):
            if not buf.ends[T - 1, e]:  # cut by the iteration's end
                buf.next_values[e] = ppo.value(obs, self._privileged(info, ticks[e], ppo))
                finished.append(stats)
        # the critic of this iteration (not updated yet) over every window at once: one batch is
        # far cheaper than T small ones
        buf.values[:] = ppo.value(buf.obs.reshape(-1, k, f), buf.privileged.reshape(T * E * n, P)).reshape(T, E, n)
        for t, e, last_obs, last_priv in bootstrap:
            buf.rewards[t, e] += gamma * ppo.value(last_obs, last_priv)
        return buf, finished

"""What an acting agent does in a training episode, in one place for every process that acts.

The single-process runner (:mod:`training.runner`) and the actor processes of a run with workers
(:mod:`training.actors`) play episodes the same way; these are the pieces they share:

* :func:`make_env` -- the world of one episode: the stage's swarm size and step limit, the drawn
  fault profile and start spread, the runner's episode-end rules;
* :func:`draw_episode_conditions` -- the fault profile and start spread an episode is played
  with, drawn uniformly from the preset's lists (no draw when a list has one entry);
* :func:`choose_actions` -- the exploration policy on the online network's Q-values;
* :class:`EpisodeReward` -- the thesis reward of each step, from the task's own discrepancy or,
  with the preset's ``reward_task_params``, from the re-parametrised task's (carried from step to
  step).

Every random draw takes the caller's ``numpy.random.Generator``: which stream a draw comes from
decides what a seeded run reproduces, so it stays the caller's choice.
"""

from __future__ import annotations

import numpy as np

from runtime.contract import Contract
from sim_bridge.world.env import EnvConfig, SwarmEnv
from sim_bridge.world.rewards import RewardConfig, thesis_reward
from sim_bridge.world.tasks import TaskSpec
from sim_bridge.world.twin import TwinConfig
from training.config import RunnerConfig, StageConfig, TrainConfig
from training.exploration import boltzmann_action, epsilon_greedy_action

__all__ = ["make_env", "draw_episode_conditions", "choose_actions", "EpisodeReward"]


def make_env(config: TrainConfig, contract: Contract, stage: StageConfig, profile: str, spread: float | None) -> SwarmEnv:
    """A fresh environment for episodes of ``stage`` with fault ``profile`` and start ``spread``."""
    twin = None
    if spread is not None:
        twin = TwinConfig(n_robots=stage.robots, start_spread_factor=spread)
    return SwarmEnv(
        EnvConfig(
            task=config.task,
            n_robots=stage.robots,
            max_steps=stage.steps_per_episode,
            faults=profile,
            end_on_collision=config.runner.end_on_collision,
            completed_total=config.runner.completed_total,
            twin=twin,
        ),
        contract,
    )


def draw_episode_conditions(rng: np.random.Generator, runner: RunnerConfig, stage: StageConfig) -> tuple[str, float | None]:
    """(fault profile, start spread factor or None for the task's own) of the next episode."""
    profiles = runner.fault_profiles
    profile = profiles[int(rng.integers(len(profiles)))] if len(profiles) > 1 else profiles[0]
    spreads = stage.start_spread_factors
    spread = spreads[int(rng.integers(len(spreads)))] if spreads else stage.start_spread_factor
    return profile, spread


def choose_actions(q: np.ndarray, temperature: float, rng: np.random.Generator, runner: RunnerConfig) -> np.ndarray:
    """One action per robot [n] from Q-values [n, A]: the runner's exploration at ``temperature``."""
    if runner.exploration == "boltzmann":
        return boltzmann_action(q, temperature, rng, runner.min_temperature)
    return epsilon_greedy_action(q, temperature, rng)


class EpisodeReward:
    """The thesis reward of each step of one episode.

    ``reward_task`` None: the task's own discrepancies, as the environment reports them.
    Otherwise the same formula with the discrepancy of ``reward_task`` (the preset's
    ``reward_task_params``), whose previous value is carried from step to step.
    """

    def __init__(self, reward_task: TaskSpec | None, reward_config: RewardConfig, first_info: dict) -> None:
        self.reward_task = reward_task
        self.reward_config = reward_config
        # D_i(t) of the reward's own task, carried from step to step
        self._d = None if reward_task is None else reward_task.discrepancy(first_info["poses"][:, :2])

    def step(self, prev_positions: np.ndarray, info: dict) -> np.ndarray:
        """Per-robot rewards [n] of the step that moved the robots from ``prev_positions`` to ``info``."""
        if self.reward_task is None:  # the thesis reward from the task's own discrepancy
            d_now, d_prev, d_only_moved = info["discrepancy"], info["discrepancy_prev"], info["discrepancy_only_moved"]
        else:  # same formula, discrepancy with the preset's reward_task_params
            positions = info["poses"][:, :2]
            d_prev, d_now = self._d, self.reward_task.discrepancy(positions)
            d_only_moved = self.reward_task.discrepancy_only_moved(prev_positions, positions)
            self._d = d_now
        return thesis_reward(d_now, d_prev, d_only_moved, info["moved"], info["collided"], self.reward_config)  # [n]

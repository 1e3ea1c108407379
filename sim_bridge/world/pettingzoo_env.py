"""A PettingZoo ``ParallelEnv`` over :class:`sim_bridge.world.env.SwarmEnv`.

Agents are ``"robot_0" .. "robot_{n-1}"``; each observes its ``[4, 33]`` window and
picks one of the 5 contract actions.  Rewards are the thesis' per-agent rewards
(:func:`sim_bridge.world.rewards.thesis_reward` with the task's U_M and U_C).  The swarm
shares one episode, so every agent terminates or truncates together; agents are
removed from ``env.agents`` when the episode ends, as PettingZoo expects.
"""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from runtime.contract import CONTRACT_V1, Contract
from sim_bridge.world.env import EnvConfig, SwarmEnv
from sim_bridge.world.rewards import RewardConfig, thesis_reward

__all__ = ["SwarmParallelEnv", "parallel_env"]


class SwarmParallelEnv(ParallelEnv):
    metadata = {"name": "swarm_epuck_v1", "render_modes": [], "is_parallelizable": True}

    def __init__(self, config: EnvConfig, contract: Contract = CONTRACT_V1) -> None:
        self._env = SwarmEnv(config, contract)
        self.contract = contract
        self.possible_agents = [f"robot_{i}" for i in range(config.n_robots)]
        self.agents: list[str] = []
        task = self._env.task
        self._reward_config = RewardConfig(moving_penalty=task.moving_penalty, collision_penalty=task.collision_penalty)
        self.render_mode = None

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        # readings and distances are in [0, 1], bearings in [-1, 1)
        return spaces.Box(low=-1.0, high=1.0, shape=self.contract.window_shape, dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(self.contract.n_actions)

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, info = self._env.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return self._per_agent(obs), {a: self._agent_info(info, i) for i, a in enumerate(self.agents)}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("step() after the episode ended; call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for agents {missing}")
        acts = np.array([int(actions[a]) for a in self.possible_agents], dtype=np.int64)
        obs, terminated, truncated, info = self._env.step(acts)
        rewards = thesis_reward(
            info["discrepancy"],
            info["discrepancy_prev"],
            info["discrepancy_only_moved"],
            info["moved"],
            info["collided"],
            self._reward_config,
        )
        agents = self.agents
        out_obs = self._per_agent(obs)
        out_rewards = {a: float(rewards[i]) for i, a in enumerate(agents)}
        out_term = {a: bool(terminated) for a in agents}
        out_trunc = {a: bool(truncated) for a in agents}
        out_info = {a: self._agent_info(info, i) for i, a in enumerate(agents)}
        if terminated or truncated:
            self.agents = []
        return out_obs, out_rewards, out_term, out_trunc, out_info

    def close(self) -> None:
        self._env.close()

    def _per_agent(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[i] for i, a in enumerate(self.possible_agents)}

    @staticmethod
    def _agent_info(info: dict, i: int) -> dict:
        return {
            "discrepancy": float(info["discrepancy"][i]),
            "total_discrepancy": info["total_discrepancy"],
            "collided": bool(info["collided"][i]),
            "end_reason": info["end_reason"],
        }


def parallel_env(task: str = "dispersion", n_robots: int = 5, **kwargs) -> SwarmParallelEnv:
    return SwarmParallelEnv(EnvConfig(task=task, n_robots=n_robots, **kwargs))

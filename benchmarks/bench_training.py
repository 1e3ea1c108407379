"""Training throughput: environment steps/s and whole training steps/s (env + learner).

Prints, per swarm size and batch size (the thesis' 2000 and the fast presets' 128):

* env steps/s: SwarmEnv.step (twin, sensors, faults, task discrepancy, contract features)
  with Boltzmann actions from the online network and the thesis reward, no learning;
* learner updates/s: replay sample + Double-DQN update + priority update;
* training steps/s: one env step + one update, as the runner does (updates_per_step = 1),
  and the implied wall time of the paper and fast curricula for each task (with each
  preset's updates_per_step; the env cost is dispersion's, the cheapest task to score:
  the square lattice's exact cover search adds ~2-11 ms per step at 6-9 robots).

Single process, torch threads 1 (the runner's default).  Usage::

    python benchmarks/bench_training.py [--seconds 4]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from sim_bridge.world.env import EnvConfig, SwarmEnv
from sim_bridge.world.rewards import thesis_reward
from training.algorithm import DoubleDQN, DQNConfig
from training.config import load_preset
from training.exploration import boltzmann_action
from training.replay import PrioritizedReplay, linear_beta


def measure(n_robots: int, batch: int, seconds: float, learn: bool, update_only: bool = False) -> float:
    algo = DoubleDQN(DQNConfig(batch_size=batch, optimizer="adam"), seed=0)
    replay = PrioritizedReplay(50_000, rng=np.random.default_rng(0))
    rng = np.random.default_rng(1)
    # a world that never ends an episode: the benchmark measures steps, not episodes
    endless = EnvConfig(
        task="dispersion", n_robots=n_robots, max_steps=10**9, end_on_collision=False,
        diverged_per_robot=math.inf, completed_total=-math.inf,
    )
    with SwarmEnv(endless) as env:
        obs, info = env.reset(seed=0)
        # fill the replay so sampling cost is realistic
        while len(replay) < max(batch, 5000):
            actions = rng.integers(0, 5, n_robots)
            nxt, *_ = env.step(actions)
            replay.add_batch(obs, actions, np.zeros(n_robots), nxt, np.zeros(n_robots, bool))
            obs = nxt
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            if not update_only:
                actions = boltzmann_action(algo.q_values(obs), 1.0, rng)
                nxt, term, trunc, info = env.step(actions)
                r = thesis_reward(info["discrepancy"], info["discrepancy_prev"], info["discrepancy_only_moved"], info["moved"], info["collided"])
                replay.add_batch(obs, actions, r, nxt, np.full(n_robots, term))
                obs = nxt
            if learn or update_only:
                b = replay.sample(batch, linear_beta(0.5))
                stats = algo.update(b)
                replay.update_priorities(b.indices, stats["td_errors"])
            steps += 1
        return steps / (time.perf_counter() - start)


def curriculum_steps(preset: str, task: str) -> tuple[int, int]:
    """(environment steps with every episode at its step limit, learner updates per step)."""
    config = load_preset(preset, task)
    return sum(s.episodes * s.steps_per_episode for s in config.stages), config.runner.updates_per_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    print(f"one core, torch threads 1, {args.seconds:.0f} s per figure")
    print(f"{'robots':>6} {'batch':>6} | {'env steps/s':>11} {'updates/s':>9} {'train steps/s':>13}")
    env_rate: dict[int, float] = {}
    update_rate: dict[tuple[int, int], float] = {}
    for n in (3, 7):
        env_rate[n] = measure(n, 128, args.seconds, learn=False)
        for batch in (128, 2000):
            update_rate[(n, batch)] = measure(n, batch, args.seconds, learn=False, update_only=True)
            train = measure(n, batch, args.seconds, learn=True)
            print(f"{n:>6} {batch:>6} | {env_rate[n]:>11.0f} {update_rate[(n, batch)]:>9.1f} {train:>13.1f}")
    print("\nupper bound on curriculum wall time at 7 robots (every episode to its step limit;")
    print("per step: one env step + the preset's updates_per_step learner updates):")
    for task in ("dispersion", "square_lattice", "aggregation", "chain"):
        for preset, batch in (("paper", 2000), ("fast", 128)):
            steps, updates = curriculum_steps(preset, task)
            seconds = steps * (1.0 / env_rate[7] + updates / update_rate[(7, batch)])
            print(f"  {task:<15} {preset:<6} {steps:>6} steps x {updates} update(s)  ~{seconds / 60:6.1f} min")


if __name__ == "__main__":
    main()

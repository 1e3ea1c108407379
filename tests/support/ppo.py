"""Tiny PPO runs for tests: a real ``swarm-train --algo ppo`` run of a few seconds."""

from __future__ import annotations

from pathlib import Path

from training.ppo.config import PPOConfig, PPORunnerConfig, PPOStageConfig, PPOTrainConfig

__all__ = ["tiny_ppo_config", "train_tiny_ppo"]


def tiny_ppo_config(seed: int = 0, *, updates: int = 2, task: str = "dispersion", learning_rate: float = 3e-3) -> PPOTrainConfig:
    """Two swarms of 3 robots, 20-tick episodes, ``updates`` PPO updates; learns nothing worth deploying."""
    return PPOTrainConfig(
        task=task, seed=seed, preset="test",
        stages=(PPOStageConfig(robots=3, episodes=2 * updates, steps_per_episode=20, learning_rate=learning_rate),),
        ppo=PPOConfig(swarms=2, minibatch_size=60, update_epochs=2),
        runner=PPORunnerConfig(checkpoint_every_updates=1),
    )


def train_tiny_ppo(out: Path, seed: int = 0, **kwargs) -> Path:
    """Train :func:`tiny_ppo_config` into ``out``; returns its model.pt."""
    from training.ppo.runner import PPOTrainer

    model = PPOTrainer(tiny_ppo_config(seed, **kwargs), out, force=True).run()
    assert model is not None
    return model

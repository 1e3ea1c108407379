"""Shared-parameter PPO (``swarm-train --algo ppo``): a second learner beside the thesis' Double DQN.

:mod:`.config` (the preset's shape), :mod:`.networks` (actor = the DDQN's network read as logits,
centralised critic), :mod:`.learner` (GAE, clipped objective, value loss, entropy bonus),
:mod:`.swarms` (several swarms stepped together), :mod:`.runner` (stages, files).
"""

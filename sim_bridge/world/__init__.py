"""The training world: twin, fault models, tasks, environment, rewards, episodes, PettingZoo adapter.

Imports ``runtime`` (the contract, so the twin produces what firmware produces) and nothing of
``sim_bridge.sil``.
"""

"""The software-in-the-loop rig: the bridge (firmware emulation and radio over real links), the
``swarm-sil`` launcher and the ``swarm-sim`` / ``swarm-sil`` command lines.

Imports ``sim_bridge.world`` and ``runtime``; nothing imports it but tools and tests.
"""

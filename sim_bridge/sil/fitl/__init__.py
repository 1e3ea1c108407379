"""Firmware in the loop: real firmware processes play every robot's firmware, the twin keeps the physics.

:mod:`~sim_bridge.sil.fitl.physics_port` (the wire format between the twin and a firmware),
:mod:`~sim_bridge.sil.fitl.side` (the bridge's :class:`~sim_bridge.sil.fitl.side.PhysicsPortSide`),
:mod:`~sim_bridge.sil.fitl.c_firmware` (``swarm-sil --firmware c``), :mod:`~sim_bridge.sil.fitl.standin`
(C firmware robots for the HIL suite) and :mod:`~sim_bridge.sil.fitl.firmware_build` (building ``firmware/`` with the host compiler).
"""

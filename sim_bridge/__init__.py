"""The simulated side of the toolkit, in two sub-packages that import one way (sil -> world -> runtime).

``sim_bridge.world``  the training world: the PyBullet twin of the e-puck swarm, its sensor and
                      radio fault models, the task discrepancies, the batched environment, the
                      thesis reward, episode bookkeeping and the PettingZoo adapter.
``sim_bridge.sil``    the software-in-the-loop rig: the bridge that plays every robot's firmware
                      and the radio between runtimes over real links, the ``swarm-sil`` launcher
                      that starts it with one ``swarm-runtime`` process per robot, and the CLIs.

Training needs only ``world``; nothing in ``world`` imports ``sil``.
"""

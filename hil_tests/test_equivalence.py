"""Lockstep SIL equals the in-process evaluation, tick for tick, on both transports.

The in-process side is ``training.evaluate.run_test`` (what ``swarm-eval`` runs) with the
same ONNX model and seed; the SIL side is ``swarm-sil --lockstep``: the bridge process and
one ``swarm-runtime`` process per robot, real sockets.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from runtime.guard import GuardConfig
from training.evaluate import EvalConfig, run_test

pytestmark = pytest.mark.twin


def _port_base(link: str, n: int, used) -> int:
    if link == "mavlink":
        base = free_port_base(n)
        used.ports += [base + k for k in range(1, n + 1)]
        return base
    return int(np.random.default_rng().integers(30000, 40000))  # multicast ports are shared: pick a random bus set


@pytest.mark.slow
@pytest.mark.parametrize("link", ["mavlink", "can"])
def test_lockstep_sil_actions_and_trajectory_equal_the_in_process_run(link, varied_model: Path, used, tmp_path):
    from runtime.policy import OnnxPolicy

    n, steps, seed = 4, 30, 7
    config = SilConfig(task="dispersion", n_robots=n, link=link, steps=steps, seed=seed, lockstep=True,
                       model=varied_model, port_base=_port_base(link, n, used))
    report = run_sil(config, json_path=tmp_path / "sil.json")
    ref = run_test(OnnxPolicy(varied_model), EvalConfig(guard=GuardConfig(), task="dispersion", seed=seed, max_steps=steps), n, 0, record=True)
    s = report.summary
    assert report.ok, report.crashed
    assert s["steps"] == len(ref.actions) > 0
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))
    assert s["final_discrepancy_per_robot"] == ref.final_discrepancy_per_robot
    assert s["collisions"] == ref.collisions
    assert len({a for tick in ref.actions for a in tick}) >= 2, "the test policy should vary its actions"
    assert all(r.ticks == s["steps"] and r.lockstep_timeouts == 0 for r in report.robots)

"""Lockstep SIL with the C backend equals the ONNX run, tick for tick.

The policy is exported with ``swarm-export --target c99``; ``swarm-sil --lockstep --model DIR``
runs the bridge and one ``swarm-runtime --model DIR`` process per robot, each running the
compiled C (a folder is loaded by nothing else: the ONNX backend refuses folders).  The
reference is the in-process evaluation (``training.evaluate.run_test``, what ``swarm-eval``
runs) of the same policy's ONNX model, which ``test_equivalence.py`` proves equal to a
lockstep SIL run with the ONNX backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from export.c99.toolchain import find_host_compiler
from runtime.guard import GuardConfig
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from tests.support.c99 import make_c_export
from training.evaluate import EvalConfig, run_test

pytestmark = [pytest.mark.twin,
              pytest.mark.skipif(find_host_compiler() is None, reason="needs a host C compiler (cc, gcc or clang)")]


@pytest.mark.slow
def test_lockstep_sil_with_the_c_backend_equals_the_onnx_run_tick_for_tick(varied_model: Path, used, tmp_path):
    from runtime.policy import OnnxPolicy

    folder = make_c_export(varied_model, tmp_path / "varied_c99").folder
    n, steps, seed = 4, 30, 7
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    config = SilConfig(task="dispersion", n_robots=n, link="mavlink", steps=steps, seed=seed, lockstep=True,
                       model=folder, port_base=base)
    report = run_sil(config, json_path=tmp_path / "sil.json")
    ref = run_test(OnnxPolicy(varied_model), EvalConfig(guard=GuardConfig(), task="dispersion", seed=seed, max_steps=steps),
                   n, 0, record=True)
    s = report.summary
    assert report.ok, report.crashed
    assert s["steps"] == len(ref.actions) > 0
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))
    assert s["final_discrepancy_per_robot"] == ref.final_discrepancy_per_robot
    assert s["collisions"] == ref.collisions
    assert len({a for tick in ref.actions for a in tick}) >= 2, "the test policy should vary its actions"
    assert all(r.ticks == s["steps"] and r.lockstep_timeouts == 0 for r in report.robots)

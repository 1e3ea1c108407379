"""A PPO policy (``swarm-train --algo ppo``) goes through the same door as a DDQN one.

Trained here for a few seconds, it is exported to ONNX (parity-checked against torch) and to C99
(``swarm-export --target c99``: network parity and feature equality checked by the export), and
``swarm-sil --lockstep --model DIR`` (one ``swarm-runtime`` process per robot running the compiled
C) equals the in-process evaluation of its ONNX model tick for tick, as
``test_equivalence_c99.py`` proves for a DDQN network.
"""

from __future__ import annotations


import numpy as np
import pytest

from export.c99.toolchain import find_host_compiler
from runtime.guard import GuardConfig
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from tests.support.c99 import make_c_export
from tests.support.ppo import train_tiny_ppo
from training.evaluate import EvalConfig, run_test

pytestmark = [pytest.mark.twin,
              pytest.mark.skipif(find_host_compiler() is None, reason="needs a host C compiler (cc, gcc or clang)")]


@pytest.mark.slow
def test_a_ppo_policy_exports_to_onnx_and_c99_and_lockstep_sil_equals_the_in_process_run(used, tmp_path):
    from export.onnx_export import check_parity, export_onnx
    from runtime.policy import OnnxPolicy
    from runtime.policy_c import CPolicy
    from training.model_io import load_model

    model = load_model(train_tiny_ppo(tmp_path / "run", seed=4, updates=3))
    onnx_path = export_onnx(model, tmp_path / "ppo.onnx")
    parity = check_parity(model, onnx_path, rollout=1000, random=500)
    assert parity.ok, parity.text()
    exported = make_c_export(model.path, tmp_path / "ppo_c99")
    assert exported.ok and exported.manifest["algo"] == "ppo" and exported.manifest["outputs"] == "logits"
    assert CPolicy(exported.folder).algo == "ppo"

    n, steps, seed = 4, 30, 7
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    config = SilConfig(task="dispersion", n_robots=n, link="mavlink", steps=steps, seed=seed, lockstep=True,
                       model=exported.folder, port_base=base)
    report = run_sil(config, json_path=tmp_path / "sil.json")
    ref = run_test(OnnxPolicy(onnx_path), EvalConfig(guard=GuardConfig(), task="dispersion", seed=seed, max_steps=steps),
                   n, 0, record=True)
    s = report.summary
    assert report.ok, report.crashed
    assert s["steps"] == len(ref.actions) > 0
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))
    assert s["final_discrepancy_per_robot"] == ref.final_discrepancy_per_robot
    assert len({a for tick in ref.actions for a in tick}) >= 2, "the PPO policy should vary its actions"
    assert all(r.ticks == s["steps"] and r.lockstep_timeouts == 0 for r in report.robots)

"""The safety guard and the rule policies in SIL: real swarm-runtime processes, real sockets.

* the guard is the same code in the runtime and in the in-process evaluation: a guarded
  lockstep SIL run in which the guard fires equals the guarded in-process run tick for tick;
* a rule policy (``--model rule:dispersion``) runs in every robot's process with no torch
  installed and completes the task.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from tests.support.logs import read_jsonl

from runtime.guard import GuardConfig
from runtime.policy import OnnxPolicy
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from training.evaluate import EvalConfig, run_test

pytestmark = [pytest.mark.twin, pytest.mark.slow]


def _ports(used, n: int) -> int:
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    return base


def test_guarded_lockstep_sil_equals_the_guarded_in_process_run_while_the_guard_fires(forward_model, used, tmp_path):
    # a 25 cm radio: robots that drive apart stop hearing each other, and the guard stops them
    profile = tmp_path / "short_radio.toml"
    profile.write_text("message_range_m = 0.25\n")
    n, steps, logs = 4, 30, tmp_path / "logs"
    report = run_sil(SilConfig(task="dispersion", n_robots=n, steps=steps, seed=3, lockstep=True, model=forward_model,
                               port_base=_ports(used, n), faults=str(profile), stop_when_settled=True,
                               work_dir=logs, keep_logs=True, guard=True))
    ref = run_test(OnnxPolicy(forward_model), EvalConfig(task="dispersion", seed=3, faults=str(profile), max_steps=steps,
                                                        guard=GuardConfig()), n, 0, record=True)
    assert report.ok, report.crashed
    assert ref.guard_stops > 0, "the guard never fired: this run proves nothing"
    s = report.summary
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))
    # the runtimes counted exactly the overrides the in-process guard made, and the report shows them
    counted = 0
    for k in range(1, n + 1):
        stats = [line for line in read_jsonl(logs / f"robot{k}.jsonl") if line.get("event") == "tick"][-1]["stats"]
        counted += stats["guard_isolated"] + stats["guard_obstacle"]
    assert counted == ref.guard_stops == sum(r.guard_stops for r in report.robots)


def test_a_rule_policy_runs_in_every_runtime_process_without_torch(used, tmp_path, monkeypatch):
    blocker = tmp_path / "no_torch"
    blocker.mkdir()
    (blocker / "torch.py").write_text("raise ImportError('torch is not installed on this robot')\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(blocker), os.environ.get("PYTHONPATH", "")]))
    n, logs = 4, tmp_path / "logs"
    report = run_sil(SilConfig(task="dispersion", n_robots=n, steps=150, seed=5, lockstep=True, model="rule:dispersion",
                               port_base=_ports(used, n), work_dir=logs, keep_logs=True))
    assert report.ok, report.crashed
    s = report.summary
    assert s["final_discrepancy_per_robot"] < 1.0 < s["initial_discrepancy_per_robot"]
    assert all(r.ticks > 10 for r in report.robots)
    out = (logs / "robot1.out").read_text()
    assert "Traceback" not in out and "ImportError" not in out


def test_lockstep_sil_with_the_rule_fallback_equals_the_in_process_run_while_the_rule_drives(forward_model, used, tmp_path):
    # the same short radio: robots that drive apart stop hearing each other, and the rule drives them back
    profile = tmp_path / "short_radio.toml"
    profile.write_text("message_range_m = 0.25\n")
    n, steps, logs = 4, 30, tmp_path / "logs"
    report = run_sil(SilConfig(task="dispersion", n_robots=n, steps=steps, seed=3, lockstep=True, model=forward_model,
                               port_base=_ports(used, n), faults=str(profile), stop_when_settled=True,
                               work_dir=logs, keep_logs=True, guard="fallback"))
    ref = run_test(OnnxPolicy(forward_model), EvalConfig(task="dispersion", seed=3, faults=str(profile), max_steps=steps,
                                                        guard=GuardConfig(fallback=True)), n, 0, record=True)
    assert report.ok, report.crashed
    assert sum(ref.fallback_ticks) > 0, "the rule never drove: this run proves nothing"
    s = report.summary
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))
    per_robot = [[line for line in read_jsonl(logs / f"robot{k}.jsonl") if line.get("event") == "tick"][-1]["stats"]
                 ["guard_fallback"] for k in range(1, n + 1)]
    assert per_robot == ref.fallback_ticks == [r.fallback_ticks for r in report.robots]

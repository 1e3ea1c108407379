"""Each task completes in SIL with its shipped policy, within 10% of the in-process result.

Lockstep, the evaluation protocol's episode (settled or the step limit), seed 0: the SIL
run is test 0 of ``swarm-eval --seed 0``.  A task whose policy is not shipped yet
(``runtime/models/<task>.onnx``) is skipped, saying so.
"""

from __future__ import annotations

import math

import pytest

from runtime.policy import OnnxPolicy, shipped_tasks
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from runtime.guard import GuardConfig
from training.evaluate import EvalConfig, run_test

pytestmark = [pytest.mark.twin, pytest.mark.slow]

#: a size the thesis evaluated for each task (Tables 6.6-6.9), and a step limit above its steps to end
SIZES = {"dispersion": (7, 300), "square_lattice": (4, 300), "aggregation": (5, 300), "chain": (4, 400)}
#: "within 10%": relative, with a floor so near-perfect results (D_T/n ~ 0.02) are not judged on noise
REL, ABS_FLOOR = 0.10, 0.1


@pytest.mark.parametrize("task", sorted(SIZES))
def test_shipped_policy_completes_the_task_in_sil_close_to_its_in_process_result(task, used, tmp_path):
    if task not in shipped_tasks():
        pytest.skip(f"no shipped policy for {task}: runtime/models/{task}.onnx is missing")
    from runtime.policy import shipped_model_path

    n, steps = SIZES[task]
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    report = run_sil(SilConfig(task=task, n_robots=n, steps=steps, seed=0, lockstep=True, port_base=base),
                     figure_path=tmp_path / f"{task}.png")
    ref = run_test(OnnxPolicy(shipped_model_path(task)), EvalConfig(guard=GuardConfig(), task=task, seed=0, max_steps=steps), n, 0)
    s = report.summary
    assert report.ok, report.crashed
    assert s["end_reason"] in ("settled", "step_limit")
    assert math.isfinite(s["final_discrepancy_per_robot"])
    assert abs(s["final_discrepancy_per_robot"] - ref.final_discrepancy_per_robot) <= max(REL * ref.final_discrepancy_per_robot, ABS_FLOOR)
    assert s["final_discrepancy_per_robot"] < s["initial_discrepancy_per_robot"], "the policy improved on the random start"
    assert (tmp_path / f"{task}.png").stat().st_size > 10_000

"""--guard fallback: the task's rule drives while the guard's condition holds, the policy again once it clears."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action
from runtime.errors import ConfigError
from runtime.guard import (
    REASON_ISOLATED,
    REASON_NONE,
    REASON_OBSTACLE,
    GuardConfig,
    SafetyGuard,
    parse_guard,
)
from runtime.loop import RobotRuntime, RuntimeConfig
from runtime.rules import load_rule
from tests.runtime.test_guard import NOTHING, ROBOT, Always, _drive, _step
from tests.support.fakes import FakeClock
from tests.support.links import memory_link

FALLBACK = GuardConfig(fallback=True)


def _window(step: np.ndarray) -> np.ndarray:
    return np.repeat(step[:, None, :], CONTRACT_V1.history_k, axis=1)


def test_while_isolated_the_rule_acts_on_the_same_window_and_the_policy_gets_it_back_when_a_neighbour_is_near():
    rule = load_rule("rule:dispersion")
    guard = SafetyGuard(1, FALLBACK, task="dispersion")
    k = FALLBACK.isolation_ticks
    far = _step(neighbour_at=(1.5, 0.9))  # heard 1.75 m away, beyond the 1.5 m isolation distance
    got = [guard.filter(far, np.array([Action.BACKWARD]), _window(far)) for _ in range(k + 3)]
    actions = [int(a[0]) for a, _ in got]
    reasons = [int(r[0]) for _, r in got]
    # the policy until the k-th tick alone, then exactly the rule (which turns toward the neighbour)
    assert actions[: k - 1] == [Action.BACKWARD] * (k - 1) and reasons[: k - 1] == [REASON_NONE] * (k - 1)
    assert actions[k - 1:] == [int(rule.act_batch(_window(far))[0])] * 4 and reasons[k - 1:] == [REASON_ISOLATED] * 4
    assert actions[-1] == Action.ROTATE_CCW  # the neighbour lies 31 degrees left: turn to it, then drive
    # a policy that holds still while isolated is lost too: the rule acts (the stop guard would leave it)
    assert int(guard.filter(far, np.array([Action.STOP]), _window(far))[0][0]) == Action.ROTATE_CCW
    assert guard.fallback_ticks.tolist() == [5] and guard.counts == {"isolated": 5, "obstacle": 0}
    # a neighbour within 1.5 m: the condition clears on that tick, the policy drives again
    near = _step(neighbour_at=(1.2, 0.0))
    actions, reasons = guard.filter(near, np.array([Action.BACKWARD]), _window(near))
    assert actions.tolist() == [Action.BACKWARD] and reasons.tolist() == [REASON_NONE]
    assert guard.fallback_ticks.tolist() == [5]
    # nobody heard at all: the rule stops, as the stop guard would
    for _ in range(k):
        actions, reasons = guard.filter(_step(), np.array([Action.FORWARD]))
    assert actions.tolist() == [Action.STOP] and reasons.tolist() == [REASON_ISOLATED]


@pytest.mark.parametrize("task", ["dispersion", "chain", "aggregation", "square_lattice"])
def test_toward_an_obstacle_the_rule_acts_and_the_policy_drives_again_once_the_sensor_clears(task):
    rule = load_rule(f"rule:{task}")
    guard = SafetyGuard(1, FALLBACK, task=task)
    close_front = (0.01, *NOTHING[1:])
    blocked = _step(close_front, neighbour_at=(0.3, 0.3))
    actions, reasons = guard.filter(blocked, np.array([Action.FORWARD]), _window(blocked))
    assert reasons.tolist() == [REASON_OBSTACLE]
    assert actions.tolist() == rule.act_batch(_window(blocked)).tolist()
    assert actions[0] != Action.FORWARD  # the rule never translates into a close reading
    # the same policy action with the sensor clear: the policy's own
    clear = _step(neighbour_at=(0.3, 0.3))
    actions, reasons = guard.filter(clear, np.array([Action.FORWARD]), _window(clear))
    assert actions.tolist() == [Action.FORWARD] and reasons.tolist() == [REASON_NONE]
    assert guard.fallback_ticks.tolist() == [1] and guard.counts == {"isolated": 0, "obstacle": 1}


def test_the_fallback_reads_only_what_the_rule_reads_and_rows_are_independent():
    guard = SafetyGuard(2, GuardConfig(isolation_ticks=1, fallback=True), task="dispersion")
    steps = np.vstack([_step(neighbour_at=(1.8, 0.0)), _step(neighbour_at=(0.3, 0.0))])
    actions, reasons = guard.filter(steps, np.array([Action.BACKWARD, Action.BACKWARD]))  # no windows: the newest block
    assert actions.tolist() == [Action.FORWARD, Action.BACKWARD]  # row 0: the rule drives toward its neighbour
    assert reasons.tolist() == [REASON_ISOLATED, REASON_NONE] and guard.fallback_ticks.tolist() == [1, 0]


def test_the_fallback_needs_a_task_with_a_rule():
    assert parse_guard("fallback") == FALLBACK
    with pytest.raises(ConfigError, match="needs the policy's task"):
        SafetyGuard(1, FALLBACK)
    with pytest.raises(ConfigError, match="unknown rule 'rule:ring'"):
        SafetyGuard(1, FALLBACK, task="ring")


def _fallback_runtime(action: int) -> tuple[RobotRuntime, object]:
    link, recorder = memory_link(ROBOT)
    policy = Always(action)
    policy.task = "dispersion"  # what an ONNX policy reads from its metadata
    config = RuntimeConfig(ROBOT, lockstep=True, lockstep_timeout_s=0.01, guard=FALLBACK)
    return RobotRuntime(config, policy, link, clock=FakeClock()), recorder


def test_the_runtime_with_the_fallback_sends_the_rules_commands_and_counts_them():
    k = FALLBACK.isolation_ticks
    rt, recorder = _fallback_runtime(Action.FORWARD)
    cmds = _drive(rt, recorder, 8, neighbour=(-1.8, 0.0))  # heard 1.8 m behind: the rule backs toward it
    assert [c.action for c in cmds[: k - 1]] == [Action.FORWARD] * (k - 1)
    assert [c.action for c in cmds[k - 1:]] == [Action.BACKWARD] * (8 - k + 1)
    assert rt.stats.guard_fallback == 8 - (k - 1) and rt.stats.guard_isolated == 0
    rt, recorder = _fallback_runtime(Action.STOP)
    cmds = _drive(rt, recorder, 6, neighbour=(0.3, 1.8))  # 1.8 m away on the left: the rule turns toward it
    assert [c.action for c in cmds] == [Action.STOP] * (k - 1) + [Action.ROTATE_CCW] * (6 - k + 1)
    assert rt.stats.as_dict()["guard_fallback"] == 6 - (k - 1)
    # a neighbour within 1.5 m: the policy's stop again
    cmds = _drive(rt, recorder, 1, neighbour=(0.0, 1.0))
    assert cmds[-1].action == Action.STOP and rt.stats.guard_fallback == 6 - (k - 1)


def test_swarm_runtime_refuses_an_unknown_guard_in_one_line(capsys):
    from runtime.cli import main

    assert main(["--robot-id", "1", "--task", "dispersion", "--guard", "sometimes"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--guard must be one of on, off, fallback; got 'sometimes'" in err


def test_swarm_sil_refuses_an_unknown_guard_in_one_line(capsys):
    from sim_bridge.sil.cli import sil_main

    assert sil_main(["--task", "dispersion", "--robots", "3", "--guard", "sometimes"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'on', 'off', 'fallback'" in err


def test_a_swarm_eval_cell_with_the_fallback_counts_its_ticks_beside_the_policy_alone(tmp_path, capsys):
    from training.cli import eval_main

    out = tmp_path / "eval.json"
    assert eval_main(["--model", "runtime/models/chain.onnx", "--seed", "4", "--robots", "3", "--tests", "1",
                      "--max-steps", "80", "--guard", "off,on,fallback", "--baseline", "none", "--json", str(out),
                      "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "fb/rob" in table and "fallback" in table
    data = json.loads(out.read_text())
    cells = {c["guard"]: c for c in data["cells"]}
    assert set(cells) == {False, True, "fallback"}
    assert "fallback_ticks" not in cells[False] and "fallback_ticks" not in cells[True]  # the old schema, unchanged
    tests = {t["guarded"]: t for t in data["tests"]}
    assert len(tests["fallback"]["fallback_ticks"]) == 3 and "fallback_ticks" not in tests[False]
    assert cells["fallback"]["fallback_ticks"] == sum(tests["fallback"]["fallback_ticks"])
    assert "fallback_ticks" in data["definitions"]


def test_in_evaluation_a_policy_that_drives_off_is_brought_back_by_the_fallback():
    from training.evaluate import EvalConfig, run_test

    class Backward:
        def act_batch(self, windows):
            return np.full(windows.shape[0], Action.BACKWARD, dtype=np.int64)

    config = EvalConfig(task="dispersion", seed=2, max_steps=400)
    alone = run_test(Backward(), config, 4, 0)
    stopped = run_test(Backward(), EvalConfig(task="dispersion", seed=2, max_steps=400, guard=GuardConfig()), 4, 0)
    helped = run_test(Backward(), EvalConfig(task="dispersion", seed=2, max_steps=400, guard=FALLBACK), 4, 0)
    assert alone.runaway_robots > 0 and alone.fallback_ticks == [] and helped.guarded == "fallback"
    assert helped.runaway_robots == 0 and sum(helped.fallback_ticks) > 0
    assert helped.final_discrepancy_per_robot < stopped.final_discrepancy_per_robot

"""The safety guard: the same code stops a robot in the twin's evaluation and in swarm-runtime."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action, build_step_features, readings_from_distances
from runtime.errors import ConfigError, UnknownNameError
from runtime.guard import REASON_ISOLATED, REASON_NONE, REASON_OBSTACLE, GuardConfig, SafetyGuard, parse_guard
from runtime.loop import RobotRuntime, RuntimeConfig
from runtime.messages import NeighbourState, SensorFrame, WheelCommand
from tests.support.fakes import FakeClock
from tests.support.links import LinkRecorder, memory_link

ROBOT = 2
TAU = CONTRACT_V1.tau_s
NOTHING = (np.inf,) * 8


class Always:
    """A policy that always answers one action (what the shipped policies did when isolated)."""

    def __init__(self, action: int) -> None:
        self.action = action

    def act(self, window: np.ndarray) -> int:
        assert window.shape == CONTRACT_V1.window_shape
        return self.action


def _step(readings_m=NOTHING, neighbour_at=None) -> np.ndarray:
    """One robot's step block at the origin heading +x, with one neighbour at (x, y) or none."""
    own = readings_from_distances(np.array([readings_m]))
    if neighbour_at is None:
        poses, reads, ages = np.zeros((1, 0, 3)), np.zeros((1, 0, 8)), np.zeros((1, 0))
    else:
        poses = np.array([[[neighbour_at[0], neighbour_at[1], 0.0]]])
        reads, ages = np.zeros((1, 1, 8)), np.zeros((1, 1))
    return build_step_features(own, np.zeros((1, 3)), poses, reads, ages, np.array([Action.STOP]))


def _runtime(policy, guard=GuardConfig()) -> tuple[RobotRuntime, LinkRecorder]:
    link, recorder = memory_link(ROBOT)
    config = RuntimeConfig(ROBOT, lockstep=True, lockstep_timeout_s=0.01, guard=guard)
    return RobotRuntime(config, policy, link, clock=FakeClock()), recorder


def _drive(rt: RobotRuntime, link: LinkRecorder, ticks: int, readings_m=NOTHING, neighbour=None) -> list[WheelCommand]:
    """Feed ``ticks`` SensorFrames (and a neighbour state each tick) and return the commands sent."""
    for seq in range(ticks):
        now = seq * TAU
        if neighbour is not None:
            rt.handle(NeighbourState(ROBOT + 1, seq, now, (*neighbour, 0.0), NOTHING), now)
        rt.handle(SensorFrame(ROBOT, seq, now, readings_m, (0.0, 0.0, 0.0)), now)
        rt.poll(now + 0.02)  # past the lockstep timeout: act
    return [r for r in link.sent if isinstance(r, WheelCommand)]


def test_the_all_absent_window_makes_the_guarded_runtime_stop_and_counts_it():
    rt, link = _runtime(Always(Action.FORWARD))
    cmds = _drive(rt, link, 8)
    k = GuardConfig().isolation_ticks
    assert [c.action for c in cmds[: k - 1]] == [Action.FORWARD] * (k - 1)
    assert all(c.action == Action.STOP and c.linear_mps == 0.0 and c.angular_radps == 0.0 for c in cmds[k - 1:])
    assert rt.stats.guard_isolated == len(cmds) - (k - 1)
    # the window's previous action is the one sent (stop), as in the training environment
    assert rt.previous_action == Action.STOP


def test_without_the_guard_the_same_robot_drives_on_forever():
    rt, link = _runtime(Always(Action.BACKWARD), guard=None)
    cmds = _drive(rt, link, 8)
    assert [c.action for c in cmds] == [Action.BACKWARD] * 8
    assert rt.stats.guard_isolated == rt.stats.guard_obstacle == 0


def test_a_stuck_front_sensor_makes_the_guarded_runtime_stop():
    # ps0 stuck at a phantom 1 cm: a neighbour is heard (not isolated), the policy drives forward
    stuck_close = (0.01, *NOTHING[1:])
    rt, link = _runtime(Always(Action.FORWARD))
    cmds = _drive(rt, link, 5, readings_m=stuck_close, neighbour=(-0.3, 0.0))
    assert all(c.action == Action.STOP for c in cmds)
    assert rt.stats.guard_obstacle == 5 and rt.stats.guard_isolated == 0
    # ps0 stuck at a phantom 20 cm, nobody heard: backing away from it is stopped by the isolation rule
    stuck_far = (0.20, *NOTHING[1:])
    rt, link = _runtime(Always(Action.BACKWARD))
    cmds = _drive(rt, link, 6, readings_m=stuck_far)
    assert cmds[-1].action == Action.STOP and rt.stats.guard_isolated >= 1


def test_a_robot_that_hears_a_neighbour_within_the_isolation_distance_is_left_alone():
    guard = SafetyGuard(1)
    assert GuardConfig().isolation_distance_m == 1.5
    for _ in range(10):
        actions, reasons = guard.filter(_step(neighbour_at=(1.45, 0.0)), np.array([Action.FORWARD]))
        assert actions[0] == Action.FORWARD and reasons[0] == REASON_NONE
    # heard, but farther than 1.5 m: isolated after K ticks (it stops well inside the 2 m beyond
    # which the contract cannot tell distances); beyond 2 m the block is the absent encoding
    for far in (1.6, 2.5):
        guard.reset()
        reasons = [guard.filter(_step(neighbour_at=(far, 0.0)), np.array([Action.FORWARD]))[1][0] for _ in range(4)]
        assert reasons == [REASON_NONE, REASON_NONE, REASON_ISOLATED, REASON_ISOLATED]


@pytest.mark.parametrize(
    ("sensor", "action", "stopped"),
    [(0, Action.FORWARD, True), (7, Action.FORWARD, True), (1, Action.FORWARD, True), (0, Action.BACKWARD, False),
     (3, Action.BACKWARD, True), (4, Action.FORWARD, False), (2, Action.FORWARD, False), (0, Action.ROTATE_CW, False)],
)
def test_the_obstacle_rule_blocks_only_translations_toward_a_close_reading(sensor, action, stopped):
    readings = list(NOTHING)
    readings[sensor] = 0.01
    guard = SafetyGuard(1)
    actions, reasons = guard.filter(_step(readings, neighbour_at=(0.3, 0.3)), np.array([action]))
    assert (actions[0] == Action.STOP) == stopped
    assert reasons[0] == (REASON_OBSTACLE if stopped else REASON_NONE)


def test_a_reading_at_the_guard_distance_or_beyond_is_no_obstacle():
    readings = (0.02, *NOTHING[1:])
    actions, _ = SafetyGuard(1).filter(_step(readings, neighbour_at=(0.3, 0.0)), np.array([Action.FORWARD]))
    assert actions[0] == Action.FORWARD


def test_reset_forgets_isolation_and_rows_are_independent():
    guard = SafetyGuard(2, GuardConfig(isolation_ticks=1))
    steps = np.vstack([_step(), _step(neighbour_at=(0.3, 0.0))])
    actions, reasons = guard.filter(steps, np.array([Action.FORWARD, Action.FORWARD]))
    assert actions.tolist() == [Action.STOP, Action.FORWARD]
    assert reasons.tolist() == [REASON_ISOLATED, REASON_NONE]
    assert guard.counts == {"isolated": 1, "obstacle": 0}


def test_bad_guard_settings_are_refused_with_what_is_valid():
    with pytest.raises(UnknownNameError, match="on, off, fallback"):
        parse_guard("maybe")
    assert parse_guard("off") is None and parse_guard("on") == GuardConfig()
    with pytest.raises(ConfigError, match="isolation_ticks"):
        GuardConfig(isolation_ticks=0)
    with pytest.raises(ConfigError, match="obstacle_distance_m"):
        GuardConfig(obstacle_distance_m=-1.0)
    with pytest.raises(ConfigError, match="exceeds the contract's distance_scale_m"):
        SafetyGuard(1, GuardConfig(isolation_distance_m=3.0))

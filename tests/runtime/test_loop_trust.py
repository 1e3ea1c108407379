"""What a runtime takes on trust from its peers, and what it does not.

* neighbour stamps are judged by the runtime's own clock: a state stamped more than a tick
  ahead is refused and counted, states held too long are forgotten and counted, in real
  time and in lockstep (``runtime.neighbours``);
* a runtime Heartbeat carrying this robot's id and another instance stops the robot and
  ends the loop (``runtime.identity``);
* a tick log on a full disk costs one warning, never the loop or its stop.

The runtime is stepped by hand on a ``memory:`` link with a hand-moved clock.
"""

from __future__ import annotations

import errno
import io
import json
import logging

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1
from runtime.loop import RobotRuntime, RuntimeConfig
from runtime.messages import Heartbeat, NeighbourState, Role, WheelCommand
from runtime.neighbours import FORGET_AFTER_S
from tests.support.fakes import FakeClock
from tests.support.links import memory_link
from tests.support.records import neighbour_state_near, random_sensor_frame

ROBOT = 3
TAU = CONTRACT_V1.tau_s
FAR_FUTURE_S = 4_294_967.0  # the largest time a 32-bit millisecond field carries


def runtime(policy, *, lockstep: bool = False, log=None, **config):
    clock = FakeClock()
    link, recorder = memory_link(ROBOT)
    rt = RobotRuntime(RuntimeConfig(ROBOT, lockstep=lockstep, **config), policy, link,
                      tick_log=log if log is not None else io.StringIO(), clock=clock)
    return rt, recorder, clock


def act_realtime(rt: RobotRuntime, clock: FakeClock) -> None:
    """Move the clock to the next tick and fire it."""
    clock.now_s = max(clock(), rt.next_deadline_s())
    rt.poll(clock())


def tick_lines(log: io.StringIO) -> list[dict]:
    return [e for e in map(json.loads, log.getvalue().splitlines()) if e["event"] == "tick"]


# ---- neighbour stamps ------------------------------------------------------------------------
def test_realtime_a_far_future_state_is_refused_and_the_neighbour_stays_in_use(onnx_policy):
    log = io.StringIO()
    rt, link, clock = runtime(onnx_policy, log=log)
    rng = np.random.default_rng(4)
    for t in range(3):
        frame = random_sensor_frame(t, rng)
        rt.handle(frame, clock())
        rt.handle(neighbour_state_near(5, t, frame.time_s, frame, rng), clock())
        rt.handle(NeighbourState(5, t + 1, FAR_FUTURE_S, (9.0, 9.0, 0.0), (0.1,) * 8), clock())
        while not any(isinstance(r, WheelCommand) for r in link.sent):
            act_realtime(rt, clock)
        link.sent.clear()
        clock.advance(TAU)
    assert rt.stats.neighbour_states == 3 and rt.stats.neighbour_states_future == 3
    assert [tick["neighbours_used"] for tick in tick_lines(log)] == [[5], [5], [5]]


def test_realtime_a_far_future_state_heard_before_the_first_frame_is_forgotten_before_acting(onnx_policy):
    log = io.StringIO()
    rt, link, clock = runtime(onnx_policy, log=log)
    rt.handle(NeighbourState(5, 1, FAR_FUTURE_S, (9.0, 9.0, 0.0), (0.1,) * 8), clock())  # no clock yet: held
    rt.handle(random_sensor_frame(0, np.random.default_rng(5)), clock())
    while not tick_lines(log):
        act_realtime(rt, clock)
    (tick,) = tick_lines(log)
    assert tick["neighbours"] == [] and rt.stats.neighbour_states_future == 1


def test_lockstep_refuses_states_more_than_a_tick_ahead_of_my_frame_and_forgets_old_ones(onnx_policy):
    rt, link, clock = runtime(onnx_policy, lockstep=True)
    rng = np.random.default_rng(6)
    frame = random_sensor_frame(1, rng, time_s=0.2)
    rt.handle(frame, clock())
    rt.handle(neighbour_state_near(5, 2, 0.4, frame, rng), clock())  # tick t+1 before my frame t+1: fine
    rt.handle(neighbour_state_near(6, 3, 0.6, frame, rng), clock())  # two ticks ahead: refused
    rt.handle(Heartbeat(ROBOT, 1, Role.BRIDGE), clock())
    assert rt.stats.neighbour_states == 1 and rt.stats.neighbour_states_future == 1
    late = random_sensor_frame(60, rng, time_s=0.4 + FORGET_AFTER_S + TAU)  # robot 5 silent for over 10 s
    rt.handle(late, clock())
    rt.handle(Heartbeat(ROBOT, 60, Role.BRIDGE), clock())
    assert rt.stats.neighbour_states_expired == 1 and rt.stats.ticks == 2


# ---- identity ----------------------------------------------------------------------------------
def test_heartbeats_carry_the_instance_and_a_fresh_runtime_draws_a_fresh_one(onnx_policy):
    rt, link, clock = runtime(onnx_policy, instance=0x1234ABCD)
    rt.poll(clock())
    (hb,) = [r for r in link.sent if isinstance(r, Heartbeat)]
    assert hb.instance == 0x1234ABCD and hb.role is Role.RUNTIME
    drawn = {runtime(onnx_policy)[0].instance for _ in range(4)}
    assert len(drawn) == 4 and 0 not in drawn


def test_another_instance_of_my_robot_id_stops_the_robot_and_ends_the_loop(onnx_policy, caplog):
    rt, link, clock = runtime(onnx_policy, instance=7)
    rt.handle(random_sensor_frame(5, np.random.default_rng(7)), clock())
    for harmless in (Heartbeat(ROBOT, 1, Role.RUNTIME, instance=7),  # my own, heard back
                     Heartbeat(ROBOT, 1, Role.RUNTIME),  # a runtime without a nonce (older version)
                     Heartbeat(4, 1, Role.RUNTIME, instance=99),  # another robot
                     Heartbeat(ROBOT, 1, Role.FIRMWARE, instance=99)):  # my firmware
        rt.handle(harmless, clock())
    assert not rt.stopping and rt.duplicate_of is None
    with caplog.at_level(logging.ERROR):
        rt.handle(Heartbeat(ROBOT, 1, Role.RUNTIME, instance=99), clock())
        rt.handle(Heartbeat(ROBOT, 2, Role.RUNTIME, instance=99), clock())
    assert rt.stopping and rt.duplicate_of == 99
    stops = [r for r in link.sent if isinstance(r, WheelCommand)]
    assert [(s.seq, s.action, s.is_stop) for s in stops] == [(5, -1, True)]  # one stop, at once
    assert sum("also used by another runtime" in r.message for r in caplog.records) == 1


# ---- tick log on a full disk -----------------------------------------------------------------
class FullDisk(io.StringIO):
    """A text stream whose writes fail as on a full disk."""

    def write(self, text: str) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_costs_one_warning_and_neither_the_loop_nor_its_stop(onnx_policy, caplog):
    rt, link, clock = runtime(onnx_policy, log=FullDisk())
    rng = np.random.default_rng(8)
    with caplog.at_level(logging.WARNING):
        for t in range(3):
            rt.handle(random_sensor_frame(t, rng), clock())
            act_realtime(rt, clock)
            clock.advance(TAU)
        rt.close()
    assert rt.stats.ticks >= 2
    assert [r for r in link.sent if isinstance(r, WheelCommand)][-1].action == -1  # the exit stop went out
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "No space left" in warnings[0].getMessage()


@pytest.mark.parametrize("instance", [0, -1, 1 << 32, True])
def test_config_refuses_an_instance_outside_1_to_2_32(instance):
    from runtime.errors import ConfigError

    with pytest.raises(ConfigError, match="instance"):
        RuntimeConfig(ROBOT, instance=instance)

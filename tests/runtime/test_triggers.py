"""When a runtime acts: the real-time trigger (timer, phase lock, hold, failsafe) and the lockstep one (marker, timeout).

The triggers are driven by hand with a recording stand-in for the runtime, so each rule of
docs/protocol.md sections 6 and 7 shows on its own; the last tests run a whole
:class:`runtime.loop.RobotRuntime` for the order of what goes out on the link.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action
from runtime.loop import RobotRuntime, RuntimeConfig, RuntimeStats
from runtime.messages import Heartbeat, NeighbourState, Role, SensorFrame, WheelCommand
from runtime.neighbours import NeighbourTable
from runtime.triggers import FrameArrival, LockstepTrigger, RealtimeTrigger, TickActions
from tests.support import FakeClock, memory_link

ROBOT = 4
TAU = CONTRACT_V1.tau_s
FAILSAFE_S = 2 * TAU
LOG = logging.getLogger("test-triggers")


class Recorder:
    """Stands in for the runtime: records what the trigger asked for, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def actions(self) -> TickActions:
        return TickActions(
            act=lambda arrival, now, *, trigger, trigger_rx_s: self.calls.append(("act", arrival.frame.seq, now, trigger, trigger_rx_s)),
            repeat_last_command=lambda now, late_s: self.calls.append(("hold", now, late_s)),
            send_stop=lambda reason, now: self.calls.append(("stop", reason, now)),
            broadcast_state=lambda frame: self.calls.append(("broadcast", frame.seq)),
            restart_window=lambda: self.calls.append(("restart",)),
        )

    def kinds(self) -> list[str]:
        return [c[0] for c in self.calls]


def arrival(seq: int, rx_s: float) -> FrameArrival:
    return FrameArrival(SensorFrame(ROBOT, seq, round(seq * TAU, 3), (0.1,) * 8, (0.0, 0.0, 0.0)), rx_s)


def realtime(start_s: float = 100.0, neighbours: NeighbourTable | None = None):
    rec, stats, clock = Recorder(), RuntimeStats(), FakeClock(start_s)
    table = neighbours if neighbours is not None else NeighbourTable(ROBOT, TAU, whole_tick_ages=False)
    trig = RealtimeTrigger(rec.actions(), table, stats, LOG, clock, tau_s=TAU, failsafe_after_s=FAILSAFE_S, start_s=start_s)
    return trig, rec, stats, clock


def run_until(trig, clock: FakeClock, end_s: float) -> None:
    """Poll at every deadline the trigger names up to ``end_s`` (as RobotRuntime.run does)."""
    while (deadline := trig.next_deadline_s()) <= end_s:
        clock.now_s = max(clock(), deadline)
        trig.poll(clock())
    clock.now_s = end_s


# ---- real time ---------------------------------------------------------------------------------
def test_realtime_acts_a_quarter_tau_after_the_first_frame_then_every_tau_on_the_newest_frame():
    trig, rec, stats, clock = realtime()
    trig.on_frame(arrival(0, clock.advance(0.05)))
    assert trig.next_deadline_s() == pytest.approx(100.05 + 0.25 * TAU)
    run_until(trig, clock, 100.05 + 0.25 * TAU)
    assert rec.calls == [("act", 0, pytest.approx(100.1), "timer", pytest.approx(100.1))]
    # two frames before the next tick: the older is skipped (counted), the newer acted on
    trig.on_frame(arrival(1, clock.advance(0.05)))
    trig.on_frame(arrival(2, clock.advance(0.05)))
    run_until(trig, clock, 100.1 + TAU)
    assert rec.calls[-1][:2] == ("act", 2) and stats.frames_skipped == 1
    assert rec.kinds().count("act") == 2


def test_realtime_tick_without_a_new_frame_holds_the_last_command():
    trig, rec, _, clock = realtime()
    trig.on_frame(arrival(0, clock()))
    run_until(trig, clock, clock() + 0.25 * TAU)
    run_until(trig, clock, clock() + TAU)  # no new frame, not yet 2 tau of silence
    assert rec.kinds() == ["act", "hold"]
    assert rec.calls[1][2] == pytest.approx(0.0)  # on time: lateness 0


def test_realtime_phase_lock_moves_the_tick_to_a_quarter_tau_after_a_late_frame():
    trig, rec, _, clock = realtime()
    trig.on_frame(arrival(0, clock()))
    run_until(trig, clock, clock() + 0.25 * TAU)  # first tick at +0.05
    first_tick = clock()
    # the next frame arrives just after the tick: it would wait almost tau for the next one
    rx = first_tick + 0.01
    trig.on_frame(arrival(1, rx))
    clock.now_s = rx
    run_until(trig, clock, first_tick + TAU)
    assert rec.calls[-1][:2] == ("act", 1)  # waited 0.19 s > tau/2 ...
    # ... so the next tick is a quarter tau after the following frame is due, not a whole tau later
    assert trig.next_deadline_s() == pytest.approx(rx + TAU + 0.25 * TAU)


def test_realtime_stall_counts_every_missed_tick():
    trig, rec, stats, clock = realtime()
    trig.on_frame(arrival(0, clock()))
    due = trig.next_deadline_s()
    clock.now_s = due + 2.5 * TAU  # the process was stopped for 2.5 ticks
    trig.on_frame(arrival(1, clock()))  # frames kept coming: no failsafe
    trig.poll(clock())
    assert stats.deadline_misses == 2 and rec.calls[-1][1] == 1
    assert rec.calls[-1][4] == pytest.approx(due + 2 * TAU)  # the slot the tick belongs to


def test_realtime_failsafe_stops_at_two_tau_then_every_tau_and_restarts_the_window_when_frames_return():
    trig, rec, stats, clock = realtime()
    trig.on_frame(arrival(0, clock()))
    last_rx = clock()
    run_until(trig, clock, last_rx + 1.0)
    stops = [c[2] for c in rec.calls if c[0] == "stop"]
    assert stops[0] == pytest.approx(last_rx + FAILSAFE_S)
    np.testing.assert_allclose(np.diff(stops), TAU)
    assert "hold" in rec.kinds() and trig.in_failsafe and stats.failsafe_entries == 1
    holds_before = rec.kinds().count("hold")
    assert all(k != "hold" for k in rec.kinds()[rec.kinds().index("stop"):])  # no holds while stopped
    # frames return: failsafe left, the window restarted, and the next act is a quarter tau later
    trig.on_frame(arrival(1, clock()))
    assert not trig.in_failsafe and rec.calls[-1] == ("restart",)
    assert trig.next_deadline_s() == pytest.approx(clock() + 0.25 * TAU)
    run_until(trig, clock, clock() + 0.25 * TAU)
    assert rec.calls[-1][:2] == ("act", 1) and rec.kinds().count("hold") == holds_before


def test_realtime_failsafe_covers_a_firmware_never_heard():
    trig, rec, _, clock = realtime()
    run_until(trig, clock, clock() + FAILSAFE_S)
    # (the tick at tau asks for a hold; with no command sent yet the runtime repeats nothing)
    assert [c for c in rec.calls if c[0] != "hold"] == [("stop", "failsafe", pytest.approx(100.0 + FAILSAFE_S))]


def test_realtime_forgets_neighbours_older_than_ten_seconds_by_its_clock_before_acting():
    table = NeighbourTable(ROBOT, TAU, whole_tick_ages=False)
    trig, rec, _, clock = realtime(neighbours=table)
    table.hear(NeighbourState(7, 1, 0.0, (0.0, 0.0, 0.0), (0.1,) * 8))  # 10.1 s before my frame time
    table.hear(NeighbourState(8, 1, 0.2, (0.0, 0.0, 0.0), (0.1,) * 8))  # exactly 10 s by my clock at the tick
    trig.on_frame(FrameArrival(SensorFrame(ROBOT, 50, 10.1 - 0.25 * TAU, (0.1,) * 8, (0.0, 0.0, 0.0)), clock()))
    run_until(trig, clock, clock() + 0.25 * TAU)
    assert rec.kinds() == ["act"] and [s.robot_id for s in table.held()] == [8]


def test_realtime_ignores_bridge_heartbeats_and_broadcasts_only_after_the_command():
    trig, rec, _, clock = realtime()
    trig.on_frame(arrival(0, clock()))
    trig.on_bridge_heartbeat(Heartbeat(ROBOT, 0, Role.BRIDGE), clock(), "firmware")
    assert rec.calls == []  # no state on arrival, no act on a "marker"
    trig.command_sent(arrival(0, clock()).frame)
    assert rec.calls == [("broadcast", 0)]


# ---- lockstep ----------------------------------------------------------------------------------
def lockstep(timeout_s: float = 1.0):
    rec, stats = Recorder(), RuntimeStats()
    return LockstepTrigger(rec.actions(), stats, LOG, robot_id=ROBOT, timeout_s=timeout_s), rec, stats


def test_lockstep_broadcasts_on_the_frame_and_acts_on_its_marker_only():
    trig, rec, stats = lockstep()
    trig.on_frame(arrival(5, 10.0))
    assert rec.calls == [("broadcast", 5)] and trig.next_deadline_s() == 11.0
    trig.on_bridge_heartbeat(Heartbeat(ROBOT, 4, Role.BRIDGE), 10.1, "firmware")  # another tick's
    trig.on_bridge_heartbeat(Heartbeat(ROBOT + 1, 5, Role.BRIDGE), 10.1, "firmware")  # another robot's
    trig.on_bridge_heartbeat(Heartbeat(ROBOT, 5, Role.BRIDGE), 10.1, "neighbour")  # on the wrong link
    assert rec.kinds() == ["broadcast"] and stats.markers_unmatched == 3
    trig.on_bridge_heartbeat(Heartbeat(ROBOT, 5, Role.BRIDGE), 10.2, "firmware")
    assert rec.calls[-1] == ("act", 5, 10.2, "marker", 10.2) and stats.markers == 1
    assert trig.next_deadline_s() == math.inf
    trig.on_bridge_heartbeat(Heartbeat(ROBOT, 5, Role.BRIDGE), 10.3, "firmware")  # a repeated marker: nothing pending
    trig.command_sent(arrival(5, 10.0).frame)  # the state already went out
    assert rec.kinds().count("act") == 1 and rec.kinds().count("broadcast") == 1 and stats.markers_unmatched == 4


def test_lockstep_acts_without_the_marker_after_the_timeout_and_never_stops_on_silence():
    trig, rec, stats = lockstep(timeout_s=0.7)
    trig.on_frame(arrival(3, 10.0))
    trig.poll(10.69)
    assert rec.kinds() == ["broadcast"]
    trig.poll(10.7)
    assert rec.calls[-1] == ("act", 3, 10.7, "timeout", 10.7) and stats.lockstep_timeouts == 1
    trig.poll(60.0)
    assert rec.kinds() == ["broadcast", "act"] and not trig.in_failsafe


def test_lockstep_new_frame_abandons_the_pending_tick_and_a_restart_drops_it():
    trig, rec, stats = lockstep()
    trig.on_frame(arrival(3, 10.0))
    trig.on_frame(arrival(4, 10.2))
    assert stats.lockstep_abandoned == 1
    trig.on_bridge_heartbeat(Heartbeat(ROBOT, 3, Role.BRIDGE), 10.3, "firmware")  # too late for tick 3
    assert rec.kinds() == ["broadcast", "broadcast"] and stats.markers_unmatched == 1
    trig.firmware_restarted()
    assert trig.next_deadline_s() == math.inf
    trig.poll(20.0)
    assert "act" not in rec.kinds()


# ---- a whole runtime: what goes out, in which order -------------------------------------------
class Always:
    def __init__(self, action: int) -> None:
        self.action = action

    def act(self, window: np.ndarray) -> int:
        return self.action


def _runtime(lockstep_mode: bool):
    link, recorder = memory_link(ROBOT)
    clock = FakeClock()
    config = RuntimeConfig(ROBOT, lockstep=lockstep_mode, guard=None)
    return RobotRuntime(config, Always(Action.FORWARD), link, clock=clock), recorder, clock


def _sent_kinds(recorder) -> list[type]:
    return [type(r) for r in recorder.sent if not isinstance(r, Heartbeat)]


def test_realtime_runtime_sends_the_wheel_command_before_the_neighbour_state():
    rt, recorder, clock = _runtime(lockstep_mode=False)
    for seq in range(3):
        before = len(_sent_kinds(recorder))
        rt.handle(SensorFrame(ROBOT, seq, seq * TAU, (0.1,) * 8, (0.0, 0.0, 0.0)), clock())
        assert len(_sent_kinds(recorder)) == before  # nothing goes out on arrival
        while len(_sent_kinds(recorder)) == before:  # deadline to deadline (heartbeats too) until the tick
            clock.now_s = max(clock(), rt.next_deadline_s())
            rt.poll(clock())
        clock.advance(TAU - 0.25 * TAU - 0.01)
    assert _sent_kinds(recorder) == [WheelCommand, NeighbourState] * 3
    commands = [r for r in recorder.sent if isinstance(r, WheelCommand)]
    states = [r for r in recorder.sent if isinstance(r, NeighbourState)]
    assert [c.seq for c in commands] == [s.seq for s in states] == [0, 1, 2]
    rt.close()


def test_lockstep_runtime_sends_the_neighbour_state_on_the_frame_and_the_command_on_the_marker():
    rt, recorder, clock = _runtime(lockstep_mode=True)
    for seq in range(3):
        rt.handle(SensorFrame(ROBOT, seq, seq * TAU, (0.1,) * 8, (0.0, 0.0, 0.0)), clock())
        assert _sent_kinds(recorder)[-1] is NeighbourState
        rt.handle(Heartbeat(ROBOT, seq, Role.BRIDGE), clock.advance(0.01))
        assert _sent_kinds(recorder)[-1] is WheelCommand
    assert _sent_kinds(recorder) == [NeighbourState, WheelCommand] * 3
    rt.close()

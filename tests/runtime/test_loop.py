"""The per-robot control loop: contract windows, lockstep handshake, failsafes, signing, logs.

Unit tests step :class:`runtime.loop.RobotRuntime` by hand (a ``memory:`` link whose
recorder sees what it sends, a hand-moved clock); the others run it in a thread against
real links (MAVLink over UDP, virtual CAN, a memory channel) with a scripted fake bridge
on the other end.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action, ObservationWindow, build_step_features, readings_from_distances
from runtime.errors import ConfigError
from runtime.links import Link, open_link
from runtime.links.mavlink_signing import ReplayGuard
from runtime.loop import RobotRuntime, RuntimeConfig
from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand
from tests.support.fakes import FakeClock
from tests.support.links import LinkRecorder, memory_link
from tests.support.records import neighbour_state_near, random_sensor_frame
from tests.support.wire import SpoofedSender

ROBOT = 3
TAU = CONTRACT_V1.tau_s
KEY = hashlib.sha256(b"swarm-deploy runtime-loop test key").digest()
WRONG_KEY = hashlib.sha256(b"an attacker's key").digest()


# ---- helpers ---------------------------------------------------------------------------------
@dataclass
class Expected:
    """The contract's own computation of what the runtime must do, tick by tick."""

    policy: object
    window: ObservationWindow = field(default_factory=lambda: ObservationWindow(1))
    previous: int = Action.STOP

    def step(self, fr: SensorFrame, states: list[NeighbourState], ages_s: list[float]) -> tuple[int, np.ndarray]:
        order = np.argsort([s.robot_id for s in states], kind="stable")
        states = [states[i] for i in order]
        ages = np.asarray(ages_s, dtype=np.float64)[order] if states else np.zeros(0)
        m = len(states)
        step = build_step_features(
            readings_from_distances(np.asarray(fr.readings_m)[None]),
            np.asarray(fr.pose)[None],
            np.array([s.pose for s in states], dtype=np.float64).reshape(1, m, 3),
            readings_from_distances(np.array([s.readings_m for s in states], dtype=np.float64).reshape(1, m, 8)),
            ages.reshape(1, m),
            np.array([self.previous]),
        )
        window = self.window.push(step)
        action = self.policy.act(window[0])
        self.previous = action
        return action, window[0]

    def without_neighbours(self, fr: SensorFrame) -> int:
        """The action the policy would take if the neighbour blocks were ignored (for sensitivity checks)."""
        return Expected(self.policy, copy.deepcopy(self.window), self.previous).step(fr, [], [])[0]


def make_runtime(policy, clock=None, lockstep=False, **config) -> tuple[RobotRuntime, LinkRecorder, io.StringIO]:
    """A hand-stepped runtime on a memory link; the recorder sees what it sends (``link.sent``)."""
    link, recorder = memory_link(ROBOT)
    log = io.StringIO()
    rt = RobotRuntime(RuntimeConfig(ROBOT, lockstep=lockstep, **config), policy, link, tick_log=log, clock=clock or FakeClock())
    return rt, recorder, log


def commands(link: LinkRecorder) -> list[WheelCommand]:
    return [r for r in link.sent if isinstance(r, WheelCommand)]


def log_lines(log: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in log.getvalue().splitlines()]


# ---- configuration ---------------------------------------------------------------------------
@pytest.mark.parametrize("robot_id", [0, 251, -1, True])
def test_config_refuses_robot_id_outside_1_to_250(robot_id):
    with pytest.raises(ConfigError, match="1..250"):
        RuntimeConfig(robot_id)


def test_config_failsafe_is_two_tau_of_the_contract():
    assert RuntimeConfig(1).failsafe_after_s == pytest.approx(2 * CONTRACT_V1.tau_s)


# ---- real-time loop, stepped by hand ---------------------------------------------------------
def until_command(rt: RobotRuntime, link: LinkRecorder, clock: FakeClock, limit_s: float = 1.0) -> list:
    """Move the clock from deadline to deadline until the runtime sends a WheelCommand; what it sent."""
    start, end = len(link.sent), clock() + limit_s
    for _ in range(1000):
        if any(isinstance(r, WheelCommand) for r in link.sent[start:]):
            break
        assert clock() < end, "no WheelCommand"
        clock.now_s = max(clock(), rt.next_deadline_s())
        rt.poll(clock())
    return link.sent[start:]


def test_realtime_tick_sends_state_and_the_policy_action_on_the_contract_window(onnx_policy):
    clock = FakeClock()
    rt, link, log = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(1)
    expected = Expected(onnx_policy)
    sensitive = 0
    for t in range(10, 16):
        fr = random_sensor_frame(t, rng)
        rx = clock()
        rt.handle(fr, rx)
        nb = [neighbour_state_near(5, t, fr.time_s, fr, rng), neighbour_state_near(2, t - 1, fr.time_s - TAU, fr, rng)]
        for s in nb:
            rt.handle(s, clock())
        out = until_command(rt, link, clock)
        assert [r for r in out if isinstance(r, NeighbourState)] == [NeighbourState(ROBOT, t, fr.time_s, fr.pose, fr.readings_m)]
        (cmd,) = [r for r in out if isinstance(r, WheelCommand)]
        my_clock = fr.time_s + (clock() - rx)  # the frame's time plus the time since it arrived
        probe = expected.without_neighbours(fr)
        action, _ = expected.step(fr, nb, [my_clock - s.time_s for s in nb])
        sensitive += action != probe
        assert cmd == WheelCommand(ROBOT, t, *CONTRACT_V1.action_table[action], action)
        assert rt.previous_action == action
        np.testing.assert_array_equal(rt.window, expected.window.window[0])
        clock.advance(TAU - 0.25 * TAU - 0.01)  # the next frame arrives just before its tick
    assert sensitive, "the fixture policy never depended on the neighbour blocks: the test could not fail"


def test_realtime_neighbour_age_is_my_clock_since_the_frame_minus_its_time(onnx_policy):
    clock = FakeClock(50.0)
    rt, link, log = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(2)
    fr = random_sensor_frame(10, rng)  # time_s = 2.0
    rt.handle(fr, clock())
    clock.advance(0.03)
    rt.handle(neighbour_state_near(4, 10, fr.time_s + 0.02, fr, rng), clock())  # stamped after my frame: its clock ran on
    rt.handle(neighbour_state_near(6, 7, fr.time_s - 3 * TAU - 0.1, fr, rng), clock())  # old
    until_command(rt, link, clock)
    (tick,) = [e for e in log_lines(log) if e["event"] == "tick"]
    ages = {n["id"]: n for n in tick["neighbours"]}
    waited = 0.25 * TAU
    assert ages[4]["age_s"] == pytest.approx(waited - 0.02, abs=1e-9) and ages[4]["fresh"]
    assert ages[6]["age_s"] == pytest.approx(waited + 3 * TAU + 0.1, abs=1e-9) and not ages[6]["fresh"]
    assert tick["neighbours_used"] == [4]


def test_tick_without_a_new_frame_repeats_the_last_command(onnx_policy):
    clock = FakeClock()
    rt, link, log = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(3)
    rt.handle(random_sensor_frame(0, rng), clock())
    until_command(rt, link, clock)
    first = commands(link)[-1]
    clock.advance(TAU)  # next tick, no new frame, not yet 2 tau of silence
    rt.poll(clock())
    assert commands(link)[-1] == first and rt.stats.holds == 1 and rt.stats.ticks == 1
    assert [e["event"] for e in log_lines(log)][-1] == "hold"


def test_failsafe_stops_after_two_tau_of_silence_every_tau_then_resumes_with_a_fresh_window(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(4)
    for t in range(3):
        last_rx = clock()
        rt.handle(random_sensor_frame(t, rng), last_rx)
        until_command(rt, link, clock)
        clock.advance(TAU - 0.25 * TAU - 0.01)
    stop_times = []
    for _ in range(1000):
        if clock() >= last_rx + 2.0:
            break
        clock.now_s = rt.next_deadline_s()
        before = len(link.sent)
        rt.poll(clock())
        stop_times += [clock() for r in link.sent[before:] if isinstance(r, WheelCommand) and r.action == -1]
    assert rt.in_failsafe
    assert stop_times[0] == pytest.approx(last_rx + 2 * TAU)
    np.testing.assert_allclose(np.diff(stop_times), TAU)
    assert all(c.is_stop and c.seq == 2 for c in commands(link)[-len(stop_times):])
    hb = [r for r in link.sent if isinstance(r, Heartbeat)]
    assert hb[-1].status is RobotStatus.STOPPED_BY_TIMEOUT and hb[-1].role is Role.RUNTIME
    # data returns: the window restarts (contract padding, previous action stop)
    fr = random_sensor_frame(3, rng)
    rt.handle(fr, clock())
    assert not rt.in_failsafe
    until_command(rt, link, clock)
    cmd = commands(link)[-1]
    action, window = Expected(onnx_policy).step(fr, [], [])
    assert cmd.action == action and cmd.seq == 3
    np.testing.assert_array_equal(rt.window, window)


def test_failsafe_timeline_stop_at_exactly_two_tau_then_every_tau_until_frames_return(onnx_policy):
    """Five frames one tau apart, 1.35 s of silence, three more: the failsafe to the microsecond."""
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(12)
    start = clock()
    last_frame = start + 4 * TAU
    resumed = last_frame + 1.35
    arrivals = [start + k * TAU for k in range(5)] + [resumed + k * TAU for k in range(3)]
    end = resumed + 3 * TAU
    seen: list[tuple[float, WheelCommand]] = []
    seq = 0
    while clock() < end:
        due = arrivals[0] if arrivals else math.inf
        clock.now_s = min(due, rt.next_deadline_s(), end)
        before = len(link.sent)
        if arrivals and clock() >= arrivals[0]:
            arrivals.pop(0)
            rt.handle(random_sensor_frame(seq, rng), clock())
            seq += 1
        else:
            rt.poll(clock())
        seen += [(clock(), r) for r in link.sent[before:] if isinstance(r, WheelCommand)]
    fed = [c for t, c in seen if t <= last_frame + TAU]
    assert len(fed) >= 5 and all(c.action >= 0 for c in fed)
    stops = [(t, c) for t, c in seen if c.action == -1 and last_frame < t < resumed]
    assert [t - last_frame for t, _ in stops] == pytest.approx([2 * TAU + k * TAU for k in range(5)], abs=1e-9)
    assert all(c.is_stop and c.seq == 4 for _, c in stops)
    holds = [c for t, c in seen if last_frame + TAU < t < last_frame + 2 * TAU]
    assert holds and all(c == fed[-1] for c in holds), "before 2 tau of silence the last command is held"
    after = [(t, c) for t, c in seen if t >= resumed]
    assert after and all(c.action >= 0 for _, c in after), "normal commands must resume when frames return"
    assert after[0][0] - resumed <= TAU and after[0][1].seq == 5


def test_failsafe_also_covers_a_runtime_that_never_heard_its_firmware(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock)
    clock.advance(2 * TAU + 1e-6)
    rt.poll(clock())
    assert commands(link) == [WheelCommand(ROBOT, 0, 0.0, 0.0, -1)]


def test_stale_missing_and_poseless_neighbours_are_the_absent_encoding(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(5)
    fr = random_sensor_frame(20, rng)
    rt.handle(fr, clock())
    rt.handle(neighbour_state_near(4, 1, fr.time_s - 1.0, fr, rng), clock())  # far too old
    until_command(rt, link, clock)
    alone = Expected(onnx_policy)
    alone.step(fr, [], [])
    np.testing.assert_array_equal(rt.window, alone.window.window[0])
    nb = CONTRACT_V1.feature_slices()
    assert rt.window[-1, nb["neighbour1_distance"]] == 1.0 and not rt.window[-1, nb["neighbour1_readings"]].any()
    # no pose: no neighbour geometry and no state broadcast
    blind = SensorFrame(ROBOT, 21, fr.time_s + TAU, fr.readings_m, (0.0, 0.0, 0.0), pose_valid=False)
    rt.handle(blind, clock())
    rt.handle(neighbour_state_near(4, 21, blind.time_s, fr, rng), clock())
    assert not any(isinstance(r, NeighbourState) for r in until_command(rt, link, clock))
    assert rt.window[-1, nb["neighbour1_distance"]] == 1.0


def test_frame_seq_going_back_is_a_firmware_restart_and_resets_the_window(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(6)
    for t in (40, 41):
        rt.handle(random_sensor_frame(t, rng), clock())
        until_command(rt, link, clock)
    rt.handle(random_sensor_frame(41, rng), clock())  # duplicate
    assert rt.stats.frames_old == 1
    fr = random_sensor_frame(0, rng)
    rt.handle(fr, clock())
    until_command(rt, link, clock)
    action, window = Expected(onnx_policy).step(fr, [], [])
    assert rt.stats.restarts == 1 and commands(link)[-1].action == action
    np.testing.assert_array_equal(rt.window, window)


def test_max_ticks_stops_the_loop(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock, max_ticks=2)
    rng = np.random.default_rng(7)
    for t in range(2):
        assert not rt.stopping
        rt.handle(random_sensor_frame(t, rng), clock())
        until_command(rt, link, clock)
    assert rt.stopping and rt.stats.ticks == 2


def test_tick_log_is_one_json_object_per_line_with_inputs_action_latency_and_link_stats(onnx_policy):
    clock = FakeClock()
    rt, link, log = make_runtime(onnx_policy, clock)
    rng = np.random.default_rng(8)
    fr = random_sensor_frame(5, rng)
    rt.handle(fr, clock())
    rt.handle(neighbour_state_near(9, 5, fr.time_s, fr, rng), clock())
    until_command(rt, link, clock)
    rt.close()
    entries = log_lines(log)
    assert [e["event"] for e in entries] == ["tick", "stop", "exit"]
    tick = entries[0]
    assert tick["frame_seq"] == 5 and tick["own_min_m"] == pytest.approx(min(r for r in fr.readings_m))
    assert tick["neighbours"][0]["id"] == 9 and tick["neighbours_used"] == [9]
    assert tick["action"] == commands(link)[0].action and tick["latency_ms"] > 0
    assert tick["links"]["firmware"]["sent"] >= 2 and "malformed" in tick["links"]["firmware"]
    assert entries[1]["reason"] == "exit" and commands(link)[-1].action == -1
    assert rt.firmware_link.closed


def test_with_a_neighbour_link_states_go_there_heartbeats_go_on_both_at_1_hz(onnx_policy):
    clock = FakeClock()
    (firmware_link, firmware), (radio_link, radio) = memory_link(ROBOT), memory_link(ROBOT, "neighbour")
    rt = RobotRuntime(RuntimeConfig(ROBOT), onnx_policy, firmware_link, radio_link, clock=clock)
    rng = np.random.default_rng(15)
    start = clock()
    t = 0
    while clock() < start + 3.5:
        rt.handle(random_sensor_frame(t, rng), clock())
        rt.handle(neighbour_state_near(4, t, t * TAU, random_sensor_frame(t, rng), rng), clock(), from_link="neighbour")
        t += 1
        until_command(rt, firmware, clock)
        clock.advance(TAU - 0.25 * TAU - 0.01)
    for link in (firmware, radio):
        beats = [r for r in link.sent if isinstance(r, Heartbeat)]
        assert [b.seq for b in beats] == [0, 1, 2, 3] and all(b.role is Role.RUNTIME for b in beats)
    assert not any(isinstance(r, NeighbourState) for r in firmware.sent)
    assert [r.seq for r in radio.sent if isinstance(r, NeighbourState)] == list(range(t))
    assert not any(isinstance(r, WheelCommand) for r in radio.sent)


# ---- lockstep, stepped by hand ---------------------------------------------------------------
def test_lockstep_acts_on_the_marker_with_the_newest_state_of_each_neighbour_aged_in_whole_ticks(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock, lockstep=True)
    rng = np.random.default_rng(9)
    expected = Expected(onnx_policy)
    last_of_2 = None  # (state, tick sent): robot 2 talks every other round
    for t in range(1, 9):
        fr = random_sensor_frame(t, rng, time_s=round(t * TAU, 3))
        rt.handle(fr, clock())
        assert link.sent[-1] == NeighbourState(ROBOT, t, fr.time_s, fr.pose, fr.readings_m)
        # robot 7 served with a latency of t-1 ticks; robot 8 always 3 ticks late: stale, as
        # in the twin (3 * 0.2 > 0.6), also at t = 7 where the millisecond times differ by
        # 1.4 - 0.8 = 0.5999999999999999
        arriving = [neighbour_state_near(7, 1, round(1 * TAU, 3), fr, rng)]
        used, lat = [arriving[0]], [t - 1]
        if t % 2:
            last_of_2 = (neighbour_state_near(2, t, fr.time_s, fr, rng), t)
            arriving.append(last_of_2[0])
        if last_of_2 is not None:  # a round without robot 2's message keeps its last state, one tick older
            used.append(last_of_2[0])
            lat.append(t - last_of_2[1])
        if t >= 3:
            arriving.append(neighbour_state_near(8, t - 3, round((t - 3) * TAU, 3), fr, rng))
            used.append(arriving[-1])
            lat.append(3)
        for s in arriving:
            rt.handle(s, clock())
        rt.handle(Heartbeat(ROBOT, t - 1, Role.BRIDGE), clock())  # not this tick's marker
        rt.handle(Heartbeat(4, t, Role.BRIDGE), clock())  # another robot's marker
        assert not commands(link)
        clock.advance(0.05)
        rt.handle(Heartbeat(ROBOT, t, Role.BRIDGE), clock())
        (cmd,) = commands(link)
        link.sent.clear()
        action, window = expected.step(fr, used, [k * TAU for k in lat])  # the twin's age arithmetic
        assert cmd == WheelCommand(ROBOT, t, *CONTRACT_V1.action_table[action], action)
        np.testing.assert_array_equal(rt.window, window)
    assert rt.stats.markers == 8 and rt.stats.markers_unmatched == 16


def test_lockstep_acts_without_marker_after_the_timeout_and_has_no_silence_failsafe(onnx_policy):
    clock = FakeClock()
    rt, link, _ = make_runtime(onnx_policy, clock, lockstep=True, lockstep_timeout_s=0.7)
    rng = np.random.default_rng(10)
    rt.handle(random_sensor_frame(0, rng), clock())
    clock.advance(0.69)
    rt.poll(clock())
    assert not commands(link)
    clock.now_s = rt.next_deadline_s()
    rt.poll(clock())
    assert [c.seq for c in commands(link)] == [0] and commands(link)[0].action >= 0
    assert rt.stats.lockstep_timeouts == 1
    clock.advance(5.0)  # a paused bridge: the twin is not moving, no stop is sent
    rt.poll(clock())
    assert len(commands(link)) == 1


# ---- real links, the loop in a thread --------------------------------------------------------
@dataclass
class Bench:
    """A running RobotRuntime and the fake bridge's end of its firmware link."""

    runtime: RobotRuntime
    bridge: Link
    thread: threading.Thread
    received: list[tuple[float, object]] = field(default_factory=list)

    def expect(self, kind: type, timeout_s: float = 2.0, where=lambda r: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r = self.bridge.recv(max(0.0, deadline - time.monotonic()))
            if isinstance(r, kind) and where(r):
                return r
        raise AssertionError(f"no {kind.__name__} from the runtime within {timeout_s} s")

    def nothing(self, kind: type, for_s: float, where=lambda r: True) -> None:
        deadline = time.monotonic() + for_s
        while time.monotonic() < deadline:
            r = self.bridge.recv(max(0.0, deadline - time.monotonic()))
            assert not (isinstance(r, kind) and where(r)), f"runtime sent {r}"


def _mavlink_pair(key: bytes | None = None) -> tuple[Link, Link]:
    # two devices: each its own signing replay state (one process's links share theirs)
    bridge = open_link("mavlink:udpin:127.0.0.1:0", role="bridge", signing_key=key, replay_guard=ReplayGuard())
    port = bridge.local_address[1]
    runtime = open_link(f"mavlink:udpout:127.0.0.1:{port}", robot_id=ROBOT, role="runtime", signing_key=key,
                        replay_guard=ReplayGuard())
    return bridge, runtime


def _bus_pair(scheme: str) -> tuple[Link, Link]:
    """A bridge and a runtime link on a fresh python-can virtual bus or memory channel."""
    channel = f"{scheme}:loop-{uuid.uuid4().hex}"
    bridge = open_link(channel, role="bridge")
    return bridge, open_link(channel, robot_id=ROBOT, role="runtime")


_BUS_SCHEMES = {"can": "can:virtual", "memory": "memory"}


@pytest.fixture
def bench_factory(onnx_policy) -> Iterator:
    made: list[Bench] = []

    def make(transport: str = "mavlink", key: bytes | None = None, **config) -> Bench:
        bridge, link = _mavlink_pair(key) if transport == "mavlink" else _bus_pair(_BUS_SCHEMES[transport])
        rt = RobotRuntime(RuntimeConfig(ROBOT, **config), onnx_policy, link, tick_log=io.StringIO())
        thread = threading.Thread(target=rt.run, daemon=True)
        bench = Bench(rt, bridge, thread)
        made.append(bench)
        thread.start()
        # the runtime speaks first (its start-up heartbeat), so a udpin bridge learns its port
        hb = bench.expect(Heartbeat, 3.0)
        assert hb.role is Role.RUNTIME and hb.robot_id == ROBOT
        return bench

    yield make
    for bench in made:
        bench.runtime.request_stop()
        bench.thread.join(5.0)
        bench.bridge.close()
        assert not bench.thread.is_alive()


@pytest.mark.parametrize("transport", ["mavlink", "can", "memory"])
def test_lockstep_handshake_over_a_real_link_matches_the_contract_and_policy(bench_factory, onnx_policy, transport):
    bench = bench_factory(transport, lockstep=True)
    bridge = bench.bridge
    rng = np.random.default_rng(11)
    expected = Expected(onnx_policy)
    sensitive = 0
    for t in range(5):
        fr = random_sensor_frame(t, rng, time_s=round(t * TAU, 3))
        bridge.send(fr)
        got = bridge.quantise(fr)
        state = bench.expect(NeighbourState)
        assert state == bridge.quantise(NeighbourState(ROBOT, t, got.time_s, got.pose, got.readings_m))
        # relayed states (source = the original sender): 4 fresh, 6 two ticks late, 2 too old
        relayed = [
            neighbour_state_near(4, t, got.time_s, got, rng),
            neighbour_state_near(6, max(0, t - 2), round(max(0, t - 2) * TAU, 3), got, rng),
            neighbour_state_near(2, 0, 0.0, got, rng) if t >= 4 else None,
        ]
        relayed = [s for s in relayed if s is not None]
        if t == 2:
            bridge.send(SensorFrame(ROBOT, t, got.time_s, got.readings_m, got.pose))  # a duplicate: ignored
        for s in relayed:
            bridge.send(s)
        if transport == "mavlink" and t == 1:
            # garbage with the bridge's address (the runtime's socket hears no other): counted, never a crash
            bridge.inject_datagram(b"\xfd\x09garbage-not-mavlink")
        bridge.send(Heartbeat(ROBOT, t, Role.BRIDGE))
        cmd = bench.expect(WheelCommand)
        quantised = [bridge.quantise(s) for s in relayed]
        ages = [round((got.time_s - s.time_s) / TAU) * TAU for s in quantised]
        probe = expected.without_neighbours(got)
        action, _ = expected.step(got, quantised, ages)
        sensitive += action != probe
        assert cmd == bridge.quantise(WheelCommand(ROBOT, t, *CONTRACT_V1.action_table[action], action))
    assert sensitive, "the neighbour states never changed the action: the test could not fail"
    np.testing.assert_array_equal(bench.runtime.window, expected.window.window[0])
    assert bench.runtime.stats.markers == 5 and bench.runtime.stats.frames_old == 1
    if transport == "mavlink":
        assert bench.runtime.firmware_link.stats.malformed >= 1


@pytest.mark.slow
def test_failsafe_over_udp_a_stop_follows_silent_firmware_and_commands_resume_with_frames(bench_factory):
    """End to end over real UDP, with margins no machine load can break.

    The exact timeline (stop at 2 tau, then every tau) is pinned on the fake clock by
    test_failsafe_timeline_stop_at_exactly_two_tau_then_every_tau_until_frames_return.
    Only stops carrying the last frame's seq count: a stop the runtime sent for an
    earlier, load-induced gap in the feed cannot pass for this one.
    """
    bench = bench_factory("mavlink")
    bridge = bench.bridge
    rng = np.random.default_rng(12)
    for seq in range(5):
        if seq:
            time.sleep(TAU)
        last_sent = time.monotonic()  # read before sending: the runtime cannot have the frame earlier
        bridge.send(random_sensor_frame(seq, rng))
    first = bench.expect(WheelCommand, 2.5, where=lambda c: c.action == -1 and c.seq == 4)
    waited = time.monotonic() - last_sent
    assert first.is_stop
    assert 2 * TAU <= waited <= 2.5, f"the first stop came {waited:.3f} s after the last SensorFrame"
    bench.expect(WheelCommand, 2.0, where=lambda c: c.action == -1 and c.seq == 4)  # and it repeats
    for seq in range(5, 8):
        bridge.send(random_sensor_frame(seq, rng))
        time.sleep(TAU)
    resumed = bench.expect(WheelCommand, 2.0, where=lambda c: c.seq >= 5)
    assert resumed.action >= 0, "normal commands must resume when frames return"


def test_signing_unsigned_or_forged_frames_and_markers_are_never_acted_on(bench_factory):
    bench = bench_factory("mavlink", key=KEY, lockstep=True, lockstep_timeout_s=3.0)
    bridge = bench.bridge
    rng = np.random.default_rng(13)
    attackers = [  # spoofing the bridge's address, the only one the runtime's socket hears
        SpoofedSender(bridge),  # unsigned
        SpoofedSender(bridge, signing_key=WRONG_KEY),
    ]
    try:
        # genuine round 0 works (the test can tell acting from not acting)
        bridge.send(random_sensor_frame(0, rng))
        bench.expect(NeighbourState)
        bridge.send(Heartbeat(ROBOT, 0, Role.BRIDGE))
        assert bench.expect(WheelCommand).seq == 0
        # forged SensorFrames: no NeighbourState, no WheelCommand
        for attacker in attackers:
            attacker.send(random_sensor_frame(1, rng))
            attacker.send(Heartbeat(ROBOT, 1, Role.BRIDGE))
        bench.nothing((NeighbourState, WheelCommand), 0.5)
        # a genuine frame, then forged markers: the runtime keeps waiting for the real one
        bridge.send(random_sensor_frame(1, rng))
        assert bench.expect(NeighbourState).seq == 1
        for attacker in attackers:
            attacker.send(Heartbeat(ROBOT, 1, Role.BRIDGE))
        bench.nothing(WheelCommand, 0.5)
        bridge.send(Heartbeat(ROBOT, 1, Role.BRIDGE))
        assert bench.expect(WheelCommand).seq == 1
        assert bench.runtime.stats.lockstep_timeouts == 0
        assert bench.runtime.firmware_link.stats.rejected >= 6
    finally:
        for attacker in attackers:
            attacker.close()


def test_signing_in_real_time_unsigned_frames_only_ever_get_the_failsafe_stop(bench_factory):
    bench = bench_factory("mavlink", key=KEY)
    rng = np.random.default_rng(14)
    with SpoofedSender(bench.bridge) as attacker:  # unsigned, with the bridge's address
        deadline = time.monotonic() + 0.8
        seen: list[WheelCommand] = []
        t = 0
        while time.monotonic() < deadline:
            attacker.send(random_sensor_frame(t, rng))
            t += 1
            r = bench.bridge.recv(TAU)
            if isinstance(r, WheelCommand):
                seen.append(r)
    assert seen and all(c.action == -1 and c.is_stop for c in seen)
    assert bench.runtime.stats.frames == 0 and bench.runtime.firmware_link.stats.rejected >= 3

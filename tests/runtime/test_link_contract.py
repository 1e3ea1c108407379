"""The one link contract: every transport's pairs pass the same tests.

Pairs come from ``tests.runtime.link_pairs_can.PAIRS``, ``tests.runtime.link_pairs_memory.PAIRS``
and, when that module exists, ``tests.runtime.link_pairs_mavlink.PAIRS`` (a missing module
skips its part; a module that exists but fails to import is an error, not a skip).

Records are compared field by field with ``sender.quantise(record)``: the sending
link's documented quantisation (identity for a transport that carries every field
exactly).  A pair may offer ``neighbour``, a second runtime on the same network, for
the NeighbourState runtime <-> runtime test.
"""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Callable
from dataclasses import fields

import pytest

from runtime.links import Link, LinkClosedError
from runtime.messages import Heartbeat, NeighbourState, Record, Role, RobotStatus, SensorFrame, WheelCommand
from tests.runtime.link_pairs import LinkPair

ROBOT = 3
RECV_TIMEOUT_S = 2.0
OPTIONAL_PAIR_MODULES = ("tests.runtime.link_pairs_mavlink",)


def _collect_pairs() -> tuple[dict[str, Callable[[], LinkPair]], list[str]]:
    pairs: dict[str, Callable[[], LinkPair]] = {}
    missing: list[str] = []
    from tests.runtime.link_pairs_can import PAIRS as can_pairs
    from tests.runtime.link_pairs_memory import PAIRS as memory_pairs

    pairs.update(can_pairs)
    pairs.update(memory_pairs)
    for name in OPTIONAL_PAIR_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise  # the module exists but something it imports does not
            missing.append(name)
            continue
        overlap = set(module.PAIRS) & set(pairs)
        assert not overlap, f"{name} redefines pairs {sorted(overlap)}"
        pairs.update(module.PAIRS)
    return pairs, missing


PAIRS, MISSING = _collect_pairs()
_PARAMS = [pytest.param(name, id=name) for name in PAIRS] + [
    pytest.param(name, id=name, marks=pytest.mark.skip(reason=f"{name.replace('.', '/')}.py does not exist"))
    for name in MISSING
]


@pytest.fixture(params=_PARAMS)
def pair(request: pytest.FixtureRequest):
    made = PAIRS[request.param]()
    try:
        yield made
    finally:
        made.close()


# ---- records: off the wire grids on purpose, so quantisation is exercised -------------------
def sensor_frame(seq: int = 41) -> SensorFrame:
    return SensorFrame(
        robot_id=ROBOT,
        seq=seq,
        time_s=12.345678,
        readings_m=(0.1234, math.inf, 0.0, 0.5, 0.047, 0.30, 0.2, math.inf),
        pose=(0.123456789, -1.5, 2.9),
        pose_valid=True,
        status=RobotStatus.OK,
    )


def neighbour_state(robot_id: int, seq: int = 7) -> NeighbourState:
    return NeighbourState(
        robot_id=robot_id,
        seq=seq,
        time_s=3.2,
        pose=(-0.25, 0.7071067811865476, -3.1),
        readings_m=(math.inf, 0.08, 0.0123, 0.49, math.inf, 0.11, 0.3333, 0.05),
    )


def assert_same(received: Record | None, expected: Record) -> None:
    assert received is not None, f"no {type(expected).__name__} arrived within {RECV_TIMEOUT_S} s"
    assert type(received) is type(expected), f"expected {type(expected).__name__}, got {received!r}"
    differ = {
        f.name: (getattr(received, f.name), getattr(expected, f.name))
        for f in fields(expected)
        if getattr(received, f.name) != getattr(expected, f.name)
    }
    assert not differ, f"fields differ (received, expected): {differ}"


def round_trip(sender: Link, receiver: Link, record: Record) -> None:
    sent_before, received_before = sender.stats.sent, receiver.stats.received
    sender.send(record)
    assert_same(receiver.recv(RECV_TIMEOUT_S), sender.quantise(record))
    assert sender.stats.sent == sent_before + 1
    assert receiver.stats.received == received_before + 1


# ---- round trips ----------------------------------------------------------------------------
def test_sensor_frame_travels_firmware_to_runtime(pair: LinkPair) -> None:
    round_trip(pair.firmware, pair.runtime, sensor_frame())
    frame = SensorFrame(ROBOT, 42, 12.5, (0.02,) * 8, (0.0, 0.0, 0.0), pose_valid=False, status=RobotStatus.FAULT)
    round_trip(pair.firmware, pair.runtime, frame)


def test_wheel_commands_travel_runtime_to_firmware(pair: LinkPair) -> None:
    round_trip(pair.runtime, pair.firmware, WheelCommand(ROBOT, 41, 0.04, 0.0, action=1))
    round_trip(pair.runtime, pair.firmware, WheelCommand(ROBOT, 42, 0.0, -1.0, action=4))
    round_trip(pair.runtime, pair.firmware, WheelCommand(ROBOT, 43, -0.01234, 0.45678, action=-1))


def test_heartbeats_travel_both_ways(pair: LinkPair) -> None:
    round_trip(pair.firmware, pair.runtime, Heartbeat(ROBOT, 5, Role.FIRMWARE, RobotStatus.STOPPED_BY_TIMEOUT))
    round_trip(pair.runtime, pair.firmware, Heartbeat(ROBOT, 6, Role.RUNTIME, RobotStatus.OK))


def test_neighbour_states_travel_between_runtimes(pair: LinkPair) -> None:
    other = getattr(pair, "neighbour", None)
    if other is None:
        pytest.skip("this pair has no second runtime (LinkPair.neighbour)")
    round_trip(pair.runtime, other, neighbour_state(ROBOT))
    round_trip(other, pair.runtime, neighbour_state(other_robot_id(pair.runtime, other)))


def other_robot_id(mine: Link, other: Link) -> int:
    rid = getattr(other, "robot_id", None)
    assert isinstance(rid, int) and rid != getattr(mine, "robot_id", None), "neighbour must be another robot"
    return rid


def test_records_arrive_in_order(pair: LinkPair) -> None:
    for seq in range(10):
        pair.firmware.send(sensor_frame(seq))
    got = [pair.runtime.recv(RECV_TIMEOUT_S) for _ in range(10)]
    assert [r.seq if r is not None else None for r in got] == list(range(10))
    assert pair.runtime.stats.dropped == 0


# ---- silence, closing ---------------------------------------------------------------------
def test_recv_returns_none_after_the_timeout_when_nothing_comes(pair: LinkPair) -> None:
    start = time.monotonic()
    assert pair.runtime.recv(0.3) is None
    waited = time.monotonic() - start
    assert 0.25 <= waited < 1.3, f"recv(0.3) returned None after {waited:.3f} s"
    start = time.monotonic()
    assert pair.runtime.recv(0.0) is None
    assert time.monotonic() - start < 0.5


def test_fileno_is_readable_when_a_frame_arrives_or_minus_one(pair: LinkPair) -> None:
    import selectors

    fd = pair.runtime.fileno()
    assert isinstance(fd, int) and fd >= -1
    if fd == -1:  # no descriptor (python-can virtual): the caller polls; recv still works
        round_trip(pair.firmware, pair.runtime, sensor_frame())
        return
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        pair.firmware.send(sensor_frame())
        assert sel.select(RECV_TIMEOUT_S), "fileno() did not become readable when a frame arrived"
    assert_same(pair.runtime.recv(RECV_TIMEOUT_S), pair.firmware.quantise(sensor_frame()))


def test_closing_twice_is_fine_and_a_closed_link_refuses_use(pair: LinkPair) -> None:
    pair.firmware.close()
    pair.firmware.close()
    assert pair.firmware.closed
    with pytest.raises(LinkClosedError):
        pair.firmware.send(sensor_frame())
    with pytest.raises(LinkClosedError):
        pair.firmware.recv(0.0)
    with pytest.raises(LinkClosedError):
        pair.firmware.fileno()


# ---- faults -----------------------------------------------------------------------------------
def test_a_lost_record_is_counted_as_dropped_by_the_receiver(pair: LinkPair) -> None:
    pair.firmware.send(sensor_frame(1))
    assert_same(pair.runtime.recv(RECV_TIMEOUT_S), pair.firmware.quantise(sensor_frame(1)))
    before = pair.runtime.stats.dropped
    pair.lose_next_from_firmware()
    pair.firmware.send(sensor_frame(2))
    pair.firmware.send(sensor_frame(3))
    assert_same(pair.runtime.recv(RECV_TIMEOUT_S), pair.firmware.quantise(sensor_frame(3)))
    assert pair.runtime.stats.dropped > before


def test_a_corrupted_frame_is_refused_and_counted_and_the_next_good_one_arrives(pair: LinkPair) -> None:
    stats = pair.runtime.stats
    before = stats.malformed + stats.rejected
    pair.inject_corrupt_to_runtime()
    pair.firmware.send(sensor_frame(50))
    assert_same(pair.runtime.recv(RECV_TIMEOUT_S), pair.firmware.quantise(sensor_frame(50)))
    assert stats.malformed + stats.rejected > before
    assert pair.runtime.recv(0.1) is None, "the corrupted frame must not turn into a record"

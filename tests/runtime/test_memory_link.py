"""What the ``memory:`` transport adds to the link contract (test_link_contract.py runs it too):
screening by role, channel isolation, a full receiver queue, closing, its options."""

from __future__ import annotations

import threading
import time
import uuid

import pytest

from runtime.errors import ConfigError
from runtime.links import LinkClosedError, LinkError, link_class, open_link
from runtime.links.memory import MemoryLink
from runtime.messages import Heartbeat, NeighbourState, Role, SensorFrame, WheelCommand

FRAME_3 = SensorFrame(3, 1, 0.2, (0.1,) * 8, (0.0, 0.0, 0.0))
FRAME_4 = SensorFrame(4, 1, 0.2, (0.1,) * 8, (0.0, 0.0, 0.0))
STATE_4 = NeighbourState(4, 1, 0.2, (0.5, 0.0, 0.0), (0.2,) * 8)


@pytest.fixture
def links():
    """``links(robot_id=..., role=...)`` opens a link on this test's channel; all are closed afterwards."""
    address = f"memory:test-{uuid.uuid4().hex}"
    opened: list[MemoryLink] = []

    def make(**options) -> MemoryLink:
        opened.append(open_link(address, **options))
        return opened[-1]

    yield make
    for link in opened:
        link.close()


def test_the_scheme_is_registered_and_opens_a_memory_link():
    assert link_class("memory") is MemoryLink
    with open_link("memory:registered", robot_id=1) as link:
        assert isinstance(link, MemoryLink) and link.fileno() == -1 and link.channel == "registered"


def test_a_runtime_gets_its_own_robots_frames_and_other_robots_states_never_its_own_sends(links):
    firmware_3, firmware_4 = links(robot_id=3, role="firmware"), links(robot_id=4, role="firmware")
    runtime_3, runtime_4 = links(robot_id=3), links(robot_id=4)
    firmware_4.send(FRAME_4)
    firmware_3.send(FRAME_3)
    runtime_4.send(STATE_4)
    assert runtime_3.recv_all() == [FRAME_3, STATE_4]
    assert runtime_4.recv_all() == [FRAME_4]
    assert firmware_3.recv_all() == [] and firmware_4.recv_all() == []
    assert runtime_3.stats.dropped == runtime_3.stats.rejected == 0


def test_a_wheel_command_from_another_robots_runtime_is_rejected_by_the_firmware(links):
    firmware = links(robot_id=3, role="firmware")
    own, other = links(robot_id=3), links(robot_id=4)
    other.send(WheelCommand(3, 1, 0.04, 0.0, 1))
    own.send(WheelCommand(3, 2, 0.0, 0.0, 0))
    assert firmware.recv(1.0) == WheelCommand(3, 2, 0.0, 0.0, 0)
    assert firmware.stats.rejected == 1 and firmware.stats.received == 1


def test_records_a_receiver_ignores_are_no_gap_in_the_sequence(links):
    firmware, runtime = links(robot_id=3, role="firmware"), links(robot_id=3)
    for seq in range(5):
        runtime.send(NeighbourState(3, seq, 0.0, (0.0, 0.0, 0.0), (0.1,) * 8))  # not for the firmware
        runtime.send(WheelCommand(3, seq, 0.0, 0.0, 0))
    assert [c.seq for c in firmware.recv_all()] == list(range(5))
    assert firmware.stats.dropped == 0


def test_channels_are_separate():
    with open_link("memory:one", robot_id=3, role="firmware") as one, open_link("memory:two", robot_id=3) as two:
        one.send(FRAME_3)
        assert two.recv(0.05) is None


def test_a_full_receiver_drops_new_arrivals_and_the_others_still_get_them(links):
    slow, reader = links(robot_id=3, queue_size=2), links(role="monitor")
    firmware = links(robot_id=3, role="firmware")
    for seq in range(3):
        firmware.send(SensorFrame(3, seq, 0.0, (0.1,) * 8, (0.0, 0.0, 0.0)))
    assert [r.seq for r in slow.recv_all()] == [0, 1] and slow.stats.dropped == 1
    assert [r.seq for r in reader.recv_all()] == [0, 1, 2]
    assert firmware.stats.sent == 3 and firmware.stats.dropped == 0


def test_closing_from_another_thread_ends_a_blocking_recv(links):
    runtime = links(robot_id=3)
    closer = threading.Timer(0.1, runtime.close)
    closer.start()
    start = time.monotonic()
    with pytest.raises(LinkClosedError):
        runtime.recv(None)
    assert time.monotonic() - start < 2.0
    closer.join()


def test_a_record_sent_to_a_closed_link_is_not_delivered_to_it(links):
    firmware, runtime = links(robot_id=3, role="firmware"), links(robot_id=3)
    runtime.close()
    firmware.send(Heartbeat(3, 0, Role.FIRMWARE))  # nobody listening: fine
    assert firmware.stats.sent == 1


@pytest.mark.parametrize(
    ("address", "options", "error", "match"),
    [
        ("memory", {"robot_id": 3}, LinkError, "memory:<channel>"),
        ("memory:x", {"robot_id": 3, "signing_key": b"k" * 32}, ConfigError, "no message signing"),
        ("memory:x", {"robot_id": 3, "baud": 9600}, ConfigError, "unknown memory link option"),
        ("memory:x", {"role": "runtime"}, ConfigError, "needs robot_id"),
        ("memory:x", {"robot_id": 251}, ConfigError, "1..250"),
        ("memory:x", {"robot_id": 3, "role": "pilot"}, ConfigError, "role must be one of"),
        ("memory:x", {"robot_id": 3, "queue_size": 0}, ConfigError, "queue_size"),
    ],
)
def test_bad_addresses_and_options_are_refused_with_a_reason(address, options, error, match):
    with pytest.raises(error, match=match):
        MemoryLink(address, **options)

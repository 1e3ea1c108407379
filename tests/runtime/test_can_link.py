"""CAN link behaviour beyond the shared contract: addresses, options, roles, back-pressure, robustness."""

from __future__ import annotations

import errno
import os
import socket
import threading
import time
import uuid

import can
import pytest

from runtime.errors import ConfigError
from runtime.links import LinkClosedError, LinkError, open_link
from runtime.links import can_codec as codec
from runtime.links.can_link import CanLink, parse_can_address
from runtime.protocol import CAN_UDP_GROUP, CAN_UDP_PORT
from runtime.messages import Heartbeat, NeighbourState, Role, SensorFrame, WheelCommand
from tests.support.network import ANY_INTERFACE, free_udp_port

SENSOR = SensorFrame(3, 1, 0.5, (0.1,) * 8, (0.0, 0.0, 0.0))


def channel() -> str:
    return f"can:virtual:test-{uuid.uuid4().hex}"


@pytest.fixture
def links():
    opened: list[CanLink] = []

    def make(address: str, **options) -> CanLink:
        link = open_link(address, **options)
        opened.append(link)
        return link

    yield make
    for link in opened:
        link.close()


# ---- addresses and options --------------------------------------------------------------------
def test_addresses_map_to_python_can_interfaces() -> None:
    assert parse_can_address("can:virtual:swarm").channel == "swarm"
    udp = parse_can_address("can:udp_multicast")
    assert (udp.interface, udp.channel, udp.kwargs["port"]) == ("udp_multicast", CAN_UDP_GROUP, CAN_UDP_PORT)
    assert parse_can_address("can:udp_multicast:239.0.0.1:5000").kwargs["port"] == 5000
    v6 = parse_can_address("can:udp_multicast:[ff15::1]:5001")
    assert (v6.channel, v6.kwargs["port"]) == ("ff15::1", 5001)
    assert parse_can_address("can:udp_multicast:ff15::7").channel == "ff15::7"
    assert parse_can_address("can:udp_multicast:239.0.0.1").channel == "239.0.0.1"  # a LAN group, when named
    assert parse_can_address("can:slcan:/dev/ttyACM0@115200").channel == "/dev/ttyACM0@115200"


@pytest.mark.parametrize(
    "address, words",
    [
        ("can:nosuch:0", "unknown CAN interface 'nosuch'; python-can knows: "),
        ("can:virtual", "needs a channel name"),
        ("can:udp_multicast:239.0.0.1:70000", "UDP port must be 1..65535"),
        ("can:udp_multicast:10.0.0.1", "cannot join multicast group 10.0.0.1"),
        ("can:socketcan:nosuchcan9", "can:socketcan:nosuchcan9: "),
        ("can:udp_multicast:ff11::1:45000", "an IPv6 group with a port is written [group]:port"),
    ],
)
def test_opening_failures_are_one_line_link_errors(address, words) -> None:
    with pytest.raises(LinkError) as caught:
        open_link(address, robot_id=1)
    message = str(caught.value)
    assert words in message and "\n" not in message
    assert message.startswith(address)


@pytest.mark.parametrize(
    "options, words",
    [
        (dict(robot_id=0), "robot_id must be an integer in 1..250"),
        (dict(), "role 'runtime' needs robot_id"),
        (dict(robot_id=1, role="pilot"), "role must be one of runtime, firmware, neighbour, bridge, monitor"),
        (dict(robot_id=1, speed=5), "unknown CAN link option key 'speed'; valid keys: "),
        (dict(robot_id=1, fd=1), "fd must be True"),
        (dict(robot_id=1, bitrate=-5), "bitrate must be a positive integer"),
    ],
)
def test_bad_options_are_config_errors(options, words) -> None:
    with pytest.raises(ConfigError) as caught:
        open_link(channel(), **options)
    assert words in str(caught.value)


# ---- roles ------------------------------------------------------------------------------------
def test_firmware_rejects_wheel_commands_from_another_robots_runtime(links) -> None:
    address = channel()
    firmware = links(address, robot_id=3, role="firmware")
    intruder = links(address, robot_id=7, role="runtime")
    intruder.send(WheelCommand(3, 1, 0.04, 0.0, 1))
    assert firmware.recv(0.2) is None
    assert firmware.stats.rejected == 1 and firmware.stats.received == 0


def test_a_runtime_ignores_other_robots_firmware_and_its_own_echo(links) -> None:
    address = f"can:udp_multicast:[{CAN_UDP_GROUP}]:{free_udp_port(ANY_INTERFACE)}"  # multicast loops frames back
    runtime = links(address, robot_id=3, role="runtime")
    other_firmware = links(address, robot_id=5, role="firmware")
    other_firmware.send(SensorFrame(5, 1, 0.5, (0.1,) * 8, (0.0, 0.0, 0.0)))
    runtime.send(NeighbourState(3, 1, 0.5, (0.0, 0.0, 0.0), (0.1,) * 8))
    runtime.send(Heartbeat(3, 1, Role.RUNTIME))
    assert runtime.recv(0.2) is None
    assert runtime.stats.as_dict() == dict(sent=2, received=0, dropped=0, malformed=0, rejected=0, filtered=0)


def test_a_bridge_hears_every_robots_commands(links) -> None:
    address = channel()
    bridge = links(address, role="bridge")
    for rid in (1, 2, 3):
        links(address, robot_id=rid, role="runtime").send(WheelCommand(rid, 9, 0.0, 1.0, 3))
    assert sorted(bridge.recv(1.0).robot_id for _ in range(3)) == [1, 2, 3]


def test_the_role_option_is_the_one_role_vocabulary_by_member_or_label(links) -> None:
    address = channel()
    assert links(address, robot_id=3, role="neighbour").role is Role.NEIGHBOUR
    assert links(address, robot_id=3, role=Role.FIRMWARE).role is Role.FIRMWARE
    assert links(address, role=Role.MONITOR).role is Role.MONITOR  # a monitor, like a bridge, needs no robot id
    with pytest.raises(ConfigError, match="role 'firmware' needs robot_id"):
        links(address, role=Role.FIRMWARE)


def test_a_link_refuses_to_speak_for_another_robot(links) -> None:
    runtime = links(channel(), robot_id=3, role="runtime")
    with pytest.raises(ConfigError, match="SensorFrame of robot 5 sent on the link of robot 3"):
        runtime.send(SensorFrame(5, 1, 0.5, (0.1,) * 8, (0.0, 0.0, 0.0)))


# ---- back-pressure ----------------------------------------------------------------------------
def test_a_full_receiver_queue_drops_frames_without_raising(links) -> None:
    address = channel()
    slow = links(address, robot_id=3, role="runtime", bus_options={"rx_queue_size": 6})
    firmware = links(address, robot_id=3, role="firmware", send_backoff_s=0.0)
    for seq in range(4):
        firmware.send(SensorFrame(3, seq, 0.5, (0.1,) * 8, (0.0, 0.0, 0.0)))  # 6 frames each
    assert firmware.stats.sent == 1 and firmware.stats.dropped == 3
    assert slow.recv(0.5).seq == 0


def _failing_send(link: CanLink, error: Exception) -> list[int]:
    calls: list[int] = []

    def send(msg: can.Message, timeout: float | None = None) -> None:
        calls.append(1)
        raise error

    link.bus.send = send  # type: ignore[method-assign]
    return calls


def test_enobufs_is_retried_with_backoff_then_counted_as_dropped(links) -> None:
    firmware = links(channel(), robot_id=3, role="firmware", send_retries=3, send_backoff_s=0.001)
    calls = _failing_send(firmware, can.CanOperationError("Failed to transmit: No buffer space", errno.ENOBUFS))
    firmware.send(SENSOR)
    assert len(calls) == 4
    assert firmware.stats.dropped == 1 and firmware.stats.sent == 0


def test_an_interface_that_went_down_raises_link_error(links) -> None:
    firmware = links(channel(), robot_id=3, role="firmware")
    _failing_send(firmware, can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN))
    with pytest.raises(LinkError, match="CAN send failed"):
        firmware.send(SENSOR)


# ---- receive robustness -----------------------------------------------------------------------
def test_stray_datagrams_on_the_multicast_port_are_counted_and_reception_goes_on(links) -> None:
    port = free_udp_port(ANY_INTERFACE)
    address = f"can:udp_multicast:[{CAN_UDP_GROUP}]:{port}"
    runtime = links(address, robot_id=3, role="runtime")
    firmware = links(address, robot_id=3, role="firmware")
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as stray:
        stray.sendto(b"\x00not msgpack\xff", (CAN_UDP_GROUP, port))
    time.sleep(0.05)
    firmware.send(SENSOR)
    assert runtime.recv(1.0) == runtime.quantise(SENSOR)
    assert runtime.stats.malformed == 1


def test_an_unexpected_decoder_error_is_counted_and_reception_goes_on(links) -> None:
    address = channel()
    runtime = links(address, robot_id=3, role="runtime")
    firmware = links(address, robot_id=3, role="firmware")
    real_push = runtime._reassembler.push
    failures = [RuntimeError("decoder defect")]

    def push(*args):
        if failures:
            raise failures.pop()
        return real_push(*args)

    runtime._reassembler.push = push  # type: ignore[method-assign]
    firmware.send(SENSOR)
    firmware.send(SENSOR)
    assert runtime.recv(1.0) == runtime.quantise(SENSOR)
    assert runtime.stats.malformed >= 1


def test_a_transfer_that_never_completes_is_discarded_and_counted(links) -> None:
    address = channel()
    runtime = links(address, robot_id=3, role="runtime", reassembly_timeout_s=0.05)
    firmware = links(address, robot_id=3, role="firmware")
    for frame in codec.encode(SENSOR, 0)[:3]:
        firmware.bus.send(can.Message(arbitration_id=frame.can_id, is_extended_id=True, data=frame.data))
    assert runtime.recv(0.2) is None
    assert runtime.stats.malformed == 1


def test_close_from_another_thread_ends_a_blocking_recv(links) -> None:
    runtime = links(channel(), robot_id=3, role="runtime")
    outcome: list[BaseException | None] = []

    def receive() -> None:
        try:
            runtime.recv(None)
            outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 - recorded for the assertion
            outcome.append(exc)

    reader = threading.Thread(target=receive)
    reader.start()
    time.sleep(0.1)
    runtime.close()
    reader.join(timeout=5.0)
    assert not reader.is_alive()
    assert len(outcome) == 1 and isinstance(outcome[0], LinkClosedError)


def test_fd_and_classic_endpoints_interoperate_on_one_virtual_bus(links) -> None:
    address = channel()
    runtime = links(address, robot_id=3, role="runtime", fd=False)
    firmware = links(address, robot_id=3, role="firmware", fd=True)
    firmware.send(SENSOR)
    assert runtime.recv(1.0) == runtime.quantise(SENSOR)


# ---- forged traffic, unauthenticated ----------------------------------------------------------
def _send_raw(bus: can.BusABC, frames: list[codec.CanFrame]) -> None:
    for frame in frames:
        bus.send(can.Message(arbitration_id=frame.can_id, is_extended_id=True, data=frame.data, is_fd=frame.is_fd))


def test_a_rogue_taking_the_next_link_sequence_does_not_lock_the_genuine_frames_out(links) -> None:
    address = channel()
    runtime = links(address, robot_id=3, role="runtime")
    firmware = links(address, robot_id=3, role="firmware")
    rogue = links(address, role="monitor")
    genuine = []
    for seq in range(10):
        if seq:  # before each genuine record: a forged one with the number the genuine one will use
            _send_raw(rogue.bus, codec.encode(SensorFrame(3, 500 + seq, 9.0, (0.5,) * 8, (1.0, 1.0, 0.0)), seq))
        frame = SensorFrame(3, seq, 0.2 * seq, (0.1,) * 8, (0.0, 0.0, 0.0))
        firmware.send(frame)
        genuine.append(runtime.quantise(frame))
    received = runtime.recv_all()
    assert [r for r in received if r.seq < 500] == genuine  # every genuine record arrived
    assert runtime.stats.rejected == 0


def test_a_forged_first_frame_slipped_into_every_transfer_costs_no_record(links) -> None:
    address = channel()
    runtime = links(address, robot_id=3, role="runtime")
    rogue = links(address, role="monitor")
    sent = []
    for seq in range(10):
        frames = codec.encode(SensorFrame(3, seq, 0.2 * seq, (0.1,) * 8, (0.0, 0.0, 0.0)), seq)
        _send_raw(rogue.bus, frames[:2] + [codec.CanFrame(frames[0].can_id, bytes(8))] + frames[2:])
        sent.append(seq)
    assert [r.seq for r in runtime.recv_all()] == sent
    assert runtime.recv(0.4) is None  # past the reassembly timeout: the last forged transfer expires
    assert runtime.stats.malformed == 10  # each forged transfer, once


# ---- authenticated links ----------------------------------------------------------------------
def test_a_key_or_a_key_file_turns_authentication_on_and_the_key_is_never_printed(links, tmp_path) -> None:
    from tests.support.keys import write_key_file

    key_file = write_key_file(tmp_path / "swarm.key", hex_digits=True)
    address = channel()
    by_file = links(address, robot_id=3, role="runtime", signing_key_file=key_file)
    by_bytes = links(address, robot_id=3, role="firmware", signing_key=bytes.fromhex(key_file.read_text()))
    assert by_file.authenticated and by_bytes.authenticated and not links(address, role="monitor").authenticated
    assert key_file.read_text().strip() not in repr(by_bytes.options)
    by_bytes.send(SENSOR)
    assert by_file.recv(1.0) == by_file.quantise(SENSOR)
    with pytest.raises(ConfigError, match="32 bytes"):
        open_link(channel(), robot_id=3, signing_key=b"short")
    with pytest.raises(ConfigError, match="auth_window_s"):
        open_link(channel(), robot_id=3, signing_key=bytes(32), auth_window_s=-1.0)


def test_an_authenticated_link_rejects_unauthenticated_and_foreign_key_records(links) -> None:
    address = channel()
    key = os.urandom(32)
    runtime = links(address, robot_id=3, role="runtime", signing_key=key)
    links(address, robot_id=3, role="firmware").send(SENSOR)  # no key
    links(address, robot_id=3, role="firmware", signing_key=os.urandom(32)).send(SENSOR)  # another key
    assert runtime.recv(0.3) is None
    assert runtime.stats.rejected == 2 and runtime.stats.received == 0
    links(address, robot_id=3, role="firmware", signing_key=key).send(SENSOR)
    assert runtime.recv(1.0) == runtime.quantise(SENSOR)


def test_an_unauthenticated_link_does_not_read_authenticated_records(links) -> None:
    address = channel()
    runtime = links(address, robot_id=3, role="runtime")
    links(address, robot_id=3, role="firmware", signing_key=os.urandom(32)).send(SENSOR)
    assert runtime.recv(0.3) is None
    assert runtime.stats.received == 0  # its filters pin the authenticated bit to 0


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_an_authenticated_link_rejects_replayed_frames(links, fd) -> None:
    address = channel()
    key = os.urandom(32)
    runtime = links(address, robot_id=3, role="runtime", signing_key=key, fd=fd)
    firmware = links(address, robot_id=3, role="firmware", signing_key=key, fd=fd)
    recorder = can.Bus(interface="virtual", channel=parse_can_address(address).channel)  # no filters: hears all
    try:
        firmware.send(SENSOR)
        assert runtime.recv(1.0) == runtime.quantise(SENSOR)
        captured = []
        while (message := recorder.recv(0.1)) is not None:
            captured.append(codec.CanFrame(message.arbitration_id, bytes(message.data), message.is_fd))
        assert captured and all(codec.CanHeader.from_id(f.can_id).authenticated for f in captured)
        _send_raw(recorder, captured)
    finally:
        recorder.shutdown()
    assert runtime.recv(0.3) is None
    assert runtime.stats.rejected == 1
    firmware.send(SENSOR)  # the genuine stream goes on
    assert runtime.recv(1.0) == runtime.quantise(SENSOR)

"""MAVLink 2 transport: record mapping, UDP/multicast/serial transports, loss and partial frames.

The shared behaviour of every link is in test_link_contract.py; this file checks what is
particular to MAVLink: the standard-message mapping (read back with pymavlink's stock
common dialect, as a ground station would), signs and units, addresses, partial frames.
Signing is in test_mavlink_signing.py.
"""

from __future__ import annotations

import errno
import math
import os
import select
import socket
import struct
import sys
import threading
import time
import types
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError, UnknownNameError
from runtime.links import LinkClosedError, LinkError, MalformedFrame, RejectedFrame, open_link
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_codec import MavlinkCodec, SequenceGap
from runtime.links.mavlink_mapping import COMPONENT_FIRMWARE, COMPONENT_RUNTIME, WHEEL_COMMAND_TYPE_MASK
from runtime.links.mavlink_framer import parse_message
from runtime.links.mavlink_signing import ReplayGuard, SigningConfig
from runtime.links.mavlink_link import ADDRESS_FORMS, parse_mavlink_address
from runtime.messages import Heartbeat, MessageError, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand
from runtime.links.locality import is_local_address
from runtime.protocol import MAVLINK_PEER_REPIN_SILENCE_S, interface_local_group, sil_radio_address
from tests.runtime.link_pairs_mavlink import make_udp_pair
from tests.support.fakes import FakeClock
from tests.support.network import ANY_INTERFACE, free_udp_port
from tests.support.wire import build_mavlink_frame, split_mavlink_frames

ROBOT = 3
INF = math.inf


def f32(x: float) -> float:
    return float(np.float32(x))


def stock_messages(datagram: bytes) -> list[Any]:
    """Decode with pymavlink's own common dialect (what MAVProxy/QGC-style tools would see)."""
    parser = common.MAVLink(None)
    return [m for f in split_mavlink_frames(datagram) for m in (parser.parse_buffer(f) or [])]


def frame_of(record_datagram: bytes, name: str) -> Any:
    return next(m for m in stock_messages(record_datagram) if m.get_type() == name)


SENSOR = SensorFrame(
    robot_id=ROBOT,
    seq=70_001,
    time_s=12.5,
    readings_m=(0.1234, INF, 0.0, 0.5, 0.047, 0.504, 0.506, 0.3),
    pose=(1.0, 2.0, 0.5),
    pose_valid=True,
    status=RobotStatus.OK,
)


@pytest.fixture
def udp():
    pair = make_udp_pair(None)
    yield pair
    pair.close()


# ---- mapping, read with the stock common dialect ----------------------------------------------
def test_sensor_frame_is_eight_distance_sensors_in_centimetres_with_nothing_seen_as_max_plus_one() -> None:
    datagram = MavlinkCodec("firmware", ROBOT).encode(SENSOR)
    sensors = [m for m in stock_messages(datagram) if m.get_type() == "DISTANCE_SENSOR"]
    assert [m.id for m in sensors] == list(range(8))
    assert [m.current_distance for m in sensors] == [12, 51, 0, 50, 5, 50, 51, 30]
    assert {(m.min_distance, m.max_distance, m.type) for m in sensors} == {(1, 50, common.MAV_DISTANCE_SENSOR_INFRARED)}
    assert {m.time_boot_ms for m in sensors} == {12_500}
    assert all(m.orientation == common.MAV_SENSOR_ROTATION_CUSTOM for m in sensors)
    # ps2 looks right: -1.5708 rad (ccw) in the contract = +1.5708 rad yaw about body FRD's z-down axis
    assert CONTRACT_V1.sensor_angles_rad[2] == -1.5708
    w, x, y, z = sensors[2].quaternion
    assert (w, x, y, z) == pytest.approx((math.cos(0.7854), 0.0, 0.0, math.sin(0.7854)), abs=1e-6)


def test_pose_goes_out_in_ned_and_yaw_clockwise() -> None:
    datagram = MavlinkCodec("firmware", ROBOT).encode(SENSOR)  # pose x=1, y=2 (left), yaw=+0.5 (ccw)
    pos = frame_of(datagram, "LOCAL_POSITION_NED")
    att = frame_of(datagram, "ATTITUDE")
    assert (pos.x, pos.y, pos.z) == (1.0, -2.0, 0.0)
    assert att.yaw == -0.5
    marker = [m for m in stock_messages(datagram)][-1]
    assert marker.get_type().startswith("UNKNOWN_44100"), "the end marker is the dialect's SWARM_SENSOR_FRAME"


@pytest.mark.parametrize("frame, number", [(None, common.MAV_FRAME_BODY_NED), ("body_ned", 8), ("body_frd", 12)])
def test_wheel_command_is_a_body_velocity_target_with_clockwise_yaw_rate(frame, number) -> None:
    """BODY_NED by default: the body frame ArduPilot Rover (1, 7, 8, 9) and PX4 (1, 8) both accept."""
    cmd = WheelCommand(ROBOT, seq=70_001, linear_mps=0.04, angular_radps=1.0, action=3)  # rotate ccw
    msg = frame_of(MavlinkCodec("runtime", ROBOT, velocity_frame=frame).encode(cmd), "SET_POSITION_TARGET_LOCAL_NED")
    assert msg.coordinate_frame == number
    assert msg.type_mask == WHEEL_COMMAND_TYPE_MASK == 0x5C7  # position, acceleration, yaw ignored
    assert (msg.target_system, msg.target_component) == (ROBOT, COMPONENT_FIRMWARE)
    assert msg.vx == f32(0.04) and msg.vy == 0.0 and msg.yaw_rate == -1.0
    assert (msg.x, msg.y, msg.z) == (4.0, 1.0, 70_001 - 65_536)  # action + 1, seq >> 16, seq & 0xffff


def test_heartbeat_maps_role_status_and_seq() -> None:
    """The firmware's is a vehicle heartbeat (fixed mode, no counter); runtime and bridge carry the seq."""
    hb = Heartbeat(ROBOT, 77, Role.FIRMWARE, RobotStatus.FAULT)
    firmware = frame_of(MavlinkCodec("firmware", ROBOT).encode(hb), "HEARTBEAT")
    assert (firmware.type, firmware.autopilot) == (common.MAV_TYPE_GROUND_ROVER, common.MAV_AUTOPILOT_GENERIC)
    assert (firmware.system_status, firmware.custom_mode) == (common.MAV_STATE_EMERGENCY, 15)  # Rover's GUIDED
    assert firmware.base_mode == common.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | common.MAV_MODE_FLAG_GUIDED_ENABLED
    assert firmware.get_srcSystem() == ROBOT and firmware.get_srcComponent() == COMPONENT_FIRMWARE
    driving = frame_of(MavlinkCodec("firmware", ROBOT).encode(Heartbeat(ROBOT, 78, Role.FIRMWARE)), "HEARTBEAT")
    assert driving.custom_mode == 15 and driving.base_mode & common.MAV_MODE_FLAG_SAFETY_ARMED  # armed while OK
    assert driving.system_status == common.MAV_STATE_ACTIVE
    assert MavlinkCodec("runtime", ROBOT).decode(MavlinkCodec("firmware", ROBOT).encode(hb)) == hb  # seq after the fields
    runtime = frame_of(MavlinkCodec("runtime", ROBOT).encode(Heartbeat(ROBOT, 1, Role.RUNTIME)), "HEARTBEAT")
    assert (runtime.type, runtime.autopilot) == (common.MAV_TYPE_ONBOARD_CONTROLLER, common.MAV_AUTOPILOT_INVALID)
    assert runtime.system_status == common.MAV_STATE_ACTIVE and runtime.get_srcComponent() == COMPONENT_RUNTIME
    assert runtime.custom_mode == 1
    marker = frame_of(MavlinkCodec("bridge").encode(Heartbeat(ROBOT, 41, Role.BRIDGE)), "HEARTBEAT")
    assert (marker.type, marker.custom_mode, marker.get_srcComponent()) == (common.MAV_TYPE_GCS, 41, 240)


def test_a_bridge_speaks_for_the_firmware_it_plays_as_the_firmware_component() -> None:
    """SensorFrames and firmware heartbeats from a bridge link: component 1; its relays and markers: 240."""
    bridge = MavlinkCodec("bridge", ROBOT)

    def components(datagram: bytes) -> list[int]:
        return [frame[6] for frame in split_mavlink_frames(datagram)]  # the header's component id

    assert components(bridge.encode(SENSOR)) == [COMPONENT_FIRMWARE] * 11
    assert components(bridge.encode(Heartbeat(ROBOT, 3, Role.FIRMWARE))) == [COMPONENT_FIRMWARE]
    state = NeighbourState(4, 2, 0.4, (0.1, 0.2, 0.3), (INF,) * 8)
    assert components(bridge.encode(state)) == [240]
    assert components(bridge.encode(Heartbeat(ROBOT, 3, Role.BRIDGE))) == [240]
    runtime = MavlinkCodec("runtime", ROBOT)
    items = runtime.feed(bridge.encode(SENSOR) + bridge.encode(Heartbeat(ROBOT, 4, Role.BRIDGE)))
    assert items == [runtime.quantise(SENSOR), Heartbeat(ROBOT, 4, Role.BRIDGE)]  # no sequence gap either


def test_the_protocol_identity_constants_are_common_xmls() -> None:
    from runtime import protocol

    assert (protocol.MAVLINK_COMPONENT_FIRMWARE, protocol.MAVLINK_COMPONENT_RUNTIME) == (
        common.MAV_COMP_ID_AUTOPILOT1, common.MAV_COMP_ID_ONBOARD_COMPUTER)
    assert (protocol.MAVLINK_COMPONENT_NEIGHBOUR, protocol.MAVLINK_COMPONENT_BRIDGE, protocol.MAVLINK_COMPONENT_TESTER) == (
        common.MAV_COMP_ID_ONBOARD_COMPUTER2, common.MAV_COMP_ID_UDP_BRIDGE, common.MAV_COMP_ID_MISSIONPLANNER)
    assert (protocol.MAVLINK_FIRMWARE_TYPE, protocol.MAVLINK_RUNTIME_TYPE, protocol.MAVLINK_BRIDGE_TYPE) == (
        common.MAV_TYPE_GROUND_ROVER, common.MAV_TYPE_ONBOARD_CONTROLLER, common.MAV_TYPE_GCS)
    assert (protocol.MAVLINK_FIRMWARE_AUTOPILOT, protocol.MAVLINK_NOT_AN_AUTOPILOT) == (
        common.MAV_AUTOPILOT_GENERIC, common.MAV_AUTOPILOT_INVALID)
    assert protocol.MAVLINK_FIRMWARE_BASE_MODE == common.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | common.MAV_MODE_FLAG_GUIDED_ENABLED
    assert protocol.MAVLINK_FIRMWARE_ARMED_FLAG == common.MAV_MODE_FLAG_SAFETY_ARMED
    from pymavlink import mavutil

    assert mavutil.mode_mapping_bynumber(common.MAV_TYPE_GROUND_ROVER)[protocol.MAVLINK_FIRMWARE_CUSTOM_MODE] == "GUIDED"
    assert protocol.MAVLINK_VELOCITY_FRAMES == {
        "body_ned": common.MAV_FRAME_BODY_NED, "body_frd": common.MAV_FRAME_BODY_FRD, "local_ned": common.MAV_FRAME_LOCAL_NED}
    assert protocol.MAVLINK_BODY_VELOCITY_FRAMES == (
        common.MAV_FRAME_BODY_NED, common.MAV_FRAME_BODY_OFFSET_NED, common.MAV_FRAME_BODY_FRD)
    assert protocol.MAVLINK_WORLD_VELOCITY_FRAMES == (common.MAV_FRAME_LOCAL_NED, common.MAV_FRAME_LOCAL_OFFSET_NED)


def test_decoded_signs_follow_the_contract_frame() -> None:
    fw, rt = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT)
    got = rt.decode(fw.encode(SENSOR))
    assert got is not None and got.pose == (1.0, 2.0, 0.5)
    cmd = fw.decode(rt.encode(WheelCommand(ROBOT, 1, 0.0, -1.0, action=4)))  # rotate cw
    assert cmd is not None and cmd.angular_radps == -1.0 and cmd.action == 4


def test_the_generated_dialect_matches_swarm_xml_and_the_installed_common_dialect() -> None:
    """A stale swarm.py (swarm.xml edited, scripts/gen_mavlink_dialect.py not run) fails here."""
    assert dialect.WIRE_PROTOCOL_VERSION == "2.0"
    xml = ElementTree.parse(Path(dialect.__file__).with_name("swarm.xml"))
    messages = xml.getroot().find("messages")
    assert messages is not None
    for message in messages.findall("message"):
        generated = dialect.mavlink_map[int(message.get("id"))]
        assert generated.msgname == message.get("name")
        assert generated.fieldnames == [f.get("name") for f in message.findall("field")]
    for msg_id in (0, 30, 32, 84, 132):  # the standard messages used: wire-compatible with stock tools
        assert dialect.mavlink_map[msg_id].crc_extra == common.mavlink_map[msg_id].crc_extra


def _crc_valid_frame(msgid: int, payload: bytes) -> bytes:
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 7, ROBOT, 1, msgid & 0xFFFF, msgid >> 16)
    crc = dialect.x25crc(header[1:] + payload)
    crc.accumulate(bytes((dialect.mavlink_map[msgid].crc_extra,)))
    return header + payload + struct.pack("<H", crc.crc)


def test_parse_message_reads_every_dialect_message_as_pymavlinks_own_parser_does() -> None:
    """The codec unpacks fields itself (the framer checked the CRC); pymavlink's parser is the reference."""
    rng = np.random.default_rng(5)
    for msgid, msgtype in sorted(dialect.mavlink_map.items()):
        for length in (1, msgtype.unpacker.size // 2 + 1, msgtype.unpacker.size, 255):
            frame = _crc_valid_frame(msgid, bytes(rng.integers(0, 256, length, dtype=np.uint8)))
            reference = dialect.MAVLink(None).parse_buffer(frame)[0]
            ours = parse_message(frame)
            assert type(ours) is type(reference), (msgtype.msgname, length)
            # repr: NaN fields compare equal, and lists, strings and floats must match exactly
            assert [repr(getattr(ours, f)) for f in msgtype.fieldnames] == [
                repr(getattr(reference, f)) for f in msgtype.fieldnames
            ], (msgtype.msgname, length)


def test_the_crc_is_checked_by_the_codec_whatever_pymavlinks_mav_ignore_crc_says(monkeypatch) -> None:
    monkeypatch.setattr(dialect, "MAVLINK_IGNORE_CRC", 1)  # what MAV_IGNORE_CRC=1 in the environment sets
    good = MavlinkCodec("firmware", ROBOT).encode(Heartbeat(ROBOT, 1, Role.FIRMWARE))
    bad = bytearray(good)
    bad[-1] ^= 0x01  # the CRC's high byte
    runtime = MavlinkCodec("runtime", ROBOT)
    items = runtime.feed(bytes(bad))
    assert len(items) == 1 and isinstance(items[0], MalformedFrame)
    assert runtime.feed(good) == [Heartbeat(ROBOT, 1, Role.FIRMWARE)]


# ---- round trips ------------------------------------------------------------------------------
def test_every_record_round_trips_over_udp(udp) -> None:
    fw, rt = udp.firmware, udp.runtime
    pose = (0.123456789, -1.5, 2.9)
    fw.send(SensorFrame(ROBOT, 5, 1.2345, SENSOR.readings_m, pose, pose_valid=False, status=RobotStatus.BOOTING))
    frame = rt.recv(2.0)
    assert isinstance(frame, SensorFrame)
    assert frame.pose == tuple(f32(p) for p in pose), "pose must be float32-exact"
    assert frame.readings_m == (0.12, INF, 0.0, 0.5, 0.05, 0.5, INF, 0.3)
    assert (frame.seq, frame.time_s, frame.pose_valid, frame.status) == (5, 1.234, False, RobotStatus.BOOTING)
    rt.send(WheelCommand(ROBOT, 2**32 - 1, -0.04, 0.45678, action=-1))
    assert fw.recv(2.0) == WheelCommand(ROBOT, 2**32 - 1, f32(-0.04), f32(0.45678), action=-1)
    fw.send(Heartbeat(ROBOT, 9, Role.FIRMWARE, RobotStatus.STOPPED_BY_TIMEOUT))
    assert rt.recv(2.0) == Heartbeat(ROBOT, 9, Role.FIRMWARE, RobotStatus.STOPPED_BY_TIMEOUT)
    rt.send(Heartbeat(ROBOT, 10, Role.RUNTIME))
    assert fw.recv(2.0) == Heartbeat(ROBOT, 10, Role.RUNTIME)
    assert rt.stats.dropped == fw.stats.dropped == 0


def test_neighbour_states_round_trip_over_udp() -> None:
    listener = open_link("mavlink:udpin:127.0.0.1:0", robot_id=4, role="neighbour")
    talker = open_link(f"mavlink:udpout:127.0.0.1:{listener.local_address[1]}", robot_id=ROBOT, role="neighbour")
    try:
        readings = (INF, 0.08, 0.0123, 0.49, INF, 0.11, 0.3333, 0.05)
        state = NeighbourState(ROBOT, 11, 3.2, (-0.25, 0.7071067811865476, -3.1), readings)
        talker.send(state)
        got = listener.recv(2.0)
        assert got == talker.quantise(state)
        assert got.pose == tuple(f32(p) for p in state.pose) and got.readings_m[:4] == (INF, 0.08, 0.01, 0.49)
        listener.send(NeighbourState(4, 1, 0.5, (0.0, 0.0, 0.0), (INF,) * 8))
        assert talker.recv(2.0) == NeighbourState(4, 1, 0.5, (0.0, 0.0, 0.0), (INF,) * 8)
    finally:
        talker.close()
        listener.close()


@pytest.mark.parametrize("group, interface", [
    (None, None),  # the SIL radio's IPv6 interface-local group: never leaves the host
    ("239.255.{}.77", "127.0.0.1"),  # an IPv4 group, sent over the loopback interface
], ids=["ipv6-interface-local", "ipv4-on-loopback"])
def test_multicast_links_hear_each_other_but_not_themselves(group, interface) -> None:
    if group is None:
        address = sil_radio_address(free_udp_port(ANY_INTERFACE), interface_local_group(os.getpid()))
    else:
        address = f"mavlink:mcast:{group.format(os.getpid() % 250 + 1)}:{free_udp_port()}"
    a = open_link(address, robot_id=ROBOT, role="neighbour", interface=interface)
    b = open_link(address, robot_id=4, role="neighbour", interface=interface)
    try:
        a.send(NeighbourState(ROBOT, 1, 1.0, (1.0, 2.0, 3.0), (0.1,) * 8))
        assert b.recv(2.0) == NeighbourState(ROBOT, 1, 1.0, (1.0, 2.0, 3.0), (0.1,) * 8)
        b.send(NeighbourState(4, 2, 1.0, (-1.0, 0.5, 0.0), (INF,) * 8))
        assert a.recv(2.0) == NeighbourState(4, 2, 1.0, (-1.0, 0.5, 0.0), (INF,) * 8)
        assert a.recv(0.1) is None and b.recv(0.1) is None
        assert a.counters.echoes == 1 and b.counters.echoes == 1
    finally:
        a.close()
        b.close()


def test_an_interface_local_group_hears_only_its_own_group_and_names_a_bad_one() -> None:
    port = free_udp_port(ANY_INTERFACE)
    mine = open_link(sil_radio_address(port, interface_local_group(1)), robot_id=ROBOT, role="neighbour")
    other = open_link(sil_radio_address(port, interface_local_group(2)), robot_id=4, role="neighbour")
    try:
        other.send(NeighbourState(4, 2, 1.0, (-1.0, 0.5, 0.0), (INF,) * 8))
        assert mine.recv(0.3) is None  # same port, another group: another radio
    finally:
        mine.close()
        other.close()
    with pytest.raises(LinkError, match="::1 is not a multicast group"):
        open_link(f"mavlink:mcast:[::1]:{port}", robot_id=ROBOT, role="neighbour")
    assert is_local_address(sil_radio_address(port)) and not is_local_address(f"mavlink:mcast:[ff15::1]:{port}")


def test_broadcast_links_hear_each_other() -> None:
    address = f"mavlink:udpbcast:127.255.255.255:{free_udp_port()}"
    a = open_link(address, robot_id=ROBOT, role="neighbour")
    b = open_link(address, robot_id=4, role="neighbour")
    try:
        a.send(NeighbourState(ROBOT, 1, 1.0, (1.0, 2.0, 3.0), (0.1,) * 8))
        assert b.recv(2.0) == NeighbourState(ROBOT, 1, 1.0, (1.0, 2.0, 3.0), (0.1,) * 8)
        assert a.recv(0.1) is None and a.counters.echoes == 1
    finally:
        a.close()
        b.close()


@settings(max_examples=150, deadline=None)
@given(
    seq=st.integers(0, 2**32 - 1),
    time_ms=st.integers(0, 2**32 - 1),
    readings=st.lists(st.one_of(st.floats(0.0, 0.8), st.just(INF)), min_size=8, max_size=8),
    pose=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(-12.0, 12.0)),
    v=st.floats(-1.0, 1.0),
    w=st.floats(-20.0, 20.0),
    action=st.integers(-1, 127),
)
def test_quantise_predicts_exactly_what_the_receiver_decodes(seq, time_ms, readings, pose, v, w, action) -> None:
    fw, rt, nb = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT), MavlinkCodec("neighbour", 4)
    frame = SensorFrame(ROBOT, seq, time_ms / 1000.0, tuple(readings), pose, status=RobotStatus.FAULT)
    assert rt.decode(fw.encode(frame)) == fw.quantise(frame)
    cmd = WheelCommand(ROBOT, seq, v, w, action)
    assert fw.decode(rt.encode(cmd)) == rt.quantise(cmd)
    state = NeighbourState(ROBOT, seq, time_ms / 1000.0, pose, tuple(readings))
    assert nb.decode(rt.encode(state)) == rt.quantise(state)


# ---- completeness and loss -----------------------------------------------------------------------
def test_a_sensor_frame_with_missing_distance_sensors_is_not_delivered(udp) -> None:
    injector = MavlinkCodec("firmware", ROBOT)  # same robot, same firmware component, its own header seqs
    frames = split_mavlink_frames(injector.encode(SENSOR))
    assert len(frames) == 11
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(b"".join(frames[:2] + frames[4:]), udp.runtime.local_address)  # ps2 and ps3 missing
        assert udp.runtime.recv(0.3) is None
        assert udp.runtime.counters.incomplete == 1
        raw.sendto(injector.encode(SENSOR), udp.runtime.local_address)
        assert udp.runtime.recv(2.0) == injector.quantise(SENSOR)


def test_a_sensor_frame_without_its_end_marker_is_not_delivered() -> None:
    fw, rt = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT)
    frames = split_mavlink_frames(fw.encode(SENSOR))
    assert rt.decode(b"".join(frames[:-1])) is None
    second = fw.encode(SensorFrame(ROBOT, 8, 13.0, (0.2,) * 8, (0.0, 0.0, 0.0)))
    assert rt.feed(second)[-1] == SensorFrame(ROBOT, 8, 13.0, (0.2,) * 8, (0.0, 0.0, 0.0))
    assert rt.counters.incomplete == 1


def test_header_sequence_gaps_are_counted_per_sender_and_duplicates_are_not(udp) -> None:
    fw, rt = udp.firmware, udp.runtime
    fw.simulate_loss()
    fw.send(Heartbeat(ROBOT, 1, Role.FIRMWARE))  # lost: one frame
    fw.send(Heartbeat(ROBOT, 2, Role.FIRMWARE))
    assert rt.recv(2.0) == Heartbeat(ROBOT, 2, Role.FIRMWARE)
    assert rt.stats.dropped == 1
    fw.simulate_loss()
    fw.send(SENSOR)  # lost: 11 frames
    fw.send(Heartbeat(ROBOT, 3, Role.FIRMWARE))
    assert rt.recv(2.0) == Heartbeat(ROBOT, 3, Role.FIRMWARE)
    assert rt.stats.dropped == 12
    codec = MavlinkCodec("runtime", ROBOT)
    datagram = MavlinkCodec("firmware", ROBOT).encode(Heartbeat(ROBOT, 4, Role.FIRMWARE))
    codec.feed(datagram)
    assert not any(isinstance(i, SequenceGap) for i in codec.feed(datagram)), "a duplicate is no loss"


def test_a_corrupted_frame_is_malformed_and_does_not_become_a_record() -> None:
    fw, rt = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT)
    good = fw.encode(Heartbeat(ROBOT, 1, Role.FIRMWARE))
    for bit in range(len(good) * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        items = rt.feed(bytes(bad))
        assert items and all(isinstance(i, (MalformedFrame, SequenceGap)) for i in items), (bit, items)
    assert rt.counters.internal_errors == 0


def test_a_false_frame_start_in_a_datagram_does_not_hide_the_frame_behind_it() -> None:
    fw, rt = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT)
    junk = b"\xfd\xf0\x00junk claiming 240 bytes"
    items = rt.feed(junk + fw.encode(Heartbeat(ROBOT, 1, Role.FIRMWARE)))
    assert len(items) == 2 and isinstance(items[0], MalformedFrame)
    assert items[1] == Heartbeat(ROBOT, 1, Role.FIRMWARE)


# ---- roles and destinations ----------------------------------------------------------------------
def test_firmware_rejects_wheel_commands_for_another_robot() -> None:
    firmware = MavlinkCodec("firmware", ROBOT)
    with pytest.raises(RejectedFrame, match="robot 4"):
        firmware.decode(MavlinkCodec("runtime", 4).encode(WheelCommand(4, 1, 0.0, 0.0)))
    assert firmware.decode(MavlinkCodec("runtime", ROBOT).encode(WheelCommand(ROBOT, 1, 0.0, 0.0))) is not None


def test_records_a_role_does_not_take_are_ignored_not_errors() -> None:
    runtime = MavlinkCodec("runtime", ROBOT)
    assert runtime.feed(MavlinkCodec("runtime", 4).encode(WheelCommand(4, 1, 0.0, 0.0))) == []
    assert runtime.feed(MavlinkCodec("firmware", 5).encode(SensorFrame(5, 1, 1.0, (INF,) * 8, (0, 0, 0)))) == []
    assert runtime.counters.ignored == 2


def test_a_link_refuses_to_send_another_robots_record(udp) -> None:
    with pytest.raises(MessageError, match="robot 3"):
        udp.firmware.send(SensorFrame(9, 1, 1.0, (INF,) * 8, (0.0, 0.0, 0.0)))


def test_times_outside_the_uint32_millisecond_range_cannot_be_sent() -> None:
    with pytest.raises(MessageError, match="uint32 ms"):
        MavlinkCodec("firmware", ROBOT).encode(SensorFrame(ROBOT, 1, -1.0, (INF,) * 8, (0.0, 0.0, 0.0)))


# ---- addresses and transports ---------------------------------------------------------------
def test_a_port_in_use_is_a_clear_link_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        address = f"mavlink:udpin:127.0.0.1:{port}"
        with pytest.raises(LinkError) as info:
            open_link(address, robot_id=ROBOT)
    assert str(info.value) == f"{address}: port {port} is already in use"


def test_an_unknown_address_form_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownNameError) as info:
        open_link("mavlink:quic:127.0.0.1:5760", robot_id=ROBOT)  # tcp is a form now (mavlink_tcp)
    for form in ADDRESS_FORMS:
        assert form in str(info.value)
    with pytest.raises(ConfigError, match="port"):
        parse_mavlink_address("mavlink:udpin:127.0.0.1:http")
    with pytest.raises(ConfigError, match="65535"):
        parse_mavlink_address("mavlink:udpout:127.0.0.1:70000")
    assert parse_mavlink_address("mavlink:serial:/dev/ttyAMA0:115200").port == 115200
    assert parse_mavlink_address("mavlink:udpout:[::1]:14550").host == "::1"


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="needs robot_id"):
        open_link("mavlink:udpin:127.0.0.1:0", role="runtime")
    with pytest.raises(ConfigError, match="role must be one of: runtime, firmware, bridge, neighbour"):
        open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="pilot")
    with pytest.raises(ConfigError, match=r"unknown MAVLink link option\(s\) fd; valid: robot_id, role"):
        open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, fd=True)


def test_the_role_is_the_one_role_vocabulary_by_member_or_label_without_monitor() -> None:
    assert MavlinkCodec("neighbour", 4).role is Role.NEIGHBOUR
    assert MavlinkCodec(Role.FIRMWARE, ROBOT).component_id == COMPONENT_FIRMWARE
    assert MavlinkCodec(Role.BRIDGE).robot_id is None
    with pytest.raises(ConfigError, match=r"role must be one of: runtime, firmware, bridge, neighbour; got 'monitor'"):
        MavlinkCodec("monitor", ROBOT)
    with pytest.raises(ConfigError, match="role must be one of"):
        MavlinkCodec(Role.MONITOR, ROBOT)
    link = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role=Role.RUNTIME)
    try:
        assert link.role is Role.RUNTIME
    finally:
        link.close()


def test_closing_a_link_wakes_a_receiver_blocked_without_timeout() -> None:
    link = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT)
    closer = threading.Timer(0.1, link.close)
    closer.start()
    try:
        with pytest.raises(LinkClosedError):
            link.recv(None)
    finally:
        closer.join()


def test_udpin_sends_nothing_before_it_heard_a_peer_and_ignores_junk_senders() -> None:
    link = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="runtime")
    try:
        link.send(Heartbeat(ROBOT, 1, Role.RUNTIME))
        assert link.stats.dropped == 1 and link.stats.sent == 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(b"\xfd\x09junk that is not a frame", link.local_address)
            assert link.recv(0.2) is None
        assert link.stats.malformed == 1 and link.peer is None
    finally:
        link.close()


def test_serial_without_pyserial_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial -> ImportError
    with pytest.raises(LinkError, match="pip install pyserial"):
        open_link("mavlink:serial:/dev/ttyUSB0:115200", robot_id=ROBOT, role="runtime")


class _PtySerial:
    """The slice of pyserial's Serial the link uses, over a pseudo-terminal (pyserial is not installed)."""

    def __init__(self, port: str, baudrate: int, timeout: float | None = None) -> None:
        import tty

        self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.baudrate = baudrate
        self.timeout = timeout

    @property
    def in_waiting(self) -> int:
        import fcntl
        import termios

        return struct.unpack("i", fcntl.ioctl(self.fd, termios.FIONREAD, b"\0\0\0\0"))[0]

    def read(self, size: int = 1) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], self.timeout)
        return os.read(self.fd, size) if ready else b""

    def write(self, data: bytes) -> int:
        return os.write(self.fd, data)

    def close(self) -> None:
        os.close(self.fd)


@pytest.mark.parametrize("chunk", [1, 5, 37, 10_000])
def test_a_stream_counts_one_run_of_line_noise_once_however_the_reads_split_it(chunk: int) -> None:
    # the noise ends in a false start byte (0xFD) whose "length" is the real frame's own 0xFD
    firmware = MavlinkCodec("firmware", ROBOT, framing="stream")
    runtime = MavlinkCodec("runtime", ROBOT, framing="stream")
    data = b"\x00noise\xfd" + firmware.encode(SENSOR) + firmware.encode(Heartbeat(ROBOT, 2, Role.FIRMWARE))
    out = [item for k in range(0, len(data), chunk) for item in runtime.feed(data[k : k + chunk])]
    malformed = [o for o in out if isinstance(o, MalformedFrame)]
    records = [o for o in out if isinstance(o, (SensorFrame, Heartbeat))]
    assert len(malformed) == 1 and "7 bytes" in str(malformed[0])
    assert records == [firmware.quantise(SENSOR), Heartbeat(ROBOT, 2, Role.FIRMWARE)]


def test_a_stream_of_pure_noise_keeps_a_bounded_buffer() -> None:
    runtime = MavlinkCodec("runtime", ROBOT, framing="stream")
    rng = np.random.default_rng(3)
    noise = bytes(rng.integers(0, 256, 200_000, dtype=np.uint8))
    out = [item for k in range(0, len(noise), 64) for item in runtime.feed(noise[k : k + 64])]
    assert out and all(isinstance(o, MalformedFrame) for o in out)
    assert runtime.framer.buffered <= 2 * 280 + 64


def test_serial_links_reassemble_frames_split_across_reads_and_skip_line_noise(monkeypatch: pytest.MonkeyPatch) -> None:
    pty = pytest.importorskip("pty", reason="needs POSIX pseudo-terminals")
    tty = pytest.importorskip("tty")
    monkeypatch.setitem(sys.modules, "serial", types.SimpleNamespace(Serial=_PtySerial))
    master, slave = pty.openpty()
    tty.setraw(master)
    link = open_link(f"mavlink:serial:{os.ttyname(slave)}:115200", robot_id=ROBOT, role="runtime")
    try:
        firmware = MavlinkCodec("firmware", ROBOT, framing="stream")
        data = b"\x00noise\xfd" + firmware.encode(SENSOR) + firmware.encode(Heartbeat(ROBOT, 2, Role.FIRMWARE))
        for k in range(0, len(data), 37):  # odd-sized chunks: frames straddle reads
            os.write(master, data[k : k + 37])
        assert link.recv(2.0) == firmware.quantise(SENSOR)
        assert link.recv(2.0) == Heartbeat(ROBOT, 2, Role.FIRMWARE)
        assert link.stats.malformed == 1  # the noise, once
        link.send(WheelCommand(ROBOT, 5, 0.04, 0.0, action=1))
        chunks = b""
        while len(chunks) < 10 or len(chunks) < 12 + chunks[1]:
            ready, _, _ = select.select([master], [], [], 2.0)
            assert ready, "the WheelCommand never reached the serial line"
            chunks += os.read(master, 512)
        assert firmware.decode(chunks) == link.quantise(WheelCommand(ROBOT, 5, 0.04, 0.0, action=1))
    finally:
        link.close()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError as exc:
                assert exc.errno == errno.EBADF


# ---- peers: udpout hears only its peer, udpin pins the peer it answers ------------------------------
def _raw_send(datagram: bytes, target: tuple) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(datagram, target)


def test_udpout_hears_only_its_peer_address() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(("127.0.0.1", 0))
        link = open_link(f"mavlink:udpout:127.0.0.1:{peer.getsockname()[1]}", robot_id=ROBOT, role="runtime")
        try:
            firmware = MavlinkCodec("firmware", ROBOT)
            _raw_send(firmware.encode(SENSOR), link.local_address)  # a rogue: another address
            assert link.recv(0.3) is None
            assert link.stats.as_dict() == {k: 0 for k in link.stats.as_dict()}, "the kernel dropped it unread"
            peer.sendto(firmware.encode(SENSOR), link.local_address)
            assert link.recv(2.0) == firmware.quantise(SENSOR)
        finally:
            link.close()


def test_udpout_to_a_peer_not_listening_yet_loses_nothing_once_it_listens() -> None:
    port = free_udp_port()
    link = open_link(f"mavlink:udpout:127.0.0.1:{port}", robot_id=ROBOT, role="runtime")
    try:
        link.send(Heartbeat(ROBOT, 1, Role.RUNTIME))  # nobody there: an ICMP port-unreachable comes back
        assert link.recv(0.1) is None  # ... and is no error
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            peer.bind(("127.0.0.1", port))
            peer.settimeout(2.0)
            link.send(Heartbeat(ROBOT, 2, Role.RUNTIME))  # the pending refusal must not swallow it
            assert MavlinkCodec("firmware", ROBOT).decode(peer.recv(4096)) == Heartbeat(ROBOT, 2, Role.RUNTIME)
        assert link.stats.sent == 2 and link.stats.dropped == 0
    finally:
        link.close()


def test_udpin_does_not_follow_another_address_while_its_peer_talks(udp) -> None:
    genuine = udp.runtime.peer
    rogue = MavlinkCodec("firmware", ROBOT)  # a valid frame with the robot's id and the firmware's component
    for seq in range(3):
        _raw_send(rogue.encode(Heartbeat(ROBOT, seq, Role.FIRMWARE)), udp.runtime.local_address)
        udp.firmware.send(Heartbeat(ROBOT, 100 + seq, Role.FIRMWARE))  # the pinned peer keeps talking
        while udp.runtime.recv(0.2) is not None:
            pass
    assert udp.runtime.peer == genuine
    assert udp.runtime.peer_moves_refused == 3
    udp.runtime.send(WheelCommand(ROBOT, 1, 0.04, 0.0, action=1))
    assert udp.firmware.recv(2.0) == udp.runtime.quantise(WheelCommand(ROBOT, 1, 0.04, 0.0, action=1))


@pytest.mark.parametrize(
    ("role", "robot_id", "pins", "does_not_pin"),
    [
        ("runtime", ROBOT, [(ROBOT, 1)], [(ROBOT, 191), (ROBOT, 192), (ROBOT, 240), (4, 1)]),
        ("firmware", ROBOT, [(ROBOT, 191)], [(ROBOT, 1), (ROBOT, 192), (ROBOT, 240), (4, 191)]),
        ("bridge", ROBOT, [(ROBOT, 191)], [(ROBOT, 192), (ROBOT, 1), (4, 191), (ROBOT, 190)]),
        ("bridge", None, [(ROBOT, 191), (4, 191)], [(ROBOT, 192), (ROBOT, 1), (ROBOT, 240)]),
        ("neighbour", ROBOT, [(4, 192)], [(ROBOT, 192), (4, 191), (4, 1)]),
    ],
)
def test_udpin_learns_its_reply_address_only_from_the_peer_its_role_talks_to(role, robot_id, pins, does_not_pin) -> None:
    for sysid, compid in pins + does_not_pin:
        link = open_link("mavlink:udpin:127.0.0.1:0", robot_id=robot_id, role=role)
        try:
            # SYSTEM_TIME: no record, so only the peer rule decides
            _raw_send(build_mavlink_frame(dialect.MAVLINK_MSG_ID_SYSTEM_TIME, bytes(12), sysid, compid), link.local_address)
            link.recv(0.2)
            assert (link.peer is not None) == ((sysid, compid) in pins), (role, robot_id, sysid, compid)
        finally:
            link.close()


def test_a_restarted_peer_re_pins_only_after_the_pinned_one_fell_silent(udp) -> None:
    assert udp.runtime.peer_pin.silence_s == MAVLINK_PEER_REPIN_SILENCE_S
    udp.runtime.peer_pin.silence_s = 0.3  # the rule, on a short clock
    genuine = udp.runtime.peer
    restarted = open_link(f"mavlink:udpout:127.0.0.1:{udp.runtime.local_address[1]}", robot_id=ROBOT, role="firmware")
    other = MavlinkCodec("firmware", 4)  # another robot's firmware: never this link's peer
    try:
        udp.firmware.send(Heartbeat(ROBOT, 1, Role.FIRMWARE))
        restarted.send(Heartbeat(ROBOT, 1, Role.FIRMWARE))  # the pinned peer spoke just now
        while udp.runtime.recv(0.1) is not None:
            pass
        assert udp.runtime.peer == genuine and udp.runtime.peer_moves_refused == 1
        time.sleep(0.4)  # the pinned peer stays silent longer than the re-pin time
        _raw_send(other.encode(Heartbeat(4, 1, Role.FIRMWARE)), udp.runtime.local_address)
        udp.runtime.recv(0.1)
        assert udp.runtime.peer == genuine, "a frame that would not pin does not re-pin either"
        restarted.send(Heartbeat(ROBOT, 2, Role.FIRMWARE))
        while udp.runtime.recv(0.1) is not None:
            pass
        assert udp.runtime.peer == restarted.local_address, "the restarted peer took the pin over"
        udp.runtime.send(Heartbeat(ROBOT, 3, Role.RUNTIME))
        assert restarted.recv(2.0) == Heartbeat(ROBOT, 3, Role.RUNTIME)
    finally:
        restarted.close()


def test_with_signing_a_replayed_neighbour_state_does_not_move_a_bridge_links_reply_address() -> None:
    """The frames of a robot's neighbour channel, heard on the radio, replayed to the bridge's port for that robot."""
    key = bytes(range(32))
    bridge = open_link("mavlink:udpin:127.0.0.1:0", role="bridge", robot_id=ROBOT, signing_key=key,
                       replay_guard=ReplayGuard())
    runtime = open_link(f"mavlink:udpout:127.0.0.1:{bridge.local_address[1]}", robot_id=ROBOT, role="runtime",
                        signing_key=key, replay_guard=ReplayGuard())
    radio = MavlinkCodec("neighbour", ROBOT, signing=SigningConfig(key))  # the robot's neighbour channel
    try:
        captured = radio.encode(NeighbourState(ROBOT, 1, 1.0, (0.0, 0.0, 0.0), (INF,) * 8))
        _raw_send(captured, bridge.local_address)  # before the runtime spoke: it must not pin either
        assert bridge.recv(0.3) is not None and bridge.peer is None
        runtime.send(Heartbeat(ROBOT, 1, Role.RUNTIME))
        assert bridge.recv(2.0) == Heartbeat(ROBOT, 1, Role.RUNTIME)
        pinned = bridge.peer
        _raw_send(radio.encode(NeighbourState(ROBOT, 2, 1.2, (0.0, 0.0, 0.0), (INF,) * 8)), bridge.local_address)
        bridge.recv(0.3)
        assert bridge.peer == pinned and bridge.peer_identity == (ROBOT, COMPONENT_RUNTIME)
    finally:
        runtime.close()
        bridge.close()


# ---- parse limits: no datagram costs more than a few valid frames ------------------------------------
def test_a_datagram_over_the_size_limit_is_dropped_unread_and_counted() -> None:
    from runtime.protocol import MAVLINK_MAX_DATAGRAM_BYTES

    runtime = MavlinkCodec("runtime", ROBOT)
    firmware = MavlinkCodec("firmware", ROBOT)
    valid = firmware.encode(Heartbeat(ROBOT, 1, Role.FIRMWARE))
    padded = valid + bytes(MAVLINK_MAX_DATAGRAM_BYTES + 1 - len(valid))
    items = runtime.feed(padded)
    assert len(items) == 1 and isinstance(items[0], MalformedFrame) and "dropped unread" in str(items[0])
    assert runtime.counters.oversize == 1
    assert runtime.feed(valid + bytes(MAVLINK_MAX_DATAGRAM_BYTES - len(valid)))[0] == Heartbeat(ROBOT, 1, Role.FIRMWARE)


def test_a_datagram_stops_parsing_at_the_frame_and_false_start_budgets() -> None:
    from runtime.protocol import MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM, MAVLINK_MAX_FRAMES_PER_DATAGRAM

    firmware, runtime = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT)
    many = b"".join(firmware.encode(Heartbeat(ROBOT, k, Role.FIRMWARE)) for k in range(MAVLINK_MAX_FRAMES_PER_DATAGRAM + 4))
    items = runtime.feed(many)
    assert [i.seq for i in items if isinstance(i, Heartbeat)] == list(range(MAVLINK_MAX_FRAMES_PER_DATAGRAM))
    assert isinstance(items[-1], MalformedFrame) and runtime.counters.over_budget == 1
    flood = runtime.feed(b"\xfd" * 1400)
    assert all(isinstance(i, MalformedFrame) for i in flood) and len(flood) <= 2
    assert runtime.counters.over_budget == 2
    # a few false starts are resynchronised over, as before: the frame behind them is found
    junk = b"\xfd\x01\x00" * (MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM - 1)
    assert runtime.feed(junk + firmware.encode(Heartbeat(ROBOT, 99, Role.FIRMWARE)))[-1] == Heartbeat(ROBOT, 99, Role.FIRMWARE)


def test_the_worst_datagram_costs_no_more_than_a_few_valid_sensor_frames() -> None:
    """Parse time, best of many runs so load on the machine cannot fake a pass or a failure."""
    firmware, runtime = MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT)
    frames = iter([firmware.encode(SensorFrame(ROBOT, k, k * 0.2, (0.1,) * 8, (0.0, 0.0, 0.0))) for k in range(50)])

    def best_s(data) -> float:
        times = []
        for _ in range(50):
            chunk = data() if callable(data) else data
            t0 = time.perf_counter()
            runtime.feed(chunk)
            times.append(time.perf_counter() - t0)
        return min(times)

    valid = best_s(lambda: next(frames))
    false_starts = bytes(b for _ in range(130) for b in build_mavlink_frame(0, bytes(1), ROBOT, 1)[:-2] + b"\x00\x00")
    for name, hostile in (("65 KB of 0xFD", b"\xfd" * 65507), ("1472 bytes of 0xFD", b"\xfd" * 1472),
                          ("bad-CRC frames", false_starts[:1472])):
        assert best_s(hostile) < 3 * valid, name


def test_the_peer_pin_moves_only_to_the_same_identity_after_the_silence() -> None:
    from runtime.links.mavlink_udp import PeerPin

    clock = FakeClock(100.0)
    pin = PeerPin("test", silence_s=1.0, monotonic=clock)
    a, b = ("10.0.0.1", 1), ("10.0.0.2", 2)
    pin.heard(a, (ROBOT, 191))
    clock.advance(0.9)
    pin.heard(b, (ROBOT, 191))  # a is 0.9 s silent: still its seat
    assert (pin.address, pin.moves_refused) == (a, 1)
    pin.heard(a, (ROBOT, 191))
    clock.advance(1.01)
    pin.heard(b, (4, 191))  # silent long enough, but another identity
    assert (pin.address, pin.moves_refused) == (a, 2)
    pin.heard(b, (ROBOT, 191))
    assert pin.address == b and pin.identity == (ROBOT, 191)
    pin.heard(a, (ROBOT, 191))  # the old address just came back: b talks, so no
    assert pin.address == b and pin.moves_refused == 3

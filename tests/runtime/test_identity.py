"""The instance nonce: on both wires, and the rules that tell a duplicate from a restart.

MAVLink carries it in four bytes after HEARTBEAT's standard payload, where a ground
station's parser (pymavlink here) sees an unknown extension and reads a standard
HEARTBEAT; a Heartbeat without one packs to the standard bytes.  CAN carries it in the
heartbeat body (12 bytes: two classic frames or one FD frame).
"""

from __future__ import annotations

import pytest

from runtime.identity import DUPLICATE_WINDOW_S, InstanceWatch, is_other_instance, new_instance
from runtime.links import can_codec
from runtime.links.can_reassembly import Reassembler
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_codec import MavlinkCodec
from runtime.links.mavlink_signing import SigningConfig
from runtime.messages import Heartbeat, MessageError, Role, RobotStatus

ROBOT = 3
INSTANCES = [0, 1, 0xDEADBEEF, 0x00000100, 0x01000000, 0xFFFFFFFF]


def test_heartbeat_instance_is_a_uint32():
    assert Heartbeat(ROBOT, 1).instance == 0
    for bad in (-1, 1 << 32, 1.5, True):
        with pytest.raises(MessageError, match="instance"):
            Heartbeat(ROBOT, 1, instance=bad)


# ---- MAVLink -----------------------------------------------------------------------------------
@pytest.mark.parametrize("instance", INSTANCES)
def test_mavlink_carries_the_instance_and_a_ground_station_reads_a_standard_heartbeat(instance):
    sent = Heartbeat(ROBOT, 77, Role.RUNTIME, RobotStatus.STOPPED_BY_TIMEOUT, instance)
    datagram = MavlinkCodec("runtime", ROBOT).encode(sent)
    assert MavlinkCodec("firmware", ROBOT).decode(datagram) == sent
    parser = dialect.MAVLink(None)
    msg = parser.parse_char(bytearray(datagram))  # pymavlink, CRC checked: what a ground station runs
    assert msg.get_type() == "HEARTBEAT"
    assert (msg.custom_mode, msg.type, msg.mavlink_version) == (77, dialect.MAV_TYPE_ONBOARD_CONTROLLER, 3)
    assert msg.system_status == dialect.MAV_STATE_CRITICAL


def test_mavlink_heartbeat_without_an_instance_is_the_standard_bytes():
    """A firmware heartbeat with seq 0 and no instance is byte for byte what any rover autopilot sends."""
    codec = MavlinkCodec("firmware", ROBOT)
    ours = codec.encode(Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.OK))
    packer = dialect.MAVLink(None, srcSystem=ROBOT, srcComponent=codec.component_id)
    packer.seq = 1  # the codec's next frame; its first went out above
    standard = dialect.MAVLink_heartbeat_message(
        type=dialect.MAV_TYPE_GROUND_ROVER, autopilot=dialect.MAV_AUTOPILOT_GENERIC,
        base_mode=(dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | dialect.MAV_MODE_FLAG_GUIDED_ENABLED
                   | dialect.MAV_MODE_FLAG_SAFETY_ARMED), custom_mode=15,
        system_status=dialect.MAV_STATE_ACTIVE, mavlink_version=3).pack(packer)
    assert codec.encode(Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.OK)) == standard
    assert len(ours) == len(standard) and ours[1] == 9  # nine payload bytes, as ever
    counted = codec.encode(Heartbeat(ROBOT, 5, Role.FIRMWARE, RobotStatus.OK))
    msg = dialect.MAVLink(None).parse_char(bytearray(counted))  # what a ground station reads: the mode, no count
    assert (msg.custom_mode, counted[1]) == (15, 14)  # the seq after the instance (trailing zero bytes dropped)
    assert MavlinkCodec("runtime", ROBOT).decode(counted) == Heartbeat(ROBOT, 5, Role.FIRMWARE, RobotStatus.OK)


def test_mavlink_signed_heartbeat_with_instance_verifies_and_an_edited_instance_does_not():
    key = bytes(range(32))
    tx = MavlinkCodec("runtime", ROBOT, signing=SigningConfig(key))
    rx = MavlinkCodec("firmware", ROBOT, signing=SigningConfig(key))
    datagram = tx.encode(Heartbeat(ROBOT, 9, Role.RUNTIME, instance=0xCAFE0001))
    assert rx.decode(datagram).instance == 0xCAFE0001
    edited = bytearray(tx.encode(Heartbeat(ROBOT, 10, Role.RUNTIME, instance=0xCAFE0001)))
    edited[10 + 9] ^= 0x01  # the instance's first byte; the CRC is recomputed by nobody, so the frame is junk
    assert not any(isinstance(r, Heartbeat) for r in rx.feed(bytes(edited)))


# ---- CAN ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("instance", INSTANCES)
@pytest.mark.parametrize("fd", [False, True])
def test_can_carries_the_instance_in_the_heartbeat_body(instance, fd):
    sent = Heartbeat(ROBOT, 12, Role.RUNTIME, RobotStatus.OK, instance)
    frames = can_codec.encode(sent, 4, fd=fd)
    assert len(frames) == (1 if fd else 2)
    assert can_codec.body_length(can_codec.MsgType.HEARTBEAT_RUNTIME) == 12
    reassembler = Reassembler()
    results = [reassembler.push(f.can_id, f.data, 0.0) for f in frames]
    assert results[-1][0] == sent and results[-1][1] == 4


# ---- the rules ---------------------------------------------------------------------------------
def test_new_instances_are_random_and_never_zero():
    drawn = {new_instance() for _ in range(64)}
    assert len(drawn) == 64 and 0 not in drawn and all(0 < i < 1 << 32 for i in drawn)


def test_another_instance_is_a_runtime_heartbeat_with_my_id_and_a_nonce_not_mine():
    assert is_other_instance(Heartbeat(ROBOT, 0, Role.RUNTIME, instance=2), ROBOT, 1)
    assert not is_other_instance(Heartbeat(ROBOT, 0, Role.RUNTIME, instance=1), ROBOT, 1)
    assert not is_other_instance(Heartbeat(ROBOT, 0, Role.RUNTIME, instance=0), ROBOT, 1)
    assert not is_other_instance(Heartbeat(ROBOT + 1, 0, Role.RUNTIME, instance=2), ROBOT, 1)
    assert not is_other_instance(Heartbeat(ROBOT, 0, Role.FIRMWARE, instance=2), ROBOT, 1)


def hb(instance: int) -> Heartbeat:
    return Heartbeat(ROBOT, 0, Role.RUNTIME, instance=instance)


def test_a_restarted_runtime_is_no_duplicate():
    watch = InstanceWatch()
    for t in range(5):
        assert watch.hear(hb(11), float(t)) is None
    for t in range(5, 15):  # the old instance fell silent when the new one began
        assert watch.hear(hb(22), float(t)) is None
    assert watch.duplicates == 0 and watch.instances == set()


def test_two_live_instances_are_a_duplicate_each_time_either_speaks():
    watch = InstanceWatch()
    assert watch.hear(hb(11), 0.0) is None
    assert watch.hear(hb(22), 0.4) is None  # a second instance: a restart, until the first speaks again
    assert watch.hear(hb(11), 1.0) == 22
    assert watch.hear(hb(22), 1.4) == 11
    assert watch.hear(hb(22), 2.4) == 11  # known duplicate: counted whoever speaks
    assert watch.duplicates == 3 and watch.instances == {11, 22}
    assert watch.latest(11) == hb(11)
    # the first one is stopped: once it is silent for the window, the second is alone again
    assert watch.hear(hb(22), 1.0 + DUPLICATE_WINDOW_S + 0.1) is None
    assert watch.hear(hb(0), 9.0) is None  # a runtime without a nonce is never judged

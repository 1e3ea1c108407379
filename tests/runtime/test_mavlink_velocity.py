"""WheelCommands in every velocity frame (docs/protocol_mavlink.md section 5.3): what goes on the wire, what a firmware reads."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from runtime.errors import ConfigError
from runtime.links.base import RejectedFrame
from runtime.links.mavlink_codec import MavlinkCodec
from runtime.links.mavlink_velocity import HeadingMemory, parse_velocity_frame
from runtime.messages import MessageError, SensorFrame, WheelCommand
from tests.support.wire import split_mavlink_frames

ROBOT = 3


def frame(seq: int, yaw: float) -> SensorFrame:
    return SensorFrame(ROBOT, seq, 0.2 * seq, (math.inf,) * 8, (0.5, -0.25, yaw))


def command_message(datagram: bytes):
    parser = common.MAVLink(None)
    (msg,) = [m for f in split_mavlink_frames(datagram) for m in parser.parse_buffer(f) or []]
    return msg


def linked(velocity_frame: str) -> tuple[MavlinkCodec, MavlinkCodec]:
    """A firmware and a runtime codec of robot 3, the runtime sending in ``velocity_frame``."""
    return MavlinkCodec("firmware", ROBOT), MavlinkCodec("runtime", ROBOT, velocity_frame=velocity_frame)


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, 2.5, -2.9, 7.0])
@pytest.mark.parametrize("velocity_frame", ["body_ned", "body_frd", "local_ned"])
def test_every_frame_carries_the_forward_speed_the_runtime_sent(velocity_frame, yaw):
    firmware, runtime = linked(velocity_frame)
    sent_frame = runtime.decode(firmware.encode(frame(41, yaw)))  # both ends now know the heading of frame 41
    assert sent_frame is not None
    for v, w, action in ((0.04, 0.0, 1), (-0.04, 0.0, 2), (0.0, 1.0, 3), (0.0123, -0.4567, -1)):
        cmd = WheelCommand(ROBOT, 41, v, w, action)
        got = firmware.decode(runtime.encode(cmd))
        assert got == runtime.quantise(cmd), "quantise says exactly what the firmware decodes"
        assert got.linear_mps == pytest.approx(v, rel=1e-6, abs=1e-9) and got.angular_radps == pytest.approx(w)
        assert got.action == action and got.seq == 41


def test_a_local_ned_command_is_the_world_velocity_north_and_east():
    firmware, runtime = linked("local_ned")
    yaw = 2.0  # heading 114.6 degrees counter-clockwise from north (+x): north-west
    runtime.decode(firmware.encode(frame(7, yaw)))
    msg = command_message(runtime.encode(WheelCommand(ROBOT, 7, 0.04, 0.0, 1)))
    assert msg.coordinate_frame == common.MAV_FRAME_LOCAL_NED
    yaw32 = float(np.float32(yaw))
    assert msg.vx == pytest.approx(0.04 * math.cos(yaw32), rel=1e-6)  # north
    assert msg.vy == pytest.approx(-0.04 * math.sin(yaw32), rel=1e-6)  # east = -(world y)
    assert msg.vx < 0 and msg.vy < 0  # going north-west: south-ward north component, west-ward east component


def test_the_firmware_projects_on_the_heading_of_the_frame_the_command_answers():
    firmware, runtime = linked("local_ned")
    runtime.decode(firmware.encode(frame(10, 0.0)))
    late = runtime.encode(WheelCommand(ROBOT, 10, 0.04, 0.0, 1))  # answers frame 10, heading 0
    runtime.decode(firmware.encode(frame(11, math.pi / 2)))  # the firmware moved on (real time)
    got = firmware.decode(late)
    assert got.linear_mps == pytest.approx(0.04, rel=1e-6), "frame 10's heading, not the latest"


def test_every_accepted_frame_number_decodes_and_others_are_malformed():
    firmware = MavlinkCodec("firmware", ROBOT)
    firmware.encode(frame(1, 0.3))
    sender = MavlinkCodec("runtime", ROBOT)
    for number in (1, 7, 8, 9, 12):
        sender.mapper.velocity_frame = number
        assert firmware.decode(sender.encode(WheelCommand(ROBOT, 1, 0.0, 1.0, 3))).angular_radps == pytest.approx(1.0)
    sender.mapper.velocity_frame = common.MAV_FRAME_GLOBAL_INT
    items = firmware.feed(sender.encode(WheelCommand(ROBOT, 1, 0.0, 1.0, 3)))
    assert len(items) == 1 and "coordinate_frame" in str(items[0])


def test_a_world_frame_needs_a_heading_on_both_ends():
    runtime = MavlinkCodec("runtime", ROBOT, velocity_frame="local_ned")
    with pytest.raises(MessageError, match="heading"):
        runtime.encode(WheelCommand(ROBOT, 0, 0.04, 0.0, 1))
    stop = runtime.encode(WheelCommand(ROBOT, 0, 0.0, 0.0, -1))  # a stop is the same in every frame
    firmware = MavlinkCodec("firmware", ROBOT)
    assert firmware.decode(stop).is_stop
    knowing = MavlinkCodec("runtime", ROBOT, velocity_frame="local_ned")
    knowing.decode(MavlinkCodec("firmware", ROBOT).encode(frame(3, 1.0)))
    with pytest.raises(RejectedFrame, match="heading is unknown"):
        firmware.decode(knowing.encode(WheelCommand(ROBOT, 3, 0.04, 0.0, 1)))


def test_frame_names_and_the_memory_of_headings():
    assert parse_velocity_frame(None) == common.MAV_FRAME_BODY_NED
    assert [parse_velocity_frame(n) for n in ("body_ned", "body_frd", "local_ned")] == [8, 12, 1]
    with pytest.raises(ConfigError, match="body_ned, body_frd, local_ned"):
        parse_velocity_frame("ned")
    memory = HeadingMemory(per_robot=2)
    assert memory.yaw(ROBOT, 1) is None
    for seq, yaw in ((1, 0.1), (2, 0.2), (3, 0.3)):
        memory.note(ROBOT, seq, yaw)
    assert memory.yaw(ROBOT, 2) == float(np.float32(0.2))
    assert memory.yaw(ROBOT, 1) == float(np.float32(0.3)), "forgotten: the latest one"

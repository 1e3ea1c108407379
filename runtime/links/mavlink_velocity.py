"""The velocity frames a WheelCommand's SET_POSITION_TARGET_LOCAL_NED may use, and the headings they need.

A WheelCommand is a forward speed ``v`` (m/s) and a turn rate.  On MAVLink the speed travels as
``(vx, vy)`` in the message's ``coordinate_frame`` (``docs/protocol_mavlink.md`` section 5.3):

* a **body frame** -- ``MAV_FRAME_BODY_NED`` (8, the default: ArduPilot Rover and PX4 both
  accept it), ``MAV_FRAME_BODY_OFFSET_NED`` (9) or ``MAV_FRAME_BODY_FRD`` (12): ``vx = v``,
  ``vy = 0``; no heading needed either way;
* a **world frame** -- ``MAV_FRAME_LOCAL_NED`` (1) or ``MAV_FRAME_LOCAL_OFFSET_NED`` (7):
  ``(vx, vy)`` = north and east components of the velocity, ``v * (cos yaw, -sin yaw)`` with
  the contract's yaw (counter-clockwise from world +x = north).  The receiver projects it back
  on the heading: ``v = vx cos yaw - vy sin yaw`` (a sideways component, which a differential
  drive cannot follow, is dropped).

Both ends need the robot's heading for a world frame.  Neither record carries it, but both ends
of a robot's link saw it: the SensorFrame the command answers (same ``seq``) went from firmware
to runtime.  :class:`HeadingMemory` keeps the (float32) yaw of each robot's recent SensorFrames
by ``seq`` -- the runtime's codec notes the frames it decodes, the firmware's (the bridge's) the
frames it encodes -- so both compute with the same yaw and the round trip is exact to float32.
The turn rate (``yaw_rate``, clockwise positive) means the same in every one of these frames.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import numpy as np

from runtime.errors import ConfigError
from runtime.links.base import RejectedFrame
from runtime.messages import MessageError
from runtime.protocol import (
    MAVLINK_BODY_VELOCITY_FRAMES,
    MAVLINK_DEFAULT_VELOCITY_FRAME,
    MAVLINK_VELOCITY_FRAMES,
    MAVLINK_WORLD_VELOCITY_FRAMES,
)

__all__ = [
    "ACCEPTED_FRAMES",
    "HeadingMemory",
    "parse_velocity_frame",
    "velocity_components",
    "forward_speed",
]

#: Every coordinate_frame a firmware end accepts for a WheelCommand.
ACCEPTED_FRAMES = MAVLINK_BODY_VELOCITY_FRAMES + MAVLINK_WORLD_VELOCITY_FRAMES


def parse_velocity_frame(name: str | int | None) -> int:
    """The coordinate_frame of a ``--mavlink-frame`` name (None: the default); ConfigError listing the names."""
    if name is None:
        name = MAVLINK_DEFAULT_VELOCITY_FRAME
    if isinstance(name, int) and not isinstance(name, bool) and name in MAVLINK_VELOCITY_FRAMES.values():
        return name
    try:
        return MAVLINK_VELOCITY_FRAMES[name]  # type: ignore[index]
    except (KeyError, TypeError):
        valid = ", ".join(MAVLINK_VELOCITY_FRAMES)
        raise ConfigError(f"unknown MAVLink velocity frame {name!r}; valid: {valid}") from None


def _f32(value: float) -> float:
    return float(np.float32(value))


def velocity_components(frame: int, linear_mps: float, yaw_rad: float | None) -> tuple[float, float]:
    """``(vx, vy)`` as float32 values for a forward speed in ``frame``; MessageError if a world frame lacks the heading."""
    if frame in MAVLINK_BODY_VELOCITY_FRAMES:
        return _f32(linear_mps), 0.0
    if linear_mps == 0.0:
        return 0.0, 0.0  # a stop is the same in every frame, heading or not
    if yaw_rad is None:
        raise MessageError("a WheelCommand in a world velocity frame (local_ned) needs the robot's heading: "
                           "no SensorFrame of that robot was seen yet")
    return _f32(linear_mps * math.cos(yaw_rad)), _f32(-linear_mps * math.sin(yaw_rad))


def forward_speed(frame: int, vx: float, vy: float, yaw_rad: float | None) -> float:
    """The forward speed a receiver takes from ``(vx, vy)`` in ``frame``; RejectedFrame if it cannot know the heading."""
    if frame in MAVLINK_BODY_VELOCITY_FRAMES:
        return vx
    if vx == 0.0 and vy == 0.0:
        return 0.0
    if yaw_rad is None:
        raise RejectedFrame(f"a world-frame velocity (coordinate_frame {frame}) arrived before any SensorFrame "
                            "of this robot: its heading is unknown")
    return vx * math.cos(yaw_rad) - vy * math.sin(yaw_rad)


class HeadingMemory:
    """The yaw of each robot's recent SensorFrames, by ``seq`` (see the module docstring).

    :meth:`note` a frame's robot, seq and yaw as it passes; :meth:`yaw` gives the yaw of the frame
    with that seq, or the robot's latest one when that frame is no longer (or never was) held --
    a failsafe stop, or a command that answers a frame older than the last ``per_robot`` ones.
    Thread-safe (a link may send from one thread while another receives).
    """

    def __init__(self, per_robot: int = 16) -> None:
        self.per_robot = per_robot
        self._frames: dict[int, OrderedDict[int, float]] = {}
        self._lock = threading.Lock()

    def note(self, robot_id: int, seq: int, yaw_rad: float) -> None:
        with self._lock:
            frames = self._frames.setdefault(robot_id, OrderedDict())
            frames.pop(seq, None)
            frames[seq] = _f32(yaw_rad)  # what the wire carries: both ends compute with the same value
            while len(frames) > self.per_robot:
                frames.popitem(last=False)

    def yaw(self, robot_id: int, seq: int) -> float | None:
        with self._lock:
            frames = self._frames.get(robot_id)
            if not frames:
                return None
            held = frames.get(seq)
            return held if held is not None else next(reversed(frames.values()))

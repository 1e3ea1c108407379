"""The records that travel on every link, the same on every transport.

Each record validates at construction (robot id 1-250, finite numbers, ranges), so
a transport that decodes bytes into a record either gets a valid record or a
:class:`MessageError`, which the link counts as *malformed*.

Distances in readings are metres from the sensor (body surface) along its ray;
``inf`` means "nothing within range" (what the contract's ``readings_from_distances``
turns into 0).  Poses are x_m, y_m, yaw_rad in the shared world frame.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from runtime.errors import SwarmError

__all__ = [
    "MessageError",
    "RobotStatus",
    "SensorFrame",
    "WheelCommand",
    "NeighbourState",
    "Heartbeat",
    "Role",
    "HEARTBEAT_ROLES",
    "Record",
    "MAX_ROBOT_ID",
    "NO_INSTANCE",
    "BROADCAST_ID",
    "MAX_POSITION_M",
    "MAX_YAW_RAD",
]

MAX_ROBOT_ID = 250
#: Heartbeat.instance of a sender that has no instance nonce.
NO_INSTANCE = 0
#: Destination id meaning "every robot" (MAVLink's target_system 0 convention).
BROADCAST_ID = 0
_SEQ_LIMIT = 1 << 32
N_READINGS = 8
#: |v| and |w| limits a WheelCommand may carry (well above what an e-puck can do).
MAX_LINEAR_MPS = 1.0
MAX_ANGULAR_RADPS = 20.0
#: |x_m|, |y_m| and |yaw_rad| limits a pose may carry (transports that round poses need them).
MAX_POSITION_M = 1e4
MAX_YAW_RAD = 4 * math.pi


class MessageError(SwarmError, ValueError):
    """A record's field is out of range, or bytes do not decode into a valid record."""


class RobotStatus(enum.IntEnum):
    """Firmware state carried by SensorFrame and Heartbeat."""

    OK = 0
    STOPPED_BY_TIMEOUT = 1  # firmware stopped its wheels: no WheelCommand for 0.5 s
    FAULT = 2
    BOOTING = 3
    SHUTDOWN = 4  # firmware going away for good (SIL: the episode is over); its runtime stops and exits


class Role(enum.IntEnum):
    """Who is at one end of a link -- and, in a Heartbeat, who sent it.

    The one role vocabulary of the project.  Every transport opens a link *as* a role
    (``open_link(address, role="runtime")``; the lower-case :attr:`label` is how options
    and command lines spell it), and the role decides what the link delivers.  A
    transport may support a subset (MAVLink has no ``monitor``).  Only
    :data:`HEARTBEAT_ROLES` send Heartbeats; the numeric values are the Heartbeat's and
    are never written on a wire (CAN carries a Heartbeat's role in its message type,
    MAVLink in HEARTBEAT.type).
    """

    FIRMWARE = 0  # the robot's microcontroller (wheels, sensors), or the bridge playing it
    RUNTIME = 1  # the per-robot runtime (the policy) on its firmware link
    BRIDGE = 2  # the SIL bridge, speaking for every robot
    NEIGHBOUR = 3  # a runtime's neighbour channel: other robots' NeighbourStates and Heartbeats
    MONITOR = 4  # a listener that takes every record (diagnostics, probes)

    @property
    def label(self) -> str:
        """The spelling in link options and on command lines: ``"runtime"``, ``"neighbour"``..."""
        return self.name.lower()

    @property
    def needs_robot_id(self) -> bool:
        """False for the roles that speak for, or listen to, every robot (bridge, monitor)."""
        return self not in (Role.BRIDGE, Role.MONITOR)

    @classmethod
    def parse(cls, value: "Role | str") -> "Role":
        """``value`` as a Role: a member, or a member's :attr:`label`; ValueError for anything else."""
        if isinstance(value, cls):
            return value
        for role in cls:
            if value == role.label:
                return role
        raise ValueError(f"no role is spelled {value!r}; roles: {', '.join(r.label for r in cls)}")


#: The roles that send Heartbeats (the values a Heartbeat's ``role`` may take).
HEARTBEAT_ROLES: tuple[Role, ...] = (Role.FIRMWARE, Role.RUNTIME, Role.BRIDGE)


def _enum(
    kind: type[enum.IntEnum], name: str, value: int, allowed: tuple[enum.IntEnum, ...] | None = None
) -> enum.IntEnum:
    """``value`` as a member of ``kind`` (of ``allowed`` only, when given); MessageError listing them if not."""
    members = tuple(kind) if allowed is None else allowed
    try:
        member = kind(value)
    except ValueError:
        member = None
    if member not in members:
        valid = ", ".join(f"{m.value} ({m.name})" for m in members)
        raise MessageError(f"{name} must be one of {valid}; got {value!r}")
    return member


def _check_id(name: str, value: int, allow_broadcast: bool = False) -> None:
    low = BROADCAST_ID if allow_broadcast else 1
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= MAX_ROBOT_ID:
        raise MessageError(f"{name} must be an integer in {low}..{MAX_ROBOT_ID}; got {value!r}")


def _check_seq(value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < _SEQ_LIMIT:
        raise MessageError(f"seq must be an integer in 0..{_SEQ_LIMIT - 1}; got {value!r}")


def _check_finite(name: str, value: float, limit: float | None = None) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MessageError(f"{name} must be a finite number; got {value!r}")
    if limit is not None and abs(value) > limit:
        raise MessageError(f"{name} must be within +-{limit}; got {value!r}")


def _check_readings(readings: tuple[float, ...]) -> None:
    if len(readings) != N_READINGS:
        raise MessageError(f"readings must hold {N_READINGS} distances; got {len(readings)}")
    # checked on every decoded record: one pass for the good case (NaN fails ``>=`` too)
    if all(isinstance(d, (int, float)) and d >= 0.0 for d in readings):
        return
    for k, d in enumerate(readings):
        if not isinstance(d, (int, float)) or math.isnan(d) or d < 0.0:
            raise MessageError(f"readings[{k}] must be a distance >= 0 m or inf (nothing seen); got {d!r}")


def _check_pose(pose: tuple[float, float, float]) -> None:
    if len(pose) != 3:
        raise MessageError(f"pose must be (x_m, y_m, yaw_rad); got {pose!r}")
    _check_finite("pose.x_m", pose[0], MAX_POSITION_M)
    _check_finite("pose.y_m", pose[1], MAX_POSITION_M)
    _check_finite("pose.yaw_rad", pose[2], MAX_YAW_RAD)


@dataclass(frozen=True)
class SensorFrame:
    """Firmware -> runtime, once per tick: what the robot senses."""

    robot_id: int
    seq: int
    time_s: float
    readings_m: tuple[float, ...]
    pose: tuple[float, float, float]
    pose_valid: bool = True
    status: RobotStatus = RobotStatus.OK

    def __post_init__(self) -> None:
        _check_id("robot_id", self.robot_id)
        _check_seq(self.seq)
        _check_finite("time_s", self.time_s)
        object.__setattr__(self, "readings_m", tuple(float(d) for d in self.readings_m))
        _check_readings(self.readings_m)
        object.__setattr__(self, "pose", tuple(float(p) for p in self.pose))
        _check_pose(self.pose)
        object.__setattr__(self, "status", _enum(RobotStatus, "status", self.status))


@dataclass(frozen=True)
class WheelCommand:
    """Runtime -> firmware: body-frame velocities, plus the action index that produced them.

    ``action`` is -1 when the command is not a policy action (e.g. the failsafe stop).
    """

    robot_id: int
    seq: int
    linear_mps: float
    angular_radps: float
    action: int = -1

    def __post_init__(self) -> None:
        _check_id("robot_id", self.robot_id)
        _check_seq(self.seq)
        _check_finite("linear_mps", self.linear_mps, MAX_LINEAR_MPS)
        _check_finite("angular_radps", self.angular_radps, MAX_ANGULAR_RADPS)
        if not isinstance(self.action, int) or not -1 <= self.action <= 127:
            raise MessageError(f"action must be -1 (none) or 0..127; got {self.action!r}")

    @property
    def is_stop(self) -> bool:
        return self.linear_mps == 0.0 and self.angular_radps == 0.0


@dataclass(frozen=True)
class NeighbourState:
    """Runtime -> every neighbour (broadcast): my pose and readings at one tick."""

    robot_id: int
    seq: int
    time_s: float
    pose: tuple[float, float, float]
    readings_m: tuple[float, ...]

    def __post_init__(self) -> None:
        _check_id("robot_id", self.robot_id)
        _check_seq(self.seq)
        _check_finite("time_s", self.time_s)
        object.__setattr__(self, "pose", tuple(float(p) for p in self.pose))
        _check_pose(self.pose)
        object.__setattr__(self, "readings_m", tuple(float(d) for d in self.readings_m))
        _check_readings(self.readings_m)


@dataclass(frozen=True)
class Heartbeat:
    """Both ways, 1 Hz: liveness and state.  ``role`` is the sender's, one of :data:`HEARTBEAT_ROLES`.

    ``instance`` tells two processes speaking for the same robot id apart: a random nonzero
    uint32 drawn when the sending process starts (every ``swarm-runtime`` sends one), or
    :data:`NO_INSTANCE` (0) from a sender that has none.  A runtime that hears a runtime
    Heartbeat with its own robot id and another instance knows the id is used twice.
    """

    robot_id: int
    seq: int
    role: Role = Role.RUNTIME
    status: RobotStatus = RobotStatus.OK
    instance: int = NO_INSTANCE

    def __post_init__(self) -> None:
        _check_id("robot_id", self.robot_id)
        _check_seq(self.seq)
        object.__setattr__(self, "role", _enum(Role, "role", self.role, HEARTBEAT_ROLES))
        object.__setattr__(self, "status", _enum(RobotStatus, "status", self.status))
        inst = self.instance
        if not isinstance(inst, int) or isinstance(inst, bool) or not 0 <= inst < _SEQ_LIMIT:
            raise MessageError(f"instance must be an integer in 0..{_SEQ_LIMIT - 1}; got {inst!r}")


Record = SensorFrame | WheelCommand | NeighbourState | Heartbeat

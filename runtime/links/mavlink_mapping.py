"""Records and roles <-> MAVLink 2 messages, both directions, with the units and signs of the wire.

=================  ==========================================================================
record             MAVLink 2 messages (swarm dialect = common.xml + SWARM_* messages)
=================  ==========================================================================
Heartbeat          HEARTBEAT (type = the sender's role; firmware: a standard vehicle
                   heartbeat, fixed mode; runtime, bridge: custom_mode = record seq;
                   instance in 4 bytes after the standard payload)
SensorFrame        8 x DISTANCE_SENSOR (id 0..7, cm), LOCAL_POSITION_NED (x, y),
                   ATTITUDE (yaw), then SWARM_SENSOR_FRAME (end marker: seq, status, parts)
WheelCommand       SET_POSITION_TARGET_LOCAL_NED, vx (vy) and yaw_rate in the link's velocity
                   frame (default MAV_FRAME_BODY_NED; :mod:`~runtime.links.mavlink_velocity`)
NeighbourState     SWARM_NEIGHBOUR_STATE
=================  ==========================================================================

``docs/protocol_mavlink.md`` section 5 is the specification.  :class:`MavlinkMapper` holds
the contract's units (centimetre readings within its range), the clock that stamps a
WheelCommand's ``time_boot_ms``, the velocity frame its WheelCommands use and the
:class:`~runtime.links.mavlink_velocity.HeadingMemory` a world frame needs (the codec notes
every SensorFrame it sends or receives there).  Which end sends or may receive what
is the codec's business (:mod:`runtime.links.mavlink_codec`); the parts of a SensorFrame are
gathered by :mod:`runtime.links.mavlink_assembly` before :meth:`MavlinkMapper.sensor_frame`.

Departures from plain MAVLink practice, all documented in the protocol page: the action
index and the 32-bit record seq of a WheelCommand ride in the position fields of
SET_POSITION_TARGET_LOCAL_NED that its type_mask marks as ignored; the HEARTBEAT of a
runtime or of the bridge (types a ground station lists no vehicle for) carries the record seq
in custom_mode, while the firmware's is a vehicle heartbeat in one fixed mode whose seq rides
after the standard fields; the Heartbeat's instance nonce rides in four bytes
after HEARTBEAT's nine (:class:`HeartbeatWithInstance`): where a MAVLink 2 extension field
would be, so a ground station's parser, which reads a message's known length and ignores
what follows, sees a standard HEARTBEAT.  A Heartbeat without an instance (0) -- and, from
the firmware, with seq 0 -- packs to exactly the bytes of a standard HEARTBEAT (MAVLink 2
drops trailing zero bytes).
"""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract, quantise_distances
from runtime.links.base import MalformedFrame
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_assembly import FLAG_POSE_VALID, PARTS_POSE, CollectedFrame, distance_parts
from runtime.links.mavlink_velocity import (
    ACCEPTED_FRAMES,
    HeadingMemory,
    forward_speed,
    parse_velocity_frame,
    velocity_components,
)
from runtime.messages import (
    BROADCAST_ID,
    Heartbeat,
    MessageError,
    NeighbourState,
    Record,
    RobotStatus,
    Role,
    SensorFrame,
    WheelCommand,
)
from runtime.protocol import (
    MAVLINK_BRIDGE_TYPE,
    MAVLINK_COMPONENT_BRIDGE,
    MAVLINK_COMPONENT_FIRMWARE,
    MAVLINK_COMPONENT_NEIGHBOUR,
    MAVLINK_COMPONENT_RUNTIME,
    MAVLINK_COMPONENT_TESTER,
    MAVLINK_FIRMWARE_ARMED_FLAG,
    MAVLINK_FIRMWARE_AUTOPILOT,
    MAVLINK_FIRMWARE_BASE_MODE,
    MAVLINK_FIRMWARE_CUSTOM_MODE,
    MAVLINK_FIRMWARE_TYPE,
    MAVLINK_NOT_AN_AUTOPILOT,
    MAVLINK_RUNTIME_TYPE,
)

__all__ = [
    "COMPONENT_FIRMWARE",
    "COMPONENT_RUNTIME",
    "COMPONENT_NEIGHBOUR",
    "COMPONENT_BRIDGE",
    "COMPONENT_TESTER",
    "ROLE_COMPONENT",
    "WHEEL_COMMAND_TYPE_MASK",
    "HeartbeatWithInstance",
    "heartbeat_instance",
    "heartbeat_counter",
    "MavlinkMapper",
]

# ---- roles <-> component ids (their one home: runtime.protocol) ------------------------------
#: robot firmware (the wheels and sensors): the vehicle's autopilot
COMPONENT_FIRMWARE = MAVLINK_COMPONENT_FIRMWARE
#: per-robot runtime (policy) talking to its firmware: a companion computer
COMPONENT_RUNTIME = MAVLINK_COMPONENT_RUNTIME
#: the runtime's neighbour channel (NeighbourState broadcasts)
COMPONENT_NEIGHBOUR = MAVLINK_COMPONENT_NEIGHBOUR
#: the SIL bridge when it speaks as itself (radio between runtimes, round markers)
COMPONENT_BRIDGE = MAVLINK_COMPONENT_BRIDGE
#: test tools and fault injectors (same id ground stations use)
COMPONENT_TESTER = MAVLINK_COMPONENT_TESTER
#: The component id of every frame a link of each role sends (the roles MAVLink links take).
ROLE_COMPONENT: dict[Role, int] = {
    Role.RUNTIME: COMPONENT_RUNTIME,
    Role.FIRMWARE: COMPONENT_FIRMWARE,
    Role.BRIDGE: COMPONENT_BRIDGE,
    Role.NEIGHBOUR: COMPONENT_NEIGHBOUR,
}

# ---- record fields <-> message fields --------------------------------------------------------
#: HEARTBEAT.type of each role that sends Heartbeats
_HEARTBEAT_TYPE = {
    Role.FIRMWARE: MAVLINK_FIRMWARE_TYPE,
    Role.RUNTIME: MAVLINK_RUNTIME_TYPE,
    Role.BRIDGE: MAVLINK_BRIDGE_TYPE,
}
_HEARTBEAT_ROLE = {v: k for k, v in _HEARTBEAT_TYPE.items()}
#: the Heartbeat's instance nonce: uint32 little-endian right after HEARTBEAT's standard payload
_INSTANCE = struct.Struct("<I")
_HEARTBEAT_PAYLOAD_BYTES = dialect.MAVLink_heartbeat_message.unpacker.size  # 9
_MAVLINK2_HEADER_BYTES = 10


class HeartbeatWithInstance(dialect.MAVLink_heartbeat_message):
    """HEARTBEAT plus the sender's instance nonce in the four payload bytes after the standard nine.

    ``counter`` (a firmware heartbeat's record seq, which its custom_mode -- the vehicle's
    mode -- cannot carry) follows in four more bytes.  Same message id and CRC_EXTRA (the
    CRC covers whatever payload is sent), so every MAVLink 2 receiver accepts the frame;
    those that know only the standard fields read them and ignore the rest, as they do with
    extension fields they do not know.
    """

    def __init__(self, instance: int, counter: int | None = None, **fields: int) -> None:
        super().__init__(**fields)
        self.instance = instance
        self.counter = counter

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        standard = self.unpacker.pack(self.custom_mode, self.type, self.autopilot, self.base_mode,
                                      self.system_status, self.mavlink_version)
        extra = _INSTANCE.pack(self.instance) + (b"" if self.counter is None else _INSTANCE.pack(self.counter))
        return self._pack(mav, self.crc_extra, standard + extra, force_mavlink1=force_mavlink1)


def _heartbeat_word(frame: bytes, offset: int) -> int:
    """The uint32 at ``offset`` in a HEARTBEAT frame's payload; 0 where the payload ends before it."""
    payload = frame[_MAVLINK2_HEADER_BYTES : _MAVLINK2_HEADER_BYTES + frame[1]]
    extra = bytes(payload[offset : offset + _INSTANCE.size])
    return _INSTANCE.unpack(extra.ljust(_INSTANCE.size, b"\x00"))[0]  # trailing zero bytes were dropped


def heartbeat_instance(frame: bytes) -> int:
    """The instance nonce in a MAVLink 2 HEARTBEAT frame: 0 when its payload ends at (or before) the standard fields."""
    return _heartbeat_word(frame, _HEARTBEAT_PAYLOAD_BYTES)


def heartbeat_counter(frame: bytes) -> int:
    """A firmware HEARTBEAT's record seq (payload bytes 13..16): 0 from a sender that sends none (any autopilot)."""
    return _heartbeat_word(frame, _HEARTBEAT_PAYLOAD_BYTES + _INSTANCE.size)
_STATUS_STATE = {
    RobotStatus.OK: dialect.MAV_STATE_ACTIVE,
    RobotStatus.STOPPED_BY_TIMEOUT: dialect.MAV_STATE_CRITICAL,
    RobotStatus.FAULT: dialect.MAV_STATE_EMERGENCY,
    RobotStatus.BOOTING: dialect.MAV_STATE_BOOT,
    RobotStatus.SHUTDOWN: dialect.MAV_STATE_POWEROFF,
}
#: every MAV_STATE a foreign sender might use, mapped to the nearest RobotStatus
_STATE_STATUS = {
    dialect.MAV_STATE_UNINIT: RobotStatus.BOOTING,
    dialect.MAV_STATE_BOOT: RobotStatus.BOOTING,
    dialect.MAV_STATE_CALIBRATING: RobotStatus.BOOTING,
    dialect.MAV_STATE_STANDBY: RobotStatus.OK,
    dialect.MAV_STATE_ACTIVE: RobotStatus.OK,
    dialect.MAV_STATE_CRITICAL: RobotStatus.STOPPED_BY_TIMEOUT,
    dialect.MAV_STATE_EMERGENCY: RobotStatus.FAULT,
    dialect.MAV_STATE_POWEROFF: RobotStatus.SHUTDOWN,
    dialect.MAV_STATE_FLIGHT_TERMINATION: RobotStatus.FAULT,
}

#: SET_POSITION_TARGET_LOCAL_NED.type_mask of a WheelCommand: position, acceleration and
#: yaw ignored; vx, vy, vz (vy = vz = 0) and yaw_rate used.
WHEEL_COMMAND_TYPE_MASK = (
    dialect.POSITION_TARGET_TYPEMASK_X_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)
_WHEEL_REQUIRED_FIELDS = dialect.POSITION_TARGET_TYPEMASK_VX_IGNORE | dialect.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
_UINT32_LIMIT = 1 << 32


def _f32(value: float) -> float:
    """The float32 a MAVLink float field will carry, as a Python float."""
    return float(np.float32(value))


class MavlinkMapper:
    """Records <-> MAVLink messages for one contract (see the module docstring).

    ``monotonic`` (seconds) is the clock whose time since construction stamps the
    ``time_boot_ms`` of a WheelCommand (the record has no time of its own).  ``velocity_frame``:
    the coordinate_frame of the WheelCommands it maps (a ``--mavlink-frame`` name or the MAV_FRAME
    number; default ``body_ned``); every frame of
    :data:`~runtime.links.mavlink_velocity.ACCEPTED_FRAMES` is decoded, whichever is set.
    :attr:`headings` holds the yaw of the SensorFrames seen, for the world frames.
    """

    def __init__(self, contract: Contract = CONTRACT_V1, monotonic: Callable[[], float] = time.monotonic,
                 velocity_frame: str | int | None = None) -> None:
        self.contract = contract
        self.velocity_frame = parse_velocity_frame(velocity_frame)
        self.headings = HeadingMemory()
        self._monotonic = monotonic
        self._t0 = monotonic()
        self._max_cm = int(round(contract.range_max_m * 100.0))
        self._min_cm = int(round(contract.range_min_m * 100.0))
        # every distance a frame can carry within range, in metres on the contract's grid,
        # computed once by the same numpy rule (so a lookup equals it bit for bit): decoding
        # a NeighbourState is the per-record cost every robot pays for every neighbour
        self._metres_of_cm = tuple(float(v) for v in quantise_distances(
            np.arange(self._max_cm + 1, dtype=np.float64) * 0.01, contract))
        # DISTANCE_SENSOR orientation: MAV_SENSOR_ROTATION_CUSTOM with the exact direction as a
        # body-FRD quaternion (yaw about z-down = minus the contract's ccw angle)
        self._sensor_quaternions = [
            (math.cos(-a / 2.0), 0.0, 0.0, math.sin(-a / 2.0)) for a in contract.sensor_angles_rad
        ]

    # ---- records -> messages ---------------------------------------------------------------
    def messages(self, record: Record) -> list[Any]:
        """The messages that carry ``record``, in sending order; MessageError if it cannot be carried."""
        if isinstance(record, SensorFrame):
            return self._sensor_frame_messages(record)
        if isinstance(record, WheelCommand):
            return [self._wheel_command_message(record)]
        if isinstance(record, NeighbourState):
            return [self._neighbour_message(record)]
        if isinstance(record, Heartbeat):
            return [self._heartbeat_message(record)]
        raise MessageError(
            f"no MAVLink mapping for {type(record).__name__}; records: "
            "SensorFrame, WheelCommand, NeighbourState, Heartbeat"
        )

    def quantise(self, record: Record) -> Record:
        """``record`` exactly as a receiver decodes it (what :meth:`messages` rounds).

        Times to 1 ms, readings to 1 cm (contract grid, ``inf`` beyond range), poses and
        velocities to float32.  Raises MessageError where :meth:`messages` would.
        """
        if isinstance(record, (SensorFrame, NeighbourState)):
            return dataclasses.replace(
                record,
                time_s=self._time_ms(record.time_s) / 1000.0,
                readings_m=self._readings_m(self._distances_cm(record.readings_m)),
                pose=tuple(_f32(p) for p in record.pose),
            )
        if isinstance(record, WheelCommand):
            yaw = self.headings.yaw(record.robot_id, record.seq)
            vx, vy = velocity_components(self.velocity_frame, record.linear_mps, yaw)
            return dataclasses.replace(
                record, linear_mps=forward_speed(self.velocity_frame, vx, vy, yaw),
                angular_radps=-_f32(-record.angular_radps),
            )
        return record

    def _sensor_frame_messages(self, frame: SensorFrame) -> list[Any]:
        t_ms = self._time_ms(frame.time_s)
        msgs: list[Any] = []
        for i, c in enumerate(self._distances_cm(frame.readings_m)):
            msgs.append(
                dialect.MAVLink_distance_sensor_message(
                    time_boot_ms=t_ms,
                    min_distance=self._min_cm,
                    max_distance=self._max_cm,
                    current_distance=c,
                    type=dialect.MAV_DISTANCE_SENSOR_INFRARED,
                    id=i,
                    orientation=dialect.MAV_SENSOR_ROTATION_CUSTOM,
                    covariance=255,  # UINT8_MAX: unknown
                    quaternion=self._sensor_quaternions[i],
                )
            )
        x, y, yaw = frame.pose
        if frame.pose_valid:
            self.headings.note(frame.robot_id, frame.seq, yaw)  # a world-frame command answering it needs it
        # world (x forward, y left, z up, yaw ccw) -> NED (north = +x, east = -y, down = -z): negations are exact
        msgs.append(dialect.MAVLink_local_position_ned_message(t_ms, x, -y, 0.0, 0.0, 0.0, 0.0))
        msgs.append(dialect.MAVLink_attitude_message(t_ms, 0.0, 0.0, -yaw, 0.0, 0.0, 0.0))
        msgs.append(
            dialect.MAVLink_swarm_sensor_frame_message(
                time_boot_ms=t_ms,
                seq=frame.seq,
                parts=distance_parts(self.contract.n_sensors) | PARTS_POSE,
                status=int(frame.status),
                flags=FLAG_POSE_VALID if frame.pose_valid else 0,
            )
        )
        return msgs

    def _wheel_command_message(self, cmd: WheelCommand) -> Any:
        vx, vy = velocity_components(self.velocity_frame, cmd.linear_mps, self.headings.yaw(cmd.robot_id, cmd.seq))
        return dialect.MAVLink_set_position_target_local_ned_message(
            time_boot_ms=int((self._monotonic() - self._t0) * 1000.0) % _UINT32_LIMIT,
            target_system=cmd.robot_id,
            target_component=COMPONENT_FIRMWARE,
            coordinate_frame=self.velocity_frame,
            type_mask=WHEEL_COMMAND_TYPE_MASK,
            # ignored by type_mask; carry the action and the 32-bit seq exactly (small ints in float32)
            x=float(cmd.action + 1),
            y=float(cmd.seq >> 16),
            z=float(cmd.seq & 0xFFFF),
            vx=vx,
            vy=vy,
            vz=0.0,
            afx=0.0,
            afy=0.0,
            afz=0.0,
            yaw=0.0,
            yaw_rate=-cmd.angular_radps,  # FRD: positive yaw rate turns clockwise seen from above
        )

    def _neighbour_message(self, state: NeighbourState) -> Any:
        x, y, yaw = state.pose
        return dialect.MAVLink_swarm_neighbour_state_message(
            time_boot_ms=self._time_ms(state.time_s),
            seq=state.seq,
            x=x,
            y=y,
            yaw=yaw,
            distances=self._distances_cm(state.readings_m),
            robot_id=state.robot_id,
        )

    def _heartbeat_message(self, hb: Heartbeat) -> Any:
        if hb.role is Role.FIRMWARE:
            # what a ground station takes for a vehicle: a rover in one fixed mode, armed while it drives
            armed = MAVLINK_FIRMWARE_ARMED_FLAG if hb.status is RobotStatus.OK else 0
            return HeartbeatWithInstance(
                hb.instance, hb.seq, type=MAVLINK_FIRMWARE_TYPE, autopilot=MAVLINK_FIRMWARE_AUTOPILOT,
                base_mode=MAVLINK_FIRMWARE_BASE_MODE | armed, custom_mode=MAVLINK_FIRMWARE_CUSTOM_MODE,
                system_status=_STATUS_STATE[hb.status], mavlink_version=3,
            )
        # runtime and bridge: types ground stations skip, so custom_mode may carry the record seq
        # (the bridge's is the lockstep round marker's tick)
        return HeartbeatWithInstance(
            hb.instance,
            type=_HEARTBEAT_TYPE[hb.role],
            autopilot=MAVLINK_NOT_AN_AUTOPILOT,
            base_mode=dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            custom_mode=hb.seq,
            system_status=_STATUS_STATE[hb.status],
            mavlink_version=3,
        )

    # ---- messages -> records ---------------------------------------------------------------
    # Each raises MalformedFrame (or MessageError, from the record) for fields no record can have.
    def heartbeat(self, msg: Any, system_id: int, frame: bytes = b"") -> Heartbeat | None:
        """The Heartbeat of a HEARTBEAT (``frame``: its bytes, for the instance); None for another kind of vehicle."""
        role = _HEARTBEAT_ROLE.get(msg.type)
        if role is None:
            return None
        status = _STATE_STATUS.get(msg.system_status)
        if status is None:
            raise MalformedFrame(f"HEARTBEAT.system_status {msg.system_status} is no MAV_STATE")
        instance = heartbeat_instance(frame) if frame else 0
        # a vehicle's custom_mode is its mode, never a count: the firmware's seq rides after the instance
        seq = (heartbeat_counter(frame) if frame else 0) if role is Role.FIRMWARE else msg.custom_mode
        return Heartbeat(robot_id=system_id, seq=seq, role=role, status=status, instance=instance)

    def wheel_command(self, msg: Any, system_id: int, robot_id: int | None) -> WheelCommand:
        """The WheelCommand of a SET_POSITION_TARGET_LOCAL_NED, in any frame of ``ACCEPTED_FRAMES``.

        A command to every robot (target_system 0) is for ``robot_id`` (the receiving
        end's), or for the sending system when the receiver speaks for no one robot.  A
        world-frame velocity is projected on the heading of the SensorFrame it answers.
        """
        if msg.coordinate_frame not in ACCEPTED_FRAMES:
            raise MalformedFrame(
                f"SET_POSITION_TARGET_LOCAL_NED.coordinate_frame {msg.coordinate_frame} is no velocity frame "
                f"of the protocol (valid: {', '.join(str(f) for f in ACCEPTED_FRAMES)})"
            )
        if msg.type_mask & _WHEEL_REQUIRED_FIELDS:
            raise MalformedFrame(f"SET_POSITION_TARGET_LOCAL_NED.type_mask 0x{msg.type_mask:x} ignores vx or yaw_rate")
        action, hi, lo = msg.x - 1.0, msg.y, msg.z
        if not (action.is_integer() and -1 <= action <= 127):
            raise MalformedFrame(f"action field x={msg.x!r} is not action+1 in 0..128")
        if not (hi.is_integer() and lo.is_integer() and 0 <= hi <= 0xFFFF and 0 <= lo <= 0xFFFF):
            raise MalformedFrame(f"seq fields y={hi!r}, z={lo!r} are not 16-bit integers")
        target = msg.target_system
        commanded = target if target != BROADCAST_ID else (robot_id or system_id)
        seq = (int(hi) << 16) | int(lo)
        return WheelCommand(
            robot_id=commanded,
            seq=seq,
            linear_mps=forward_speed(msg.coordinate_frame, msg.vx, msg.vy, self.headings.yaw(commanded, seq)),
            angular_radps=-msg.yaw_rate,
            action=int(action),
        )

    def neighbour_state(self, msg: Any, system_id: int) -> NeighbourState:
        """The NeighbourState of a SWARM_NEIGHBOUR_STATE (whose robot_id must be its sender's system id)."""
        if msg.robot_id != system_id:
            raise MalformedFrame(f"SWARM_NEIGHBOUR_STATE.robot_id {msg.robot_id} differs from system id {system_id}")
        return NeighbourState(
            robot_id=system_id,
            seq=msg.seq,
            time_s=msg.time_boot_ms / 1000.0,
            pose=(msg.x, msg.y, msg.yaw),
            readings_m=self._readings_m(list(msg.distances)[: self.contract.n_sensors]),
        )

    def sensor_frame(self, system_id: int, frame: CollectedFrame) -> SensorFrame:
        """The SensorFrame of one complete set of parts (pose (0, 0, 0) when the marker sent none)."""
        marker = frame.marker
        pose_valid = bool(marker.flags & FLAG_POSE_VALID)
        nothing_cm = self._max_cm + 1
        # a part's own max_distance says what "nothing seen" is; ours is max + 1
        distances_cm = [m.current_distance if m.current_distance <= m.max_distance else nothing_cm
                        for m in frame.distances]
        if frame.position is not None and frame.attitude is not None:
            pose = (frame.position.x, -frame.position.y, -frame.attitude.yaw)
        else:
            pose = (0.0, 0.0, 0.0)
        record = SensorFrame(
            robot_id=system_id,
            seq=marker.seq,
            time_s=marker.time_boot_ms / 1000.0,
            readings_m=self._readings_m(distances_cm),
            pose=pose,
            pose_valid=pose_valid,
            status=self._status(marker.status),
        )
        if pose_valid:
            self.headings.note(system_id, record.seq, record.pose[2])
        return record

    # ---- units -----------------------------------------------------------------------------
    def _time_ms(self, time_s: float) -> int:
        ms = round(time_s * 1000.0)
        if not 0 <= ms < _UINT32_LIMIT:
            limit = (_UINT32_LIMIT - 1) / 1000.0
            raise MessageError(f"time_s must be in 0..{limit} s on MAVLink (uint32 ms); got {time_s!r}")
        return ms

    def _distances_cm(self, readings_m: tuple[float, ...]) -> list[int]:
        q = quantise_distances(np.asarray(readings_m, dtype=np.float64), self.contract)
        nothing = self._max_cm + 1
        with np.errstate(invalid="ignore", over="ignore"):
            cm = np.where(np.isfinite(q), np.round(q * 100.0), nothing)
        return [int(c) for c in np.minimum(cm, nothing)]

    def _readings_m(self, distances_cm: list[int]) -> tuple[float, ...]:
        """Centimetres (above max_distance = nothing seen) -> metres on the contract's grid."""
        table, inf = self._metres_of_cm, math.inf
        return tuple(table[c] if 0 <= c < len(table) else inf for c in distances_cm)

    @staticmethod
    def _status(value: int) -> RobotStatus:
        try:
            return RobotStatus(value)
        except ValueError:
            valid = ", ".join(f"{s.value} ({s.name})" for s in RobotStatus)
            raise MalformedFrame(f"SWARM_SENSOR_FRAME.status {value} is no robot status; valid: {valid}") from None

"""MAVLink 2 encoding of the link records, without sockets (so it can be fuzzed).

:class:`MavlinkCodec` turns a record into the bytes of one datagram (one or more
MAVLink 2 frames) and turns received bytes back into records.  The mapping, the
units and the quantisation are specified in ``docs/protocol_mavlink.md``; in short:

=================  ==========================================================================
record             MAVLink 2 messages (swarm dialect = common.xml + SWARM_* messages)
=================  ==========================================================================
Heartbeat          HEARTBEAT (custom_mode = record seq)
SensorFrame        8 x DISTANCE_SENSOR (id 0..7, cm), LOCAL_POSITION_NED (x, y),
                   ATTITUDE (yaw), then SWARM_SENSOR_FRAME (end marker: seq, status, parts)
WheelCommand       SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_BODY_FRD, vx and yaw_rate
NeighbourState     SWARM_NEIGHBOUR_STATE
=================  ==========================================================================

MAVLink 2 is pinned by construction: the generated dialect module
(:mod:`runtime.links.dialect.swarm`, wire protocol 2.0) is used directly, never through
``mavutil`` or the ``MAVLINK20``/``MAVLINK_DIALECT`` environment variables.

Receiving is done in three steps on the raw bytes, *before* pymavlink sees them:

1. framing and CRC (with the message's CRC_EXTRA) -- failures are :class:`MalformedFrame`;
   this also makes pymavlink's ``MAV_IGNORE_CRC`` environment variable irrelevant;
2. signature verification, when a key is set -- failures are :class:`RejectedFrame`.
   The HMAC is checked first and the replay state of a stream is advanced only after
   the frame fully verified.  pymavlink's own ``check_signature`` is never used: it
   moves a stream's timestamp floor *before* checking the HMAC, so one forged frame
   with a far-future timestamp would lock out every later genuine frame;
3. field decoding with the dialect's parser (``parse_buffer``, robust mode, signing
   disabled), then the record mapping.

Departures from plain MAVLink practice, all documented in the protocol page: the
action index and the 32-bit record seq of a WheelCommand ride in the position fields
of SET_POSITION_TARGET_LOCAL_NED that its type_mask marks as ignored; HEARTBEAT's
custom_mode carries the record seq; MAVLink 1 frames are refused.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import hmac
import logging
import math
import re
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract, quantise_distances
from runtime.errors import ConfigError
from runtime.links.base import MalformedFrame, RejectedFrame
from runtime.links.dialect import swarm as dialect
from runtime.messages import (
    BROADCAST_ID,
    MAX_ROBOT_ID,
    Heartbeat,
    MessageError,
    NeighbourState,
    Record,
    RobotStatus,
    Role,
    SensorFrame,
    WheelCommand,
)

__all__ = [
    "COMPONENT_FIRMWARE",
    "COMPONENT_RUNTIME",
    "COMPONENT_NEIGHBOUR",
    "COMPONENT_BRIDGE",
    "COMPONENT_TESTER",
    "LinkRole",
    "SigningConfig",
    "SequenceGap",
    "CodecCounters",
    "MavlinkCodec",
    "load_signing_key",
    "signing_timestamp",
    "WHEEL_COMMAND_TYPE_MASK",
    "MAVLINK_EPOCH_UNIX_S",
]

log = logging.getLogger(__name__)

# ---- wire constants (MAVLink 2 serialisation) ----------------------------------------------
MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
MAX_FRAME_BYTES = 280  # MAVLink 2: 10 header + 255 payload + 2 CRC + 13 signature bytes
HEADER_LEN_V2 = 10
HEADER_LEN_V1 = 6
CRC_LEN = 2
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
_MAGIC_RE = re.compile(b"[\xfd\xfe]")
_CRC = struct.Struct("<H")

#: Signing timestamps count 10 us units since 2015-01-01T00:00:00Z (MAVLink 2 signing spec).
MAVLINK_EPOCH_UNIX_S = 1420070400
_TIMESTAMP_UNITS_PER_S = 100_000
_TIMESTAMP_LIMIT = 1 << 48

# ---- component ids ----------------------------------------------------------------------------
#: robot firmware (the wheels and sensors): the vehicle's autopilot
COMPONENT_FIRMWARE = dialect.MAV_COMP_ID_AUTOPILOT1
#: per-robot runtime (policy) talking to its firmware: a companion computer
COMPONENT_RUNTIME = dialect.MAV_COMP_ID_ONBOARD_COMPUTER
#: the runtime's neighbour channel (NeighbourState broadcasts)
COMPONENT_NEIGHBOUR = dialect.MAV_COMP_ID_ONBOARD_COMPUTER2
#: the SIL bridge when it speaks as itself (radio between runtimes)
COMPONENT_BRIDGE = dialect.MAV_COMP_ID_UDP_BRIDGE
#: test tools and fault injectors (same id ground stations use)
COMPONENT_TESTER = dialect.MAV_COMP_ID_MISSIONPLANNER


class LinkRole(str, enum.Enum):
    """Who is at this end of the link: decides the component id and what is delivered."""

    RUNTIME = "runtime"
    FIRMWARE = "firmware"
    BRIDGE = "bridge"
    NEIGHBOUR = "neighbour"

    @classmethod
    def parse(cls, value: "LinkRole | str") -> "LinkRole":
        try:
            return cls(value)
        except ValueError:
            valid = ", ".join(r.value for r in cls)
            raise ConfigError(f"MAVLink link role must be one of: {valid}; got {value!r}") from None

    @property
    def component_id(self) -> int:
        return _ROLE_COMPONENT[self]

    @property
    def accepts(self) -> tuple[type, ...]:
        """Record types a link of this role delivers (others are ignored, not errors)."""
        return _ROLE_ACCEPTS[self]


_ROLE_COMPONENT = {
    LinkRole.RUNTIME: COMPONENT_RUNTIME,
    LinkRole.FIRMWARE: COMPONENT_FIRMWARE,
    LinkRole.BRIDGE: COMPONENT_BRIDGE,
    LinkRole.NEIGHBOUR: COMPONENT_NEIGHBOUR,
}
_ROLE_ACCEPTS: dict[LinkRole, tuple[type, ...]] = {
    LinkRole.FIRMWARE: (WheelCommand, Heartbeat),
    LinkRole.RUNTIME: (SensorFrame, Heartbeat, NeighbourState),
    LinkRole.NEIGHBOUR: (NeighbourState, Heartbeat),
    LinkRole.BRIDGE: (SensorFrame, WheelCommand, NeighbourState, Heartbeat),
}

# ---- record <-> message constants ------------------------------------------------------------
_HEARTBEAT_TYPE = {
    Role.FIRMWARE: dialect.MAV_TYPE_GROUND_ROVER,
    Role.RUNTIME: dialect.MAV_TYPE_ONBOARD_CONTROLLER,
    Role.BRIDGE: dialect.MAV_TYPE_GCS,
}
_HEARTBEAT_ROLE = {v: k for k, v in _HEARTBEAT_TYPE.items()}
_STATUS_STATE = {
    RobotStatus.OK: dialect.MAV_STATE_ACTIVE,
    RobotStatus.STOPPED_BY_TIMEOUT: dialect.MAV_STATE_CRITICAL,
    RobotStatus.FAULT: dialect.MAV_STATE_EMERGENCY,
    RobotStatus.BOOTING: dialect.MAV_STATE_BOOT,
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
    dialect.MAV_STATE_POWEROFF: RobotStatus.FAULT,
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
#: body frames accepted for a WheelCommand (BODY_NED/BODY_OFFSET_NED: older senders; same meaning for velocities)
_BODY_FRAMES = (dialect.MAV_FRAME_BODY_FRD, dialect.MAV_FRAME_BODY_NED, dialect.MAV_FRAME_BODY_OFFSET_NED)

_PART_DISTANCE_ALL = 0xFF
_PART_POSITION = dialect.SWARM_FRAME_PART_LOCAL_POSITION_NED
_PART_ATTITUDE = dialect.SWARM_FRAME_PART_ATTITUDE
_PARTS_ALL = _PART_DISTANCE_ALL | _PART_POSITION | _PART_ATTITUDE
_FLAG_POSE_VALID = dialect.SWARM_FRAME_FLAGS_POSE_VALID
_UINT32_LIMIT = 1 << 32


def _f32(value: float) -> float:
    """The float32 a MAVLink float field will carry, as a Python float."""
    return float(np.float32(value))


def signing_timestamp(unix_time_s: float) -> int:
    """MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) for a UNIX time."""
    return max(0, int((unix_time_s - MAVLINK_EPOCH_UNIX_S) * _TIMESTAMP_UNITS_PER_S))


def load_signing_key(
    signing_key: bytes | bytearray | None = None, signing_key_file: str | Path | None = None
) -> bytes | None:
    """The 32-byte secret key from ``signing_key`` or ``signing_key_file`` (not both).

    A key file holds either the 32 raw bytes or 64 hexadecimal digits (whitespace ignored).
    """
    if signing_key is not None and signing_key_file is not None:
        raise ConfigError("give signing_key or signing_key_file, not both")
    if signing_key_file is not None:
        path = Path(signing_key_file)
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise ConfigError(f"cannot read MAVLink signing key file {path}: {exc.strerror or exc}") from None
        text = raw.strip()
        if len(raw) == 32:
            signing_key = raw
        elif len(text) == 64 and re.fullmatch(rb"[0-9a-fA-F]{64}", text):
            signing_key = bytes.fromhex(text.decode())
        else:
            raise ConfigError(
                f"MAVLink signing key file {path} must hold 32 raw bytes or 64 hex digits; it holds {len(raw)} bytes"
            )
    if signing_key is None:
        return None
    if not isinstance(signing_key, (bytes, bytearray)) or len(signing_key) != 32:
        got = f"{len(signing_key)} bytes" if isinstance(signing_key, (bytes, bytearray)) else type(signing_key).__name__
        raise ConfigError(f"MAVLink signing key must be 32 bytes; got {got}")
    return bytes(signing_key)


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 message signing.  With a config, every frame out is signed and every frame in must be.

    ``link_id`` is this sender's signing link id (part of the replay-protection stream key).
    ``max_future_s``: a frame whose timestamp is further ahead of the local clock is refused.
    ``max_new_stream_age_s``: the first frame of a stream may be at most this far behind the
    local clock (refuses replays of recorded traffic after a restart); ``None`` disables it.
    """

    key: bytes
    link_id: int = 0
    max_future_s: float = 60.0
    max_new_stream_age_s: float | None = 60.0

    def __post_init__(self) -> None:
        if not isinstance(self.key, (bytes, bytearray)) or len(self.key) != 32:
            raise ConfigError("MAVLink signing key must be 32 bytes")
        if not isinstance(self.link_id, int) or not 0 <= self.link_id <= 255:
            raise ConfigError(f"signing link_id must be 0..255; got {self.link_id!r}")
        if not self.max_future_s > 0:
            raise ConfigError(f"max_future_s must be > 0; got {self.max_future_s!r}")
        if self.max_new_stream_age_s is not None and not self.max_new_stream_age_s > 0:
            raise ConfigError(f"max_new_stream_age_s must be > 0 or None; got {self.max_new_stream_age_s!r}")


@dataclass(frozen=True)
class SequenceGap:
    """``frames`` MAVLink frames of one sender never arrived (8-bit header seq gap)."""

    system_id: int
    component_id: int
    frames: int


@dataclass
class CodecCounters:
    """What the codec saw beyond :class:`~runtime.links.base.LinkStats`.

    ``ignored``: well-formed messages that are no record for this role (other message
    types, other robots' traffic, ground stations); ``echoes``: own frames heard back
    (multicast loopback); ``incomplete``: sensor frames not delivered because a part was
    missing; ``internal_errors``: exceptions from the decoder turned into MalformedFrame
    (should stay 0; the fuzz tests check it).
    """

    ignored: int = 0
    echoes: int = 0
    incomplete: int = 0
    internal_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


Decoded = Record | MalformedFrame | RejectedFrame | SequenceGap


class _Signer:
    """Outgoing signatures: HMAC-SHA256 (first 6 bytes) over frame + link id + timestamp."""

    def __init__(self, config: SigningConfig, clock: Callable[[], float]) -> None:
        self._key = bytes(config.key)
        self._link_id = config.link_id
        self._clock = clock
        self._last = -1

    def next_timestamp(self) -> int:
        # strictly increasing even if the wall clock steps back or two frames share a 10 us tick
        ts = max(signing_timestamp(self._clock()), self._last + 1)
        if ts >= _TIMESTAMP_LIMIT:
            raise MessageError("MAVLink signing timestamp overflowed 48 bits; check the clock")
        self._last = ts
        return ts

    def sign(self, frame: bytes, crc_extra: int) -> bytes:
        """Sign an unsigned MAVLink 2 frame (sets the SIGNED flag, so the CRC is recomputed)."""
        out = bytearray(frame)
        out[2] |= IFLAG_SIGNED
        crc = dialect.x25crc(out[1:-CRC_LEN])
        crc.accumulate(bytes((crc_extra,)))
        out[-CRC_LEN:] = _CRC.pack(crc.crc)
        out.append(self._link_id)
        out += self.next_timestamp().to_bytes(6, "little")
        out += hashlib.sha256(self._key + out).digest()[:6]
        return bytes(out)


class _Verifier:
    """Incoming signatures and replay protection, on the raw frame bytes.

    Order matters: HMAC first; only a frame whose HMAC matches and whose timestamp is
    acceptable advances its stream's floor.  (pymavlink advances the floor first.)
    """

    def __init__(self, config: SigningConfig, clock: Callable[[], float]) -> None:
        self._key = bytes(config.key)
        self._clock = clock
        self._max_future = int(config.max_future_s * _TIMESTAMP_UNITS_PER_S)
        self._max_new_age = (
            None if config.max_new_stream_age_s is None else int(config.max_new_stream_age_s * _TIMESTAMP_UNITS_PER_S)
        )
        #: (link id, system id, component id) -> last accepted timestamp
        self.streams: dict[tuple[int, int, int], int] = {}

    def verify(self, frame: bytes, system_id: int, component_id: int) -> None:
        if len(frame) < HEADER_LEN_V2 + CRC_LEN + SIGNATURE_LEN or not frame[2] & IFLAG_SIGNED:
            raise RejectedFrame(f"unsigned frame from system {system_id} component {component_id}; signing is required")
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            raise RejectedFrame(f"bad signature on a frame from system {system_id} component {component_id}")
        link_id = frame[-SIGNATURE_LEN]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, system_id, component_id)
        now = signing_timestamp(self._clock())
        if timestamp > now + self._max_future:
            raise RejectedFrame(
                f"signed frame from system {system_id} is {(timestamp - now) / _TIMESTAMP_UNITS_PER_S:.1f} s "
                f"in the future (limit {self._max_future / _TIMESTAMP_UNITS_PER_S:.0f} s)"
            )
        last = self.streams.get(stream)
        if last is not None:
            if timestamp <= last:
                raise RejectedFrame(
                    f"replayed or reordered frame from system {system_id} (timestamp {timestamp} <= {last})"
                )
        elif self._max_new_age is not None and timestamp < now - self._max_new_age:
            raise RejectedFrame(
                f"first signed frame of stream {stream} is {(now - timestamp) / _TIMESTAMP_UNITS_PER_S:.1f} s old"
            )
        self.streams[stream] = timestamp


@dataclass
class _PendingFrame:
    time_boot_ms: int
    distances_cm: list[int]
    parts: int = 0
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0


class MavlinkCodec:
    """Records <-> MAVLink 2 bytes for one end of a link.

    ``role`` and ``robot_id`` decide the component id, which records are delivered and
    which destination a WheelCommand must have; ``robot_id`` may be ``None`` only for
    the bridge (it speaks for many robots).  The system id of every frame is the robot
    id of the record it carries.  ``framing="datagram"`` treats every :meth:`feed` as
    whole frames (UDP); ``"stream"`` keeps partial frames between calls (serial).
    ``clock`` (UNIX seconds) drives signing timestamps; ``monotonic`` the time_boot_ms
    of frames whose record has no time.
    """

    def __init__(
        self,
        role: LinkRole | str = LinkRole.RUNTIME,
        robot_id: int | None = None,
        *,
        signing: SigningConfig | None = None,
        contract: Contract = CONTRACT_V1,
        framing: str = "datagram",
        clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.role = LinkRole.parse(role)
        if robot_id is None and self.role is not LinkRole.BRIDGE:
            raise ConfigError(f"a MAVLink link with role {self.role.value!r} needs robot_id (1..{MAX_ROBOT_ID})")
        if robot_id is not None and (
            not isinstance(robot_id, int) or isinstance(robot_id, bool) or not 1 <= robot_id <= MAX_ROBOT_ID
        ):
            raise ConfigError(f"robot_id must be an integer in 1..{MAX_ROBOT_ID}; got {robot_id!r}")
        if framing not in ("datagram", "stream"):
            raise ConfigError(f"framing must be 'datagram' or 'stream'; got {framing!r}")
        if contract.n_sensors > 8:
            raise ConfigError("the MAVLink mapping carries at most 8 distance sensors (SWARM_FRAME_PART bits 0..7)")
        self.robot_id = robot_id
        self.component_id = self.role.component_id
        self.contract = contract
        self.signing = signing
        self.counters = CodecCounters()
        self._stream = framing == "stream"
        self._monotonic = monotonic
        self._t0 = monotonic()
        self._signer = _Signer(signing, clock) if signing is not None else None
        self._verifier = _Verifier(signing, clock) if signing is not None else None
        # one MAVLink object packs every frame (its srcSystem/seq are set per frame), another parses
        self._packer = dialect.MAVLink(None, srcSystem=robot_id or 0, srcComponent=self.component_id)
        self._parser = dialect.MAVLink(None, srcSystem=robot_id or 0, srcComponent=self.component_id)
        self._parser.robust_parsing = True  # bad data comes back as MAVLink_bad_data, not exceptions
        self._tx_seq: dict[int, int] = {}
        self._rx_seq: dict[tuple[int, int], int] = {}
        self._pending: dict[tuple[int, int], _PendingFrame] = {}
        self._buf = bytearray()
        #: frames of the last :meth:`feed` that passed CRC, signature and parsing (records or
        #: not) and come from a sender this end may answer: for firmware and runtime, its own
        #: robot; for the other roles, anyone.  A ``udpin`` link learns its peer from these.
        self.last_feed_verified = 0
        self._max_cm = int(round(contract.range_max_m * 100.0))
        self._min_cm = int(round(contract.range_min_m * 100.0))
        # DISTANCE_SENSOR orientation: MAV_SENSOR_ROTATION_CUSTOM with the exact direction as a
        # body-FRD quaternion (yaw about z-down = minus the contract's ccw angle)
        self._sensor_quaternions = [
            (math.cos(-a / 2.0), 0.0, 0.0, math.sin(-a / 2.0)) for a in contract.sensor_angles_rad
        ]

    # ---- encoding --------------------------------------------------------------------------
    def encode(self, record: Record) -> bytes:
        """The datagram for one record: its frames back to back, each with the next header seq.

        Raises :class:`MessageError` for a record this link cannot carry (another robot's
        record on a per-robot link; a time outside the 32-bit millisecond range).
        """
        sysid = record.robot_id
        if self.robot_id is not None and self.role is not LinkRole.BRIDGE and sysid != self.robot_id:
            raise MessageError(
                f"this {self.role.value} link speaks for robot {self.robot_id}; "
                f"{type(record).__name__} is for robot {sysid}"
            )
        if isinstance(record, SensorFrame):
            messages = self._sensor_frame_messages(record)
        elif isinstance(record, WheelCommand):
            messages = [self._wheel_command_message(record)]
        elif isinstance(record, NeighbourState):
            messages = [self._neighbour_message(record)]
        elif isinstance(record, Heartbeat):
            messages = [self._heartbeat_message(record)]
        else:
            raise MessageError(
                f"no MAVLink mapping for {type(record).__name__}; records: "
                "SensorFrame, WheelCommand, NeighbourState, Heartbeat"
            )
        return b"".join(self._frame(msg, sysid) for msg in messages)

    def quantise(self, record: Record) -> Record:
        """``record`` exactly as a receiver decodes it (what :meth:`encode` rounds).

        Times to 1 ms, readings to 1 cm (contract grid, ``inf`` beyond range), poses and
        velocities to float32.  Raises MessageError where :meth:`encode` would.
        """
        if isinstance(record, SensorFrame):
            return dataclasses.replace(
                record,
                time_s=self._time_ms(record.time_s) / 1000.0,
                readings_m=self._readings_m(self._distances_cm(record.readings_m)),
                pose=tuple(_f32(p) for p in record.pose),
            )
        if isinstance(record, NeighbourState):
            return dataclasses.replace(
                record,
                time_s=self._time_ms(record.time_s) / 1000.0,
                readings_m=self._readings_m(self._distances_cm(record.readings_m)),
                pose=tuple(_f32(p) for p in record.pose),
            )
        if isinstance(record, WheelCommand):
            return dataclasses.replace(
                record, linear_mps=_f32(record.linear_mps), angular_radps=-_f32(-record.angular_radps)
            )
        return record

    def encode_message(self, msg: Any, system_id: int | None = None) -> bytes:
        """One frame for any message of the swarm dialect, with this link's ids, seq and signing."""
        sysid = self.robot_id if system_id is None else system_id
        if sysid is None or not 1 <= sysid <= 255:
            raise MessageError(f"encode_message needs a system id in 1..255; got {sysid!r}")
        return self._frame(msg, sysid)

    def skip_sequence(self, system_id: int, frames: int = 1) -> None:
        """Use up ``frames`` header sequence numbers of ``system_id`` without sending (loss simulation)."""
        self._tx_seq[system_id] = (self._tx_seq.get(system_id, 0) + frames) % 256

    def _frame(self, msg: Any, sysid: int) -> bytes:
        packer = self._packer
        packer.srcSystem = sysid
        packer.srcComponent = self.component_id
        packer.seq = self._tx_seq.get(sysid, 0)
        try:
            frame = msg.pack(packer)
        except (struct.error, OverflowError, TypeError, ValueError) as exc:
            raise MessageError(f"{msg.get_type()} cannot be packed: {exc}") from None
        self._tx_seq[sysid] = (packer.seq + 1) % 256
        if self._signer is not None:
            frame = self._signer.sign(frame, msg.crc_extra)
        return frame

    def _time_ms(self, time_s: float) -> int:
        ms = round(time_s * 1000.0)
        if not 0 <= ms < _UINT32_LIMIT:
            limit = (_UINT32_LIMIT - 1) / 1000.0
            raise MessageError(f"time_s must be in 0..{limit} s on MAVLink (uint32 ms); got {time_s!r}")
        return ms

    def _now_ms(self) -> int:
        return int((self._monotonic() - self._t0) * 1000.0) % _UINT32_LIMIT

    def _distances_cm(self, readings_m: tuple[float, ...]) -> list[int]:
        q = quantise_distances(np.asarray(readings_m, dtype=np.float64), self.contract)
        nothing = self._max_cm + 1
        with np.errstate(invalid="ignore", over="ignore"):
            cm = np.where(np.isfinite(q), np.round(q * 100.0), nothing)
        return [int(c) for c in np.minimum(cm, nothing)]

    def _readings_m(self, distances_cm: list[int]) -> tuple[float, ...]:
        """Centimetres (above max_distance = nothing seen) -> metres on the contract's grid."""
        d = np.asarray(distances_cm, dtype=np.float64)
        metres = np.where(d <= self._max_cm, d * 0.01, np.inf)
        return tuple(float(v) for v in quantise_distances(metres, self.contract))

    def _sensor_frame_messages(self, frame: SensorFrame) -> list[Any]:
        t_ms = self._time_ms(frame.time_s)
        cm = self._distances_cm(frame.readings_m)
        msgs: list[Any] = []
        for i, c in enumerate(cm):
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
        # world (x forward, y left, z up, yaw ccw) -> NED (north = +x, east = -y, down = -z): negations are exact
        msgs.append(dialect.MAVLink_local_position_ned_message(t_ms, x, -y, 0.0, 0.0, 0.0, 0.0))
        msgs.append(dialect.MAVLink_attitude_message(t_ms, 0.0, 0.0, -yaw, 0.0, 0.0, 0.0))
        msgs.append(
            dialect.MAVLink_swarm_sensor_frame_message(
                time_boot_ms=t_ms,
                seq=frame.seq,
                parts=((1 << self.contract.n_sensors) - 1) | _PART_POSITION | _PART_ATTITUDE,
                status=int(frame.status),
                flags=_FLAG_POSE_VALID if frame.pose_valid else 0,
            )
        )
        return msgs

    def _wheel_command_message(self, cmd: WheelCommand) -> Any:
        return dialect.MAVLink_set_position_target_local_ned_message(
            time_boot_ms=self._now_ms(),
            target_system=cmd.robot_id,
            target_component=COMPONENT_FIRMWARE,
            coordinate_frame=dialect.MAV_FRAME_BODY_FRD,
            type_mask=WHEEL_COMMAND_TYPE_MASK,
            # ignored by type_mask; carry the action and the 32-bit seq exactly (small ints in float32)
            x=float(cmd.action + 1),
            y=float(cmd.seq >> 16),
            z=float(cmd.seq & 0xFFFF),
            vx=cmd.linear_mps,
            vy=0.0,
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
        return dialect.MAVLink_heartbeat_message(
            type=_HEARTBEAT_TYPE[hb.role],
            autopilot=dialect.MAV_AUTOPILOT_GENERIC if hb.role is Role.FIRMWARE else dialect.MAV_AUTOPILOT_INVALID,
            base_mode=dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            custom_mode=hb.seq,
            system_status=_STATUS_STATE[hb.status],
            mavlink_version=3,
        )

    # ---- decoding --------------------------------------------------------------------------
    def feed(self, data: bytes | bytearray | memoryview) -> list[Decoded]:
        """Everything ``data`` decodes to, in order: records, errors (as values), sequence gaps.

        Never raises: bad input comes back as :class:`MalformedFrame` or
        :class:`RejectedFrame` instances.  In datagram framing, bytes left over after the
        last complete frame are one MalformedFrame; in stream framing they wait for more.
        """
        out: list[Decoded] = []
        self.last_feed_verified = 0
        if not self._stream:
            self._split(bytearray(data), out, final=True)
            return out
        self._buf += data
        used = self._split(self._buf, out, final=False)
        del self._buf[:used]  # what is left (<= MAX_FRAME_BYTES): a frame start, or junk a next read may continue
        return out

    def decode(self, frame: bytes | bytearray) -> Record | None:
        """The record that one datagram's bytes complete, or ``None`` (nothing for this role yet).

        Raises the first MalformedFrame or RejectedFrame met; independent of the framing
        (the stream buffer is untouched).  For tests and benchmarks.
        """
        out: list[Decoded] = []
        self.last_feed_verified = 0
        self._split(bytearray(frame), out, final=True)
        record = None
        for item in out:
            if isinstance(item, (MalformedFrame, RejectedFrame)):
                raise item
            if not isinstance(item, SequenceGap):
                record = item
        return record

    def _split(self, buf: bytearray, out: list[Decoded], final: bool) -> int:
        """Find frames in ``buf``, decode them into ``out``; returns how many bytes were used."""
        pos = 0
        junk_from = -1
        n = len(buf)
        while pos < n:
            if buf[pos] != MAGIC_V2 and buf[pos] != MAGIC_V1:
                if junk_from < 0:
                    junk_from = pos
                m = _MAGIC_RE.search(buf, pos)
                pos = n if m is None else m.start()
                continue
            size = self._frame_size(buf, pos)
            if size is None or n - pos < size:
                if not final:
                    break  # the start of a frame: wait for the rest
                size = 0  # nothing more will come: a false start, or a frame cut short
            frame = bytes(buf[pos : pos + size])
            if size == 0 or self._check_crc(frame) is not None:
                # not a frame after all: resynchronise on the next magic byte
                if junk_from < 0:
                    junk_from = pos
                pos += 1
                continue
            if junk_from >= 0:
                out.append(MalformedFrame(f"{pos - junk_from} bytes that are no valid MAVLink frame"))
                junk_from = -1
            pos += size
            self._decode_frame_into(frame, out)
        if final:
            start = junk_from if junk_from >= 0 else pos
            if start < n:
                out.append(MalformedFrame(f"{n - start} bytes that are no complete MAVLink frame (cut or corrupt)"))
            return n
        if junk_from >= 0:
            if n - junk_from <= MAX_FRAME_BYTES:
                # hold a short run of junk (it is counted when a frame or more junk follows):
                # one run is one MalformedFrame however the reads split it
                return junk_from
            out.append(MalformedFrame(f"{pos - junk_from} bytes that are no valid MAVLink frame"))
        return pos

    @staticmethod
    def _frame_size(buf: bytes | bytearray, pos: int) -> int | None:
        if buf[pos] == MAGIC_V2:
            if len(buf) - pos < 3:
                return None
            size = HEADER_LEN_V2 + buf[pos + 1] + CRC_LEN
            if buf[pos + 2] & IFLAG_SIGNED:
                size += SIGNATURE_LEN
            return size
        if len(buf) - pos < 2:
            return None
        return HEADER_LEN_V1 + buf[pos + 1] + CRC_LEN

    @staticmethod
    def _check_crc(frame: bytes) -> str | None:
        """Why ``frame`` (complete, by its length byte) is not a valid frame, or None."""
        if frame[0] == MAGIC_V2:
            if len(frame) < HEADER_LEN_V2 + CRC_LEN:
                return "short frame"
            if frame[2] & ~IFLAG_SIGNED:
                return f"unknown incompat_flags 0x{frame[2]:02x}"
            msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
            end = HEADER_LEN_V2 + frame[1]
        else:
            if len(frame) < HEADER_LEN_V1 + CRC_LEN:
                return "short frame"
            msgid = frame[5]
            end = HEADER_LEN_V1 + frame[1]
        msgtype = dialect.mavlink_map.get(msgid)
        if msgtype is None:
            return f"unknown message id {msgid} (its CRC cannot be checked)"
        crc = dialect.x25crc(frame[1:end])
        crc.accumulate(bytes((msgtype.crc_extra,)))
        if crc.crc != _CRC.unpack_from(frame, end)[0]:
            return f"bad CRC in message id {msgid}"
        return None

    def _decode_frame_into(self, frame: bytes, out: list[Decoded]) -> None:
        try:
            record = self._decode_checked_frame(frame, out)
        except (MalformedFrame, RejectedFrame) as exc:
            out.append(exc)
            return
        except MessageError as exc:
            out.append(MalformedFrame(f"frame does not decode into a valid record: {exc}"))
            return
        except Exception as exc:  # never let the decoder's bugs escape the link
            self.counters.internal_errors += 1
            log.warning("MAVLink decoder failed on a frame (%s); counted as malformed", exc, exc_info=True)
            out.append(MalformedFrame(f"decoder error: {type(exc).__name__}: {exc}"))
            return
        if record is not None:
            out.append(record)

    def _decode_checked_frame(self, frame: bytes, out: list[Decoded]) -> Record | None:
        """A CRC-valid frame -> record; signature, sequence, role and destination applied."""
        if frame[0] != MAGIC_V2:
            raise RejectedFrame("MAVLink 1 frame; this link speaks MAVLink 2 only")
        sysid, compid, seq = frame[5], frame[6], frame[4]
        if self._verifier is not None:
            self._verifier.verify(frame, sysid, compid)
        msg = self._parse(frame)
        if self.role in (LinkRole.BRIDGE, LinkRole.NEIGHBOUR) or sysid == self.robot_id:
            self.last_feed_verified += 1
        if self._is_echo(sysid, compid):
            self.counters.echoes += 1
            return None
        self._track_sequence(sysid, compid, seq, out)
        if not 1 <= sysid <= MAX_ROBOT_ID:
            self.counters.ignored += 1  # ground stations (255) and the like: not a robot
            return None
        record = self._to_record(msg, sysid, compid)
        if record is None:
            return None
        if not isinstance(record, self.role.accepts) or not self._addressed_to_me(record, sysid):
            self.counters.ignored += 1
            return None
        return record

    def _parse(self, frame: bytes) -> Any:
        parser = self._parser
        try:
            msgs = parser.parse_buffer(frame)
        finally:
            if parser.buf_len() != 0:  # cannot happen for one complete frame; never carry state over
                parser.buf = bytearray()
                parser.buf_index = 0
                parser.expected_length = dialect.HEADER_LEN_V1 + 2
        if not msgs or len(msgs) != 1:
            raise MalformedFrame(f"parser returned {len(msgs or [])} messages for one frame")
        msg = msgs[0]
        if isinstance(msg, (dialect.MAVLink_bad_data, dialect.MAVLink_unknown)):
            raise MalformedFrame(f"pymavlink refused the frame: {getattr(msg, 'reason', msg.get_type())}")
        return msg

    def _is_echo(self, sysid: int, compid: int) -> bool:
        if compid != self.component_id:
            return False
        return self.role is LinkRole.BRIDGE or sysid == self.robot_id

    def _track_sequence(self, sysid: int, compid: int, seq: int, out: list[Decoded]) -> None:
        key = (sysid, compid)
        expected = self._rx_seq.get(key)
        if expected is not None:
            gap = (seq - expected) % 256
            if gap >= 128:
                return  # late or duplicated frame: not a loss, and the stream does not move back
            if gap:
                out.append(SequenceGap(sysid, compid, gap))
        self._rx_seq[key] = (seq + 1) % 256

    def _addressed_to_me(self, record: Record, sysid: int) -> bool:
        if self.role is LinkRole.BRIDGE or self.robot_id is None:
            return True
        if isinstance(record, SensorFrame):
            return record.robot_id == self.robot_id  # a runtime serves one robot's firmware
        if isinstance(record, NeighbourState):
            return record.robot_id != self.robot_id
        return True

    def _to_record(self, msg: Any, sysid: int, compid: int) -> Record | None:
        mid = msg.get_msgId()
        if mid == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            role = _HEARTBEAT_ROLE.get(msg.type)
            if role is None:
                self.counters.ignored += 1  # some other vehicle type: not one of ours
                return None
            status = _STATE_STATUS.get(msg.system_status)
            if status is None:
                raise MalformedFrame(f"HEARTBEAT.system_status {msg.system_status} is no MAV_STATE")
            return Heartbeat(robot_id=sysid, seq=msg.custom_mode, role=role, status=status)
        if mid == dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            return self._to_wheel_command(msg, sysid)
        if mid == dialect.MAVLINK_MSG_ID_SWARM_NEIGHBOUR_STATE:
            if msg.robot_id != sysid:
                raise MalformedFrame(f"SWARM_NEIGHBOUR_STATE.robot_id {msg.robot_id} differs from system id {sysid}")
            return NeighbourState(
                robot_id=sysid,
                seq=msg.seq,
                time_s=msg.time_boot_ms / 1000.0,
                pose=(msg.x, msg.y, msg.yaw),
                readings_m=self._readings_m(list(msg.distances)[: self.contract.n_sensors]),
            )
        if mid in (
            dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR,
            dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            dialect.MAVLINK_MSG_ID_ATTITUDE,
            dialect.MAVLINK_MSG_ID_SWARM_SENSOR_FRAME,
        ):
            return self._assemble(msg, mid, (sysid, compid))
        self.counters.ignored += 1
        return None

    def _to_wheel_command(self, msg: Any, sysid: int) -> WheelCommand:
        target = msg.target_system
        if self.role is LinkRole.FIRMWARE:
            if target not in (BROADCAST_ID, self.robot_id):
                raise RejectedFrame(f"WheelCommand for robot {target}; this is robot {self.robot_id}")
            if msg.target_component not in (0, self.component_id):
                raise RejectedFrame(
                    f"WheelCommand for component {msg.target_component}; firmware is {self.component_id}"
                )
        if msg.coordinate_frame not in _BODY_FRAMES:
            raise MalformedFrame(
                f"SET_POSITION_TARGET_LOCAL_NED.coordinate_frame {msg.coordinate_frame} is no body frame "
                f"(valid: {', '.join(str(f) for f in _BODY_FRAMES)})"
            )
        if msg.type_mask & _WHEEL_REQUIRED_FIELDS:
            raise MalformedFrame(f"SET_POSITION_TARGET_LOCAL_NED.type_mask 0x{msg.type_mask:x} ignores vx or yaw_rate")
        action, hi, lo = msg.x - 1.0, msg.y, msg.z
        if not (action.is_integer() and -1 <= action <= 127):
            raise MalformedFrame(f"action field x={msg.x!r} is not action+1 in 0..128")
        if not (hi.is_integer() and lo.is_integer() and 0 <= hi <= 0xFFFF and 0 <= lo <= 0xFFFF):
            raise MalformedFrame(f"seq fields y={hi!r}, z={lo!r} are not 16-bit integers")
        robot = target if target != BROADCAST_ID else (self.robot_id or sysid)
        return WheelCommand(
            robot_id=robot,
            seq=(int(hi) << 16) | int(lo),
            linear_mps=msg.vx,
            angular_radps=-msg.yaw_rate,
            action=int(action),
        )

    def _assemble(self, msg: Any, mid: int, key: tuple[int, int]) -> SensorFrame | None:
        t_ms = msg.time_boot_ms
        pending = self._pending.get(key)
        if mid == dialect.MAVLINK_MSG_ID_SWARM_SENSOR_FRAME:
            self._pending.pop(key, None)
            required = (1 << self.contract.n_sensors) - 1
            if msg.flags & _FLAG_POSE_VALID:
                required |= _PART_POSITION | _PART_ATTITUDE
            got = pending.parts if pending is not None and pending.time_boot_ms == t_ms else 0
            if msg.parts & ~_PARTS_ALL or msg.parts & required != required or got & msg.parts != msg.parts:
                self.counters.incomplete += 1
                log.debug("sensor frame seq %d from %s incomplete: parts 0x%x of 0x%x", msg.seq, key, got, msg.parts)
                return None
            assert pending is not None
            have_pose = msg.parts & (_PART_POSITION | _PART_ATTITUDE) == (_PART_POSITION | _PART_ATTITUDE)
            return SensorFrame(
                robot_id=key[0],
                seq=msg.seq,
                time_s=t_ms / 1000.0,
                readings_m=self._readings_m(pending.distances_cm),
                pose=(pending.x_m, pending.y_m, pending.yaw_rad) if have_pose else (0.0, 0.0, 0.0),
                pose_valid=bool(msg.flags & _FLAG_POSE_VALID),
                status=self._status(msg.status),
            )
        if pending is None or pending.time_boot_ms != t_ms:
            if pending is not None and pending.parts:
                self.counters.incomplete += 1  # the previous frame never got its end marker
            pending = _PendingFrame(t_ms, [self._max_cm + 1] * self.contract.n_sensors)
            self._pending[key] = pending
        if mid == dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            if not 0 <= msg.id < self.contract.n_sensors:
                raise MalformedFrame(f"DISTANCE_SENSOR.id {msg.id} is outside 0..{self.contract.n_sensors - 1}")
            c = msg.current_distance
            pending.distances_cm[msg.id] = c if c <= msg.max_distance else self._max_cm + 1
            pending.parts |= 1 << msg.id
        elif mid == dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            pending.x_m, pending.y_m = msg.x, -msg.y
            pending.parts |= _PART_POSITION
        else:
            pending.yaw_rad = -msg.yaw
            pending.parts |= _PART_ATTITUDE
        return None

    @staticmethod
    def _status(value: int) -> RobotStatus:
        try:
            return RobotStatus(value)
        except ValueError:
            valid = ", ".join(f"{s.value} ({s.name})" for s in RobotStatus)
            raise MalformedFrame(f"SWARM_SENSOR_FRAME.status {value} is no robot status; valid: {valid}") from None

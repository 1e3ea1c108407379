"""CAN frame codec: records <-> 29-bit extended frames, classic (8 bytes) or CAN FD (64 bytes).

Pure Python and ``struct``; python-can is not imported here, so the codec can be
fuzzed and benchmarked alone.  ``docs/protocol_can.md`` is the wire specification;
this module is its implementation.  In short:

* identifier (29 bits, most significant first, lower id wins arbitration)::

      28..25 message type   24..17 source robot id   16..9 destination (0 = broadcast)
      8 authenticated   7..3 reserved (0)   2..0 frame index of a multi-frame transfer

* every record body starts with an 8-bit link sequence number (per source and
  message type) and ends with a CRC-16/CCITT-FALSE over the identifier's type,
  source and destination bytes followed by the body (little-endian, like every field);
* classic CAN splits a body into 8-byte frames, index 0, 1, ...; CAN FD sends it in
  one frame padded to the next FD length.  A receiver accepts both forms.
* an authenticated record (identifier bit 8 set) carries a freshness value and a MAC
  between its payload and its CRC (:data:`AUTH_TRAILER_BYTES`); sealing and checking
  them is :mod:`runtime.links.can_auth`, reassembly :mod:`runtime.links.can_reassembly`.

Quantisation (what :func:`quantise` returns, applied on the wire):

* readings: unsigned 16-bit count of ``contract.reading_quantum_m`` (1 cm in contract
  v1), rounded half-to-even like ``readings_from_distances``; ``0xFFFF`` = nothing seen
  (``inf``), also used for distances of 655.35 m and beyond.  A distance already on the
  contract grid (``quantise_distances``) is carried exactly.
* poses: IEEE float32 (round to nearest; a yaw that would round past the +-4 pi limit
  is rounded toward zero instead).
* ``time_s``: float64, exact.
* WheelCommand: ``linear_mps`` as int16 in 0.1 mm/s, ``angular_radps`` as int16 in
  mrad/s, so the contract's action table (40 mm/s, 1 rad/s) is carried exactly.
* ``seq``, ids, ``status``, ``pose_valid``, ``action``, heartbeat ``role`` and ``instance``: exact.
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass

from runtime.contract import CONTRACT_V1, Contract
from runtime.links.base import MalformedFrame
from runtime.messages import (
    BROADCAST_ID,
    MAX_POSITION_M,
    MAX_ROBOT_ID,
    MAX_YAW_RAD,
    Heartbeat,
    MessageError,
    NeighbourState,
    Record,
    Role,
    SensorFrame,
    WheelCommand,
)
from runtime.protocol import CAN_AUTH_FRESHNESS_BYTES, CAN_AUTH_MAC_BYTES

__all__ = [
    "MsgType",
    "CanHeader",
    "CanFrame",
    "CAN_LINK_ROLES",
    "CAN_ROLES",
    "CLASSIC_PAYLOAD_BYTES",
    "FD_PAYLOAD_BYTES",
    "AUTH_TRAILER_BYTES",
    "CRC_BYTES",
    "LINK_SEQ_MODULUS",
    "body_length",
    "wire_body_length",
    "frame_count",
    "fd_frame_length",
    "header_for",
    "encode_body",
    "decode_body",
    "decode_payload",
    "check_crc",
    "append_crc",
    "encode",
    "split_body",
    "quantise",
    "Verdict",
    "screen",
    "acceptance_filters",
]

CLASSIC_PAYLOAD_BYTES = 8
FD_PAYLOAD_BYTES = 64
#: The data lengths a CAN FD frame can have (DLC 0..15).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_TYPE_SHIFT = 25
_SOURCE_SHIFT = 17
_DEST_SHIFT = 9
_RESERVED_SHIFT = 3
_TYPE_MASK = 0xF << _TYPE_SHIFT
_SOURCE_MASK = 0xFF << _SOURCE_SHIFT
_DEST_MASK = 0xFF << _DEST_SHIFT
_AUTH_BIT = 1 << 8
_RESERVED_MASK = 0x1F << _RESERVED_SHIFT
_INDEX_MASK = 0x7
_EXTENDED_ID_MASK = (1 << 29) - 1

#: The link sequence is 8 bits: it counts modulo this.
LINK_SEQ_MODULUS = 256
#: Reading count meaning "nothing seen".
_NOTHING_SEEN = 0xFFFF
_LINEAR_PER_MPS = 10_000  # 0.1 mm/s units
_ANGULAR_PER_RADPS = 1_000  # mrad/s units
_CRC_INIT = 0xFFFF


class MsgType(enum.IntEnum):
    """Message type, the top 4 identifier bits: lower value = higher bus priority."""

    WHEEL_COMMAND = 1
    SENSOR_FRAME = 2
    NEIGHBOUR_STATE = 3
    HEARTBEAT_FIRMWARE = 4
    HEARTBEAT_RUNTIME = 5
    HEARTBEAT_BRIDGE = 6


_HEARTBEAT_TYPE = {
    Role.FIRMWARE: MsgType.HEARTBEAT_FIRMWARE,
    Role.RUNTIME: MsgType.HEARTBEAT_RUNTIME,
    Role.BRIDGE: MsgType.HEARTBEAT_BRIDGE,
}
_HEARTBEAT_ROLE = {t: r for r, t in _HEARTBEAT_TYPE.items()}

# Body layouts without the trailing CRC (little-endian, no padding).
_SENSOR = struct.Struct("<BId8H3fB")  # lseq, seq, time_s, readings, pose, flags
_NEIGHBOUR = struct.Struct("<BId3f8H")  # lseq, seq, time_s, pose, readings
_WHEEL = struct.Struct("<BIhhb")  # lseq, seq, linear 0.1 mm/s, angular mrad/s, action
_HEART = struct.Struct("<BIBI")  # lseq, seq, status, instance (12 bytes with the CRC: two classic frames)
_CRC = struct.Struct("<H")
CRC_BYTES = _CRC.size
#: Bytes an authenticated record carries between its payload and its CRC: the truncated
#: freshness value, then the truncated MAC (docs/protocol_can.md, "Authenticated CAN").
AUTH_TRAILER_BYTES = CAN_AUTH_FRESHNESS_BYTES + CAN_AUTH_MAC_BYTES
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")

_BODY_STRUCT = {
    MsgType.WHEEL_COMMAND: _WHEEL,
    MsgType.SENSOR_FRAME: _SENSOR,
    MsgType.NEIGHBOUR_STATE: _NEIGHBOUR,
    MsgType.HEARTBEAT_FIRMWARE: _HEART,
    MsgType.HEARTBEAT_RUNTIME: _HEART,
    MsgType.HEARTBEAT_BRIDGE: _HEART,
}
_BODY_LENGTH = {t: s.size + _CRC.size for t, s in _BODY_STRUCT.items()}
_VALID_TYPES = frozenset(int(t) for t in MsgType)


def body_length(msg_type: MsgType) -> int:
    """Bytes of one record body on the wire, link sequence and CRC included."""
    return _BODY_LENGTH[msg_type]


def wire_body_length(msg_type: MsgType, authenticated: bool = False) -> int:
    """Bytes of one record body as sent: :func:`body_length`, plus the freshness value and MAC if authenticated."""
    return _BODY_LENGTH[msg_type] + (AUTH_TRAILER_BYTES if authenticated else 0)


def fd_frame_length(n_bytes: int) -> int:
    """The smallest CAN FD data length that holds ``n_bytes``."""
    for length in FD_LENGTHS:
        if length >= n_bytes:
            return length
    raise ValueError(f"a CAN FD frame holds at most {FD_PAYLOAD_BYTES} bytes; got {n_bytes}")


def frame_count(msg_type: MsgType, fd: bool, authenticated: bool = False) -> int:
    """Frames one record of ``msg_type`` takes: 1 on CAN FD, ceil(length / 8) on classic CAN."""
    if fd:
        return 1
    return -(-wire_body_length(msg_type, authenticated) // CLASSIC_PAYLOAD_BYTES)


# ---- identifiers ------------------------------------------------------------------------------
@dataclass(frozen=True)
class CanHeader:
    """The fields of a 29-bit identifier (``authenticated``: bit 8, the record carries a MAC)."""

    msg_type: MsgType
    source: int
    dest: int
    index: int = 0
    authenticated: bool = False

    def to_id(self, index: int | None = None) -> int:
        k = self.index if index is None else index
        return (
            (int(self.msg_type) << _TYPE_SHIFT)
            | (self.source << _SOURCE_SHIFT)
            | (self.dest << _DEST_SHIFT)
            | (_AUTH_BIT if self.authenticated else 0)
            | (k & _INDEX_MASK)
        )

    @classmethod
    def from_id(cls, can_id: int) -> "CanHeader":
        """Parse an identifier; :class:`MalformedFrame` if it does not follow the layout."""
        if not 0 <= can_id <= _EXTENDED_ID_MASK:
            raise MalformedFrame(f"CAN id 0x{can_id:X} is not a 29-bit extended id")
        if can_id & _RESERVED_MASK:
            raise MalformedFrame(f"CAN id 0x{can_id:08X} has reserved bits 7..3 set")
        kind = can_id >> _TYPE_SHIFT
        if kind not in _VALID_TYPES:
            valid = ", ".join(f"{t.value} ({t.name})" for t in MsgType)
            raise MalformedFrame(f"CAN id 0x{can_id:08X}: message type {kind} unknown; valid: {valid}")
        source = (can_id & _SOURCE_MASK) >> _SOURCE_SHIFT
        dest = (can_id & _DEST_MASK) >> _DEST_SHIFT
        if not 1 <= source <= MAX_ROBOT_ID:
            raise MalformedFrame(f"CAN id 0x{can_id:08X}: source {source} is not a robot id 1..{MAX_ROBOT_ID}")
        if dest > MAX_ROBOT_ID:
            raise MalformedFrame(
                f"CAN id 0x{can_id:08X}: destination {dest} is neither broadcast (0) nor 1..{MAX_ROBOT_ID}"
            )
        return cls(MsgType(kind), source, dest, can_id & _INDEX_MASK, bool(can_id & _AUTH_BIT))

    @property
    def key(self) -> tuple[int, int, int]:
        """(type, source, destination): the bytes the CRC and the MAC cover ahead of the body."""
        return (int(self.msg_type), self.source, self.dest)

    @property
    def transfer_key(self) -> tuple[int, int, int, bool]:
        """What the frames of one transfer share: the key and the authenticated bit."""
        return (int(self.msg_type), self.source, self.dest, self.authenticated)


@dataclass(frozen=True)
class CanFrame:
    """One frame as the codec sees it (the link turns it into a ``can.Message``)."""

    can_id: int
    data: bytes
    is_fd: bool = False


def header_for(record: Record, source: int | None = None) -> CanHeader:
    """Identifier fields for ``record``.

    Records about their sender (SensorFrame, NeighbourState, Heartbeat) use the
    record's ``robot_id`` as source.  A WheelCommand goes to ``record.robot_id`` and
    comes from ``source`` (the sending runtime's id; defaults to the record's robot).
    SensorFrame and the firmware Heartbeat are addressed to the robot's own runtime;
    NeighbourState and runtime/bridge Heartbeats are broadcast.
    """
    if isinstance(record, WheelCommand):
        return CanHeader(MsgType.WHEEL_COMMAND, record.robot_id if source is None else source, record.robot_id)
    if isinstance(record, SensorFrame):
        return CanHeader(MsgType.SENSOR_FRAME, record.robot_id, record.robot_id)
    if isinstance(record, NeighbourState):
        return CanHeader(MsgType.NEIGHBOUR_STATE, record.robot_id, BROADCAST_ID)
    if isinstance(record, Heartbeat):
        kind = _HEARTBEAT_TYPE[record.role]
        dest = record.robot_id if kind is MsgType.HEARTBEAT_FIRMWARE else BROADCAST_ID
        return CanHeader(kind, record.robot_id, dest)
    raise TypeError(f"not a link record: {type(record).__name__}")


# ---- field quantisation -----------------------------------------------------------------------
def _reading_count(d: float, quantum_m: float) -> int:
    if d == float("inf"):
        return _NOTHING_SEEN
    # Python's round() is half-to-even, the same as np.round in readings_from_distances
    q = round(d / quantum_m)
    return _NOTHING_SEEN if q >= _NOTHING_SEEN else q


def _reading_value(q: int, quantum_m: float) -> float:
    # q * quantum (not q / (1/quantum)) is the value the contract itself computes
    return float("inf") if q == _NOTHING_SEEN else q * quantum_m


def _float32(x: float, limit: float) -> float:
    f = _F32.unpack(_F32.pack(x))[0]
    if abs(f) > limit:
        # nearest float32 overshot the record's limit: take the next one toward zero
        bits = _U32.unpack(_F32.pack(f))[0] - 1
        f = _F32.unpack(_U32.pack(bits))[0]
    return f


def _pose32(pose: tuple[float, float, float]) -> tuple[float, float, float]:
    return (_float32(pose[0], MAX_POSITION_M), _float32(pose[1], MAX_POSITION_M), _float32(pose[2], MAX_YAW_RAD))


def _crc(header: CanHeader, payload: bytes) -> int:
    return binascii.crc_hqx(payload, binascii.crc_hqx(bytes(header.key), _CRC_INIT))


def append_crc(header: CanHeader, data: bytes) -> bytes:
    """``data`` followed by its CRC (over the header's type, source, destination, then ``data``)."""
    return data + _CRC.pack(_crc(header, data))


def check_crc(header: CanHeader, body: bytes) -> bytes:
    """``body`` without its trailing CRC; :class:`MalformedFrame` if the CRC does not match."""
    data, (crc,) = body[:-CRC_BYTES], _CRC.unpack_from(body, len(body) - CRC_BYTES)
    if _crc(header, data) != crc:
        raise MalformedFrame(f"{header.msg_type.name} from robot {header.source}: CRC mismatch")
    return data


# ---- bodies -----------------------------------------------------------------------------------
def encode_body(record: Record, link_seq: int, header: CanHeader, contract: Contract = CONTRACT_V1) -> bytes:
    """The record body (link sequence, fields, CRC) for ``header``."""
    lseq = link_seq % LINK_SEQ_MODULUS
    quantum = contract.reading_quantum_m
    if isinstance(record, SensorFrame):
        flags = int(bool(record.pose_valid)) | (int(record.status) << 1)
        payload = _SENSOR.pack(
            lseq,
            record.seq,
            record.time_s,
            *(_reading_count(d, quantum) for d in record.readings_m),
            *_pose32(record.pose),
            flags,
        )
    elif isinstance(record, NeighbourState):
        payload = _NEIGHBOUR.pack(
            lseq,
            record.seq,
            record.time_s,
            *_pose32(record.pose),
            *(_reading_count(d, quantum) for d in record.readings_m),
        )
    elif isinstance(record, WheelCommand):
        payload = _WHEEL.pack(
            lseq,
            record.seq,
            round(record.linear_mps * _LINEAR_PER_MPS),
            round(record.angular_radps * _ANGULAR_PER_RADPS),
            record.action,
        )
    elif isinstance(record, Heartbeat):
        payload = _HEART.pack(lseq, record.seq, int(record.status), record.instance)
    else:
        raise TypeError(f"not a link record: {type(record).__name__}")
    return append_crc(header, payload)


def decode_body(header: CanHeader, body: bytes, contract: Contract = CONTRACT_V1) -> tuple[Record, int]:
    """``(record, link_seq)`` from a complete (unauthenticated) body; :class:`MalformedFrame` on any defect."""
    expected = _BODY_LENGTH[header.msg_type]
    if len(body) != expected:
        raise MalformedFrame(f"{header.msg_type.name}: body of {len(body)} bytes; expected {expected}")
    return decode_payload(header, check_crc(header, body), contract)


def decode_payload(header: CanHeader, payload: bytes, contract: Contract = CONTRACT_V1) -> tuple[Record, int]:
    """``(record, link_seq)`` from a body's payload (no CRC, no MAC: both already checked)."""
    expected = _BODY_LENGTH[header.msg_type] - CRC_BYTES
    if len(payload) != expected:
        raise MalformedFrame(f"{header.msg_type.name}: payload of {len(payload)} bytes; expected {expected}")
    quantum = contract.reading_quantum_m
    kind = header.msg_type
    try:
        if kind is MsgType.SENSOR_FRAME:
            f = _SENSOR.unpack(payload)
            flags = f[14]
            if flags & 0xF0:
                raise MalformedFrame(f"SENSOR_FRAME: reserved flag bits set (0x{flags:02X})")
            record: Record = SensorFrame(
                robot_id=header.source,
                seq=f[1],
                time_s=f[2],
                readings_m=tuple(_reading_value(q, quantum) for q in f[3:11]),
                pose=f[11:14],
                pose_valid=bool(flags & 1),
                status=(flags >> 1) & 0x7,
            )
        elif kind is MsgType.NEIGHBOUR_STATE:
            f = _NEIGHBOUR.unpack(payload)
            record = NeighbourState(
                robot_id=header.source,
                seq=f[1],
                time_s=f[2],
                pose=f[3:6],
                readings_m=tuple(_reading_value(q, quantum) for q in f[6:14]),
            )
        elif kind is MsgType.WHEEL_COMMAND:
            f = _WHEEL.unpack(payload)
            if header.dest == BROADCAST_ID:
                raise MalformedFrame("WHEEL_COMMAND addressed to broadcast; it must name one robot")
            record = WheelCommand(
                robot_id=header.dest,
                seq=f[1],
                linear_mps=f[2] / _LINEAR_PER_MPS,
                angular_radps=f[3] / _ANGULAR_PER_RADPS,
                action=f[4],
            )
        else:
            f = _HEART.unpack(payload)
            record = Heartbeat(robot_id=header.source, seq=f[1], role=_HEARTBEAT_ROLE[kind], status=f[2],
                               instance=f[3])
    except MessageError as exc:
        raise MalformedFrame(f"{kind.name} from robot {header.source}: {exc}") from None
    return record, f[0]


# ---- frames -----------------------------------------------------------------------------------
def split_body(header: CanHeader, body: bytes, fd: bool) -> list[CanFrame]:
    """Frames carrying ``body``: one padded FD frame, or 8-byte classic frames indexed 0, 1, ..."""
    if fd:
        padded = body + bytes(fd_frame_length(len(body)) - len(body))
        return [CanFrame(header.to_id(0), padded, True)]
    step = CLASSIC_PAYLOAD_BYTES
    return [CanFrame(header.to_id(k), body[k * step : (k + 1) * step]) for k in range(-(-len(body) // step))]


def encode(
    record: Record,
    link_seq: int,
    *,
    fd: bool = False,
    source: int | None = None,
    contract: Contract = CONTRACT_V1,
) -> list[CanFrame]:
    """All frames for one record (see :func:`header_for` for ``source``)."""
    header = header_for(record, source)
    return split_body(header, encode_body(record, link_seq, header, contract), fd)


def quantise(record: Record, contract: Contract = CONTRACT_V1) -> Record:
    """``record`` as it arrives after a trip over CAN (classic and FD carry the same values)."""
    header = header_for(record)
    return decode_body(header, encode_body(record, 0, header, contract), contract)[0]


# ---- acceptance by role -----------------------------------------------------------------------
class Verdict(enum.Enum):
    ACCEPT = "accept"
    IGNORE = "ignore"  # not for this endpoint (or its own echo): dropped without counting
    REJECT = "reject"  # addressed to this endpoint but refused by policy: counted as rejected


#: role -> rules (message type, source rule, destination rule).  Source rules: "me",
#: "others", "any", "me-or-reject" (addressed to me; any other sender is refused).
#: Destination rules: "me", "broadcast", "any".  The order of the roles is the order
#: error messages list them in.
_RULES: dict[Role, tuple[tuple[MsgType, str, str], ...]] = {
    Role.RUNTIME: (
        (MsgType.SENSOR_FRAME, "me", "me"),
        (MsgType.HEARTBEAT_FIRMWARE, "me", "any"),
        (MsgType.NEIGHBOUR_STATE, "others", "broadcast"),
        (MsgType.HEARTBEAT_RUNTIME, "others", "any"),
        (MsgType.HEARTBEAT_BRIDGE, "any", "any"),
    ),
    Role.FIRMWARE: (
        (MsgType.WHEEL_COMMAND, "me-or-reject", "me"),
        (MsgType.HEARTBEAT_RUNTIME, "me", "any"),
    ),
    Role.NEIGHBOUR: (
        (MsgType.NEIGHBOUR_STATE, "others", "broadcast"),
        (MsgType.HEARTBEAT_RUNTIME, "others", "any"),
    ),
    Role.BRIDGE: (
        (MsgType.WHEEL_COMMAND, "any", "any"),
        (MsgType.NEIGHBOUR_STATE, "any", "any"),
        (MsgType.HEARTBEAT_RUNTIME, "any", "any"),
    ),
    Role.MONITOR: tuple((t, "any", "any") for t in MsgType),
}
#: The roles a CAN endpoint can take (every :class:`~runtime.messages.Role`); each decides
#: which records the endpoint accepts.
CAN_LINK_ROLES: tuple[Role, ...] = tuple(_RULES)
#: The same roles as users spell them (``role="runtime"``), for error messages.
CAN_ROLES: tuple[str, ...] = tuple(role.label for role in CAN_LINK_ROLES)


def _rule_verdict(rule: tuple[MsgType, str, str], header: CanHeader, me: int | None) -> Verdict | None:
    kind, src_rule, dest_rule = rule
    if header.msg_type is not kind:
        return None
    if dest_rule == "me" and header.dest != me:
        return None
    if dest_rule == "broadcast" and header.dest != BROADCAST_ID:
        return None
    if src_rule == "me" and header.source != me:
        return None
    if src_rule == "others" and header.source == me:
        return None
    if src_rule == "me-or-reject" and header.source != me:
        return Verdict.REJECT
    return Verdict.ACCEPT


def screen(role: Role | str, robot_id: int | None, header: CanHeader) -> Verdict:
    """What an endpoint of ``role`` (a Role or its label) with ``robot_id`` does with a frame of ``header``."""
    for rule in _RULES[Role.parse(role)]:
        verdict = _rule_verdict(rule, header, robot_id)
        if verdict is not None:
            return verdict
    return Verdict.IGNORE


def acceptance_filters(role: Role | str, robot_id: int | None,
                       authenticated: bool = False) -> list[dict[str, int | bool]]:
    """python-can ``can_filters`` that pass every frame :func:`screen` may accept or reject.

    Masks cover the type, the reserved bits and the fields a rule pins (source "me",
    destination "me"/broadcast); "others" cannot be a mask, so :func:`screen` has the
    last word.  On SocketCAN the kernel applies them, elsewhere python-can does.  An
    unauthenticated endpoint's masks also pin the authenticated bit to 0; an authenticated
    endpoint's pass both values, so an unauthenticated frame reaches it and is counted
    as rejected.
    """
    filters: list[dict[str, int | bool]] = []
    for kind, src_rule, dest_rule in _RULES[Role.parse(role)]:
        can_id = int(kind) << _TYPE_SHIFT
        mask = _TYPE_MASK | _RESERVED_MASK | (0 if authenticated else _AUTH_BIT)
        if src_rule == "me" and robot_id is not None:
            can_id |= robot_id << _SOURCE_SHIFT
            mask |= _SOURCE_MASK
        if dest_rule == "me" and robot_id is not None:
            can_id |= robot_id << _DEST_SHIFT
            mask |= _DEST_MASK
        elif dest_rule == "broadcast":
            mask |= _DEST_MASK
        filters.append({"can_id": can_id, "can_mask": mask, "extended": True})
    return filters

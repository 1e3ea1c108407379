"""MAVLink 2 encoding of the link records for one end of a link, without sockets (so it can be fuzzed).

:class:`MavlinkCodec` turns a record into the bytes of one datagram (one or more MAVLink 2
frames) and received bytes back into records.  It decides, for its :class:`Role` and
robot, what it sends and what it delivers; the mechanics are four pieces beside it:

* :mod:`~runtime.links.mavlink_encoder` -- records -> numbered, signed frames (component per
  record, NeighbourState templates packed once per process);
* :mod:`~runtime.links.mavlink_framer` -- bytes -> whole frames, resynchronising on junk;
  the CRC (with the message's CRC_EXTRA) is checked there, once, and the payload is then
  unpacked without checking it again;
* :mod:`~runtime.links.mavlink_assembly` -- the messages of one SensorFrame, collected;
* :mod:`~runtime.links.mavlink_mapping` -- records <-> messages, units and signs.

Signing is :mod:`~runtime.links.mavlink_signing`.  ``docs/protocol_mavlink.md`` is the
specification.  MAVLink 2 is pinned by construction: the generated dialect module
(:mod:`runtime.links.dialect.swarm`, wire protocol 2.0) is used directly, never through
``mavutil`` or the ``MAVLINK20``/``MAVLINK_DIALECT`` environment variables.

A received frame goes through, in this order: framing and CRC (failures are
:class:`MalformedFrame`); refusal of MAVLink 1 and, with a key, signature and replay
checks on the raw bytes (failures are :class:`RejectedFrame`); echo and header-sequence
bookkeeping; then the message's fields are parsed and mapped, and the record is delivered
only if this end's role takes it and it is addressed here.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.links.base import MalformedFrame, RejectedFrame
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_assembly import PART_MESSAGE_IDS, SensorFrameAssembler
from runtime.links.mavlink_encoder import FrameTemplates, MavlinkEncoder, process_frame_templates
from runtime.links.mavlink_framer import MAGIC_V2, MavlinkFramer, ParseLimitExceeded, message_id, parse_message
from runtime.links.mavlink_mapping import (
    COMPONENT_FIRMWARE,
    COMPONENT_NEIGHBOUR,
    COMPONENT_RUNTIME,
    ROLE_COMPONENT,
    MavlinkMapper,
)
from runtime.links.mavlink_signing import FrameSigner, FrameVerifier, ReplayGuard, SigningConfig
from runtime.messages import (
    BROADCAST_ID,
    MAX_ROBOT_ID,
    Heartbeat,
    MessageError,
    NeighbourState,
    Record,
    Role,
    SensorFrame,
    WheelCommand,
)

__all__ = [
    "MAVLINK_ROLES", "SequenceGap", "CodecCounters", "MavlinkCodec", "Decoded", "FrameTemplates",
    "process_frame_templates",
]

log = logging.getLogger(__name__)

#: What a link of each role delivers (other records are ignored, not errors); the keys are
#: the roles a MAVLink link can take, in the order error messages list them.
_ROLE_ACCEPTS: dict[Role, tuple[type, ...]] = {
    Role.RUNTIME: (SensorFrame, Heartbeat, NeighbourState),
    Role.FIRMWARE: (WheelCommand, Heartbeat),
    Role.BRIDGE: (SensorFrame, WheelCommand, NeighbourState, Heartbeat),
    Role.NEIGHBOUR: (NeighbourState, Heartbeat),
}
#: The roles a MAVLink link can take (no ``monitor``: a listener on MAVLink is a bridge).
MAVLINK_ROLES: tuple[Role, ...] = tuple(_ROLE_ACCEPTS)
#: The messages that are a record each.  With a SensorFrame's parts and end marker
#: (:mod:`~runtime.links.mavlink_assembly`) they are all that is parsed: any other message
#: is ignored without unpacking its fields.
_SINGLE_MESSAGE_RECORD_IDS = frozenset(
    {
        dialect.MAVLINK_MSG_ID_HEARTBEAT,
        dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        dialect.MAVLINK_MSG_ID_SWARM_NEIGHBOUR_STATE,
    }
)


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
    (should stay 0; the fuzz tests check it); ``oversize``: datagrams over the size limit,
    dropped unread; ``over_budget``: datagrams whose rest was dropped at the frame or
    false-start budget (both limits in :mod:`runtime.protocol`; each also counts as malformed).
    """

    ignored: int = 0
    echoes: int = 0
    incomplete: int = 0
    internal_errors: int = 0
    oversize: int = 0
    over_budget: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


Decoded = Record | MalformedFrame | RejectedFrame | SequenceGap



def _parse_role(value: Role | str) -> Role:
    try:
        role = Role.parse(value)
    except ValueError:
        role = None
    if role not in MAVLINK_ROLES:
        valid = ", ".join(r.label for r in MAVLINK_ROLES)
        raise ConfigError(f"MAVLink link role must be one of: {valid}; got {value!r}")
    return role


class MavlinkCodec:
    """Records <-> MAVLink 2 bytes for one end of a link.

    ``role`` (a :class:`Role` or its label, one of :data:`MAVLINK_ROLES`) and ``robot_id``
    decide the component id, which records are delivered and which destination a
    WheelCommand must have; ``robot_id`` may be ``None`` only for the bridge (it speaks for
    many robots).  The system id of every frame is the robot id of the record it carries.
    ``framing="datagram"`` treats every :meth:`feed` as whole frames (UDP); ``"stream"``
    keeps partial frames between calls (serial).  ``clock`` (UNIX seconds) drives signing
    timestamps; ``monotonic`` the time_boot_ms of frames whose record has no time.
    ``replay_guard``: the signing replay state shared with the other ends of this process
    (default: one of its own); the codec holds a signing link id in it until :meth:`release`.

    A bridge may be given a ``robot_id``: it then answers only that robot's runtime (see
    :meth:`answers_to`), as the bridge's link for one robot's firmware does.  What a bridge
    says *for* the firmware it plays -- SensorFrames and firmware Heartbeats -- goes out
    with the firmware's component id (1), so a ground station sees the vehicle it would see
    on a real robot; what it says as itself (relayed states, round markers, answers to
    duplicates) goes out as the bridge (240).  ``velocity_frame``: the coordinate_frame of
    the WheelCommands this end sends (:mod:`~runtime.links.mavlink_velocity`; default
    ``body_ned``); every accepted frame is decoded.
    ``frame_templates``: where NeighbourState frames packed once are kept (default: the
    process's, :func:`process_frame_templates`).
    """

    def __init__(
        self,
        role: Role | str = Role.RUNTIME,
        robot_id: int | None = None,
        *,
        signing: SigningConfig | None = None,
        contract: Contract = CONTRACT_V1,
        framing: str = "datagram",
        clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
        replay_guard: ReplayGuard | None = None,
        frame_templates: FrameTemplates | None = None,
        velocity_frame: str | int | None = None,
    ) -> None:
        self.role = _parse_role(role)
        if robot_id is None and self.role.needs_robot_id:
            raise ConfigError(f"a MAVLink link with role {self.role.label!r} needs robot_id (1..{MAX_ROBOT_ID})")
        if robot_id is not None and (
            not isinstance(robot_id, int) or isinstance(robot_id, bool) or not 1 <= robot_id <= MAX_ROBOT_ID
        ):
            raise ConfigError(f"robot_id must be an integer in 1..{MAX_ROBOT_ID}; got {robot_id!r}")
        if framing not in ("datagram", "stream"):
            raise ConfigError(f"framing must be 'datagram' or 'stream'; got {framing!r}")
        if contract.n_sensors > 8:
            raise ConfigError("the MAVLink mapping carries at most 8 distance sensors (SWARM_FRAME_PART bits 0..7)")
        self.robot_id = robot_id
        self.component_id = ROLE_COMPONENT[self.role]
        self.contract = contract
        self.signing = signing
        self.counters = CodecCounters()
        self.framer = MavlinkFramer(stream=framing == "stream")
        self.mapper = MavlinkMapper(contract, monotonic, velocity_frame)
        self._assembler = SensorFrameAssembler(contract.n_sensors)
        self._signer: FrameSigner | None = None
        self._verifier: FrameVerifier | None = None
        self._guard: ReplayGuard | None = None
        #: the signing link id this end holds in its replay guard (None without signing)
        self.signing_link_id: int | None = None
        if signing is not None:
            self._guard = replay_guard if replay_guard is not None else ReplayGuard()
            self.signing_link_id = self._guard.claim_link_id(signing.link_id)
            self._signer = FrameSigner(signing, clock, self._guard, self.signing_link_id)
            self._verifier = FrameVerifier(signing, clock, self._guard, self.signing_link_id)
        templates = frame_templates if frame_templates is not None else process_frame_templates()
        self.encoder = MavlinkEncoder(self.role, robot_id, self.component_id, self.mapper, contract, self._signer,
                                      templates)
        self._rx_seq: dict[tuple[int, int], int] = {}
        #: (system id, component id) of the first frame of the last :meth:`feed` that passed
        #: CRC and signature and comes from the peer this end answers (:meth:`answers_to`);
        #: None if none did.  A ``udpin`` link learns and pins its reply address from it.
        self.last_feed_peer: tuple[int, int] | None = None

    # ---- encoding --------------------------------------------------------------------------
    def encode(self, record: Record) -> bytes:
        """The datagram for one record: its frames back to back, each with the next header seq.

        Raises :class:`MessageError` for a record this link cannot carry (another robot's
        record on a per-robot link; a time outside the 32-bit millisecond range).
        """
        return b"".join(self.encode_frames(record))

    def encode_frames(self, record: Record) -> list[bytes]:
        """The frames of one record, in sending order (what :meth:`encode` joins); raises as it does."""
        return self.encoder.encode_frames(record)

    def quantise(self, record: Record) -> Record:
        """``record`` exactly as a receiver decodes it: see :meth:`MavlinkMapper.quantise`."""
        return self.mapper.quantise(record)

    def encode_message(self, msg: Any, system_id: int | None = None, component_id: int | None = None) -> bytes:
        """One frame for any dialect message with this end's ids, seq and signing (:meth:`MavlinkEncoder.encode_message`)."""
        return self.encoder.encode_message(msg, system_id, component_id)

    def _frame(self, msg: Any, sysid: int, component: int | None = None) -> bytes:
        return self.encoder.frame(msg, sysid, component)

    # ---- peers -----------------------------------------------------------------------------
    def answers_to(self, system_id: int, component_id: int) -> bool:
        """Whether frames from (system, component) come from the peer this end talks to.

        A runtime talks to its robot's firmware (component 1), a firmware to its robot's
        runtime (191), a bridge to runtimes (191; only its robot's when it has a robot id),
        a neighbour channel to other robots' neighbour channels (192).  Only such a frame,
        verified, may teach a ``udpin`` link its reply address: a NeighbourState relayed
        or replayed from elsewhere, or another robot's traffic, never does.
        """
        role = self.role
        if role is Role.RUNTIME:
            return system_id == self.robot_id and component_id == COMPONENT_FIRMWARE
        if role is Role.FIRMWARE:
            return system_id == self.robot_id and component_id == COMPONENT_RUNTIME
        if role is Role.BRIDGE:
            return component_id == COMPONENT_RUNTIME and self.robot_id in (None, system_id)
        return component_id == COMPONENT_NEIGHBOUR and system_id != self.robot_id

    def release(self) -> None:
        """Give this end's signing link id back to its replay guard (the link closed).  Idempotent."""
        if self._guard is not None and self.signing_link_id is not None:
            self._guard.release_link_id(self.signing_link_id)
            self._guard = None

    # ---- decoding --------------------------------------------------------------------------
    def feed(self, data: bytes | bytearray | memoryview) -> list[Decoded]:
        """Everything ``data`` decodes to, in order: records, errors (as values), sequence gaps.

        Never raises: bad input comes back as :class:`MalformedFrame` or
        :class:`RejectedFrame` instances.  In datagram framing, bytes left over after the
        last complete frame are one MalformedFrame; in stream framing they wait for more.
        """
        self.last_feed_peer = None
        return self._decode_all(self.framer.feed(data))

    def feed_frames(self, framed: list[bytes | MalformedFrame]) -> list[Decoded]:
        """Decode what a stream port framed itself (one framer per TCP connection), as :meth:`feed` does."""
        self.last_feed_peer = None
        return self._decode_all(framed)

    def decode(self, frame: bytes | bytearray) -> Record | None:
        """The record that one datagram's bytes complete, or ``None`` (nothing for this role yet).

        Raises the first MalformedFrame or RejectedFrame met; independent of the framing
        (the stream buffer is untouched).  For tests and benchmarks.
        """
        self.last_feed_peer = None
        record = None
        for item in self._decode_all(self.framer.split(frame)):
            if isinstance(item, (MalformedFrame, RejectedFrame)):
                raise item
            if not isinstance(item, SequenceGap):
                record = item
        return record

    def _decode_all(self, framed: list[bytes | MalformedFrame]) -> list[Decoded]:
        out: list[Decoded] = []
        for item in framed:
            if isinstance(item, MalformedFrame):
                if isinstance(item, ParseLimitExceeded):
                    if item.limit == "datagram_bytes":
                        self.counters.oversize += 1
                    else:
                        self.counters.over_budget += 1
                out.append(item)
            else:
                self._decode_frame_into(item, out)
        return out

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
        finally:
            self.counters.incomplete += self._assembler.take_incomplete()
        if record is not None:
            out.append(record)

    def _decode_checked_frame(self, frame: bytes, out: list[Decoded]) -> Record | None:
        """A CRC-valid frame -> record; signature, sequence, role and destination applied."""
        if frame[0] != MAGIC_V2:
            raise RejectedFrame("MAVLink 1 frame; this link speaks MAVLink 2 only")
        sysid, compid, seq = frame[5], frame[6], frame[4]
        if self._verifier is not None:
            self._verifier.verify(frame, sysid, compid)
        if self.last_feed_peer is None and self.answers_to(sysid, compid):
            self.last_feed_peer = (sysid, compid)
        if self._is_echo(sysid, compid):
            self.counters.echoes += 1
            return None
        self._track_sequence(sysid, compid, seq, out)
        if not 1 <= sysid <= MAX_ROBOT_ID:
            self.counters.ignored += 1  # ground stations (255) and the like: not a robot
            return None
        msgid = message_id(frame)
        if msgid in PART_MESSAGE_IDS:
            self._assembler.add_part((sysid, compid), msgid, parse_message(frame))
            return None
        if msgid == dialect.MAVLINK_MSG_ID_SWARM_SENSOR_FRAME:
            collected = self._assembler.complete((sysid, compid), parse_message(frame))
            if collected is None:
                return None  # counted as incomplete
            record: Record | None = self.mapper.sensor_frame(sysid, collected)
        else:
            record = self._to_record(msgid, frame, sysid) if msgid in _SINGLE_MESSAGE_RECORD_IDS else None
            if record is None:
                self.counters.ignored += 1  # another message, or a HEARTBEAT of another kind of vehicle
                return None
        if not isinstance(record, _ROLE_ACCEPTS[self.role]) or not self._addressed_to_me(record):
            self.counters.ignored += 1
            return None
        return record

    def _to_record(self, msgid: int, frame: bytes, sysid: int) -> Record | None:
        """The record of a one-message record; None for a HEARTBEAT that is no role of ours."""
        msg = parse_message(frame)
        if msgid == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            return self.mapper.heartbeat(msg, sysid, frame)
        if msgid == dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if self.role is Role.FIRMWARE:
                self._check_command_destination(msg)
            # a command to every robot is the firmware's own; a bridge files it under its sender
            return self.mapper.wheel_command(msg, sysid, self.robot_id if self.role is Role.FIRMWARE else None)
        return self.mapper.neighbour_state(msg, sysid)

    def _check_command_destination(self, msg: Any) -> None:
        """A firmware obeys commands for its robot (or every robot) and its component (or any): else refused."""
        if msg.target_system not in (BROADCAST_ID, self.robot_id):
            raise RejectedFrame(f"WheelCommand for robot {msg.target_system}; this is robot {self.robot_id}")
        if msg.target_component not in (0, self.component_id):
            raise RejectedFrame(f"WheelCommand for component {msg.target_component}; firmware is {self.component_id}")

    def _is_echo(self, sysid: int, compid: int) -> bool:
        if compid != self.component_id:
            return False
        return self.role is Role.BRIDGE or sysid == self.robot_id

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

    def _addressed_to_me(self, record: Record) -> bool:
        if self.role is Role.BRIDGE:
            return True
        if isinstance(record, SensorFrame):
            return record.robot_id == self.robot_id  # a runtime serves one robot's firmware
        if isinstance(record, NeighbourState):
            return record.robot_id != self.robot_id  # its own state, heard on another component
        return True

"""Encoding for one end of a MAVLink link: records (and any dialect message) -> signed, numbered frames.

:class:`MavlinkEncoder` is the sending half of :class:`~runtime.links.mavlink_codec.MavlinkCodec`:
it maps a record to its messages (:class:`~runtime.links.mavlink_mapping.MavlinkMapper`), packs
each as a frame from the record's system id and the right component, numbers the frames of
each (system, component) stream with MAVLink's 8-bit header seq and signs them.  A bridge link
speaks *for* the firmware it plays as the firmware's component (SensorFrames, firmware
Heartbeats: 1) and as itself otherwise (relayed states, round markers: 240).

A NeighbourState's frame is packed once per process (:class:`FrameTemplates`) and only its
header seq, CRC and signature are redone by each link that sends it: a bridge relays every
state to up to n - 1 runtimes, each link with its own sequence and signing.
"""

from __future__ import annotations

import struct
import threading
from typing import Any

from runtime.contract import Contract
from runtime.errors import ConfigError
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_framer import CRC_LEN, frame_crc
from runtime.links.mavlink_mapping import COMPONENT_FIRMWARE, MavlinkMapper
from runtime.links.mavlink_signing import FrameSigner
from runtime.messages import Heartbeat, MessageError, NeighbourState, Record, Role, SensorFrame

__all__ = ["FrameTemplates", "MavlinkEncoder", "process_frame_templates"]

_NEIGHBOUR_CRC_EXTRA = dialect.MAVLink_swarm_neighbour_state_message.crc_extra
_SEQ_BYTE = 4  # offset of the header seq in a MAVLink 2 frame
_POSE_BYTES = struct.Struct("<3d")


class FrameTemplates:
    """NeighbourState frames packed once, for every link of the process that sends the same state.

    A bridge relays each robot's NeighbourState to up to n - 1 runtimes, each on its own link:
    n(n - 1) sends a tick.  The frame is the same on every link but for the header seq, the
    CRC and (signed) the signature, so the state is mapped and packed once (header seq 0,
    unsigned) and each link patches in its own seq and redoes the CRC, or signs: the bytes
    on the wire are exactly those of packing it from scratch.  Keyed by a scope (the contract
    and the sending component, :meth:`scope`) and the record itself (records are frozen and
    compare by value; the pose's own bytes too, since -0.0 == 0.0 but packs to other bytes);
    at most ``capacity`` templates, the oldest out first.  Thread-safe.
    """

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 1:
            raise ConfigError(f"capacity must be at least 1; got {capacity!r}")
        self.capacity = capacity
        self.hits = 0
        self.misses = 0
        self._frames: dict[tuple[int, NeighbourState, bytes], bytes] = {}
        self._scopes: dict[tuple[Contract, int], int] = {}
        self._lock = threading.Lock()

    def scope(self, contract: Contract, component_id: int) -> int:
        """A small key for what, besides the record, decides a frame's bytes (the contract's units, the sender)."""
        with self._lock:
            return self._scopes.setdefault((contract, component_id), len(self._scopes))

    @staticmethod
    def _key(scope: int, state: NeighbourState) -> tuple[int, NeighbourState, bytes]:
        return scope, state, _POSE_BYTES.pack(*state.pose)

    def get(self, scope: int, state: NeighbourState) -> bytes | None:
        key = self._key(scope, state)
        with self._lock:
            frame = self._frames.get(key)
            if frame is None:
                self.misses += 1
            else:
                self.hits += 1
            return frame

    def put(self, scope: int, state: NeighbourState, frame: bytes) -> None:
        key = self._key(scope, state)
        with self._lock:
            if len(self._frames) >= self.capacity:
                self._frames.pop(next(iter(self._frames)))
            self._frames[key] = frame

    def __len__(self) -> int:
        return len(self._frames)


_PROCESS_FRAME_TEMPLATES = FrameTemplates()


def process_frame_templates() -> FrameTemplates:
    """The :class:`FrameTemplates` every codec of this process shares unless given its own."""
    return _PROCESS_FRAME_TEMPLATES


class MavlinkEncoder:
    """Records -> frames for one end (``role``, ``robot_id``, its ``component_id``); see the module docstring.

    ``signer``: signs every frame (None: unsigned); ``templates``: where NeighbourState frames
    packed once are kept.  Raises :class:`MessageError` for a record this end cannot carry.
    """

    def __init__(self, role: Role, robot_id: int | None, component_id: int, mapper: MavlinkMapper,
                 contract: Contract, signer: FrameSigner | None, templates: FrameTemplates) -> None:
        self.role = role
        self.robot_id = robot_id
        self.component_id = component_id
        self.mapper = mapper
        self._signer = signer
        # packs every frame (its srcSystem, srcComponent and seq are set per frame)
        self._packer = dialect.MAVLink(None, srcSystem=robot_id or 0, srcComponent=component_id)
        self._tx_seq: dict[tuple[int, int], int] = {}  # (system id, component id) -> next header seq
        self._templates = templates
        self._template_scope = templates.scope(contract, component_id)

    def encode_frames(self, record: Record) -> list[bytes]:
        """The frames of one record, in sending order (what :meth:`encode` joins); raises as it does."""
        sysid = record.robot_id
        if self.robot_id is not None and self.role is not Role.BRIDGE and sysid != self.robot_id:
            raise MessageError(
                f"this {self.role.label} link speaks for robot {self.robot_id}; "
                f"{type(record).__name__} is for robot {sysid}"
            )
        if isinstance(record, NeighbourState):
            return [self._neighbour_frame(record, sysid)]
        component = self._component_of(record)
        return [self.frame(msg, sysid, component) for msg in self.mapper.messages(record)]

    def _component_of(self, record: Record) -> int:
        """The component a record goes out as: a bridge speaks for the firmware it plays as the firmware."""
        if self.role is Role.BRIDGE and (
            isinstance(record, SensorFrame) or (isinstance(record, Heartbeat) and record.role is Role.FIRMWARE)
        ):
            return COMPONENT_FIRMWARE
        return self.component_id

    def _neighbour_frame(self, state: NeighbourState, sysid: int) -> bytes:
        """A NeighbourState's frame from its template (:class:`FrameTemplates`): this link's seq, CRC, signature."""
        template = self._templates.get(self._template_scope, state)
        if template is None:
            (msg,) = self.mapper.messages(state)
            template = self._pack(msg, sysid, 0, self.component_id)
            self._templates.put(self._template_scope, state, template)
        frame = bytearray(template)
        stream = (sysid, self.component_id)
        frame[_SEQ_BYTE] = self._tx_seq.get(stream, 0)
        self._tx_seq[stream] = (frame[_SEQ_BYTE] + 1) % 256
        if self._signer is not None:
            return self._signer.sign(frame, _NEIGHBOUR_CRC_EXTRA)  # sets the SIGNED flag and redoes the CRC
        frame[-CRC_LEN:] = frame_crc(frame[1:-CRC_LEN], _NEIGHBOUR_CRC_EXTRA).to_bytes(CRC_LEN, "little")
        return bytes(frame)

    def encode_message(self, msg: Any, system_id: int | None = None, component_id: int | None = None) -> bytes:
        """One frame for any message of the swarm dialect, with this link's ids, seq and signing.

        ``system_id`` / ``component_id`` default to this end's; a bridge sends a robot's
        telemetry (GLOBAL_POSITION_INT, STATUSTEXT) as that robot's firmware (component 1).
        """
        sysid = self.robot_id if system_id is None else system_id
        if sysid is None or not 1 <= sysid <= 255:
            raise MessageError(f"encode_message needs a system id in 1..255; got {sysid!r}")
        component = self.component_id if component_id is None else component_id
        if not 0 <= component <= 255:
            raise MessageError(f"encode_message needs a component id in 0..255; got {component!r}")
        return self.frame(msg, sysid, component)

    def frame(self, msg: Any, sysid: int, component: int | None = None) -> bytes:
        """One frame of ``msg`` from ``sysid`` and ``component`` (default this end's): next header seq, signed if signing."""
        component = self.component_id if component is None else component
        stream = (sysid, component)
        seq = self._tx_seq.get(stream, 0)
        frame = self._pack(msg, sysid, seq, component)
        self._tx_seq[stream] = (seq + 1) % 256
        if self._signer is not None:
            frame = self._signer.sign(frame, msg.crc_extra)
        return frame

    def _pack(self, msg: Any, sysid: int, seq: int, component: int) -> bytes:
        """One unsigned frame of ``msg`` from ``sysid`` and ``component`` with header seq ``seq``."""
        packer = self._packer
        packer.srcSystem = sysid
        packer.srcComponent = component
        packer.seq = seq
        try:
            return msg.pack(packer)
        except (struct.error, OverflowError, TypeError, ValueError) as exc:
            raise MessageError(f"{msg.get_type()} cannot be packed: {exc}") from None

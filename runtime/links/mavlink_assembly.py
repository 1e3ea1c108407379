"""SensorFrame assembly: one SensorFrame travels as several MAVLink messages; collect them per sender.

A firmware sends a SensorFrame as eight DISTANCE_SENSOR messages (one per sensor), a
LOCAL_POSITION_NED and an ATTITUDE (the pose), all with the frame's ``time_boot_ms``,
then the dialect's SWARM_SENSOR_FRAME as end marker: its ``parts`` bitmask
(``SWARM_FRAME_PART``) says which of them were sent.  :class:`SensorFrameAssembler`
holds the parts of each sender (system id, component id) and hands them out, as a
:class:`CollectedFrame`, only when the marker arrives and every part it announces arrived
with the same time.  Turning the parts into a record is the mapper's job
(:mod:`runtime.links.mavlink_mapping`); the completeness rule is
``docs/protocol_mavlink.md`` section 5.2.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from runtime.links.base import MalformedFrame
from runtime.links.dialect import swarm as dialect

__all__ = [
    "PART_MESSAGE_IDS",
    "PART_POSITION",
    "PART_ATTITUDE",
    "PARTS_POSE",
    "FLAG_POSE_VALID",
    "distance_parts",
    "CollectedFrame",
    "SensorFrameAssembler",
]

log = logging.getLogger(__name__)

#: The messages that are parts of a SensorFrame (the end marker, SWARM_SENSOR_FRAME, is not one).
PART_MESSAGE_IDS = frozenset(
    {dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR, dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, dialect.MAVLINK_MSG_ID_ATTITUDE}
)
#: SWARM_FRAME_PART bits: bit i is DISTANCE_SENSOR id i (0..7), then the two pose parts.
PART_POSITION = dialect.SWARM_FRAME_PART_LOCAL_POSITION_NED
PART_ATTITUDE = dialect.SWARM_FRAME_PART_ATTITUDE
PARTS_POSE = PART_POSITION | PART_ATTITUDE
_PARTS_KNOWN = 0xFF | PARTS_POSE  # a marker announcing any other bit is incomplete
#: SWARM_SENSOR_FRAME.flags bit: the pose is valid (its two parts are then mandatory).
FLAG_POSE_VALID = dialect.SWARM_FRAME_FLAGS_POSE_VALID


def distance_parts(n_sensors: int) -> int:
    """The parts bits of DISTANCE_SENSOR ids 0..n_sensors-1 (all mandatory in every frame)."""
    return (1 << n_sensors) - 1


@dataclass
class _Pending:
    """The parts of one sender's frame so far: part bit -> the last message received for it."""

    time_boot_ms: int
    parts: dict[int, Any] = field(default_factory=dict)

    @property
    def mask(self) -> int:
        mask = 0
        for bit in self.parts:
            mask |= bit
        return mask


@dataclass(frozen=True)
class CollectedFrame:
    """The messages of one complete SensorFrame: its marker, the distance parts, the pose parts.

    ``position`` and ``attitude`` are None when the marker did not announce both pose parts.
    """

    marker: Any
    distances: tuple[Any, ...]
    position: Any | None
    attitude: Any | None


class SensorFrameAssembler:
    """Collects SensorFrame parts per sender; see the module docstring.

    Frames that are not delivered (a part missing when the marker arrives, a marker never
    arriving before a part with a new time) are counted in :attr:`incomplete`, which the
    codec reads with :meth:`take_incomplete`.
    """

    def __init__(self, n_sensors: int) -> None:
        self.n_sensors = n_sensors  # at most 8: SWARM_FRAME_PART has bits for DISTANCE_SENSOR ids 0..7
        self.incomplete = 0
        self._pending: dict[tuple[int, int], _Pending] = {}

    def take_incomplete(self) -> int:
        n, self.incomplete = self.incomplete, 0
        return n

    def add_part(self, sender: tuple[int, int], message_id: int, msg: Any) -> None:
        """Hold one part (a message of :data:`PART_MESSAGE_IDS`); MalformedFrame for a sensor id out of range."""
        t_ms = msg.time_boot_ms
        pending = self._pending.get(sender)
        if pending is None or pending.time_boot_ms != t_ms:
            if pending is not None and pending.parts:
                self.incomplete += 1  # the previous frame never got its end marker
            pending = _Pending(t_ms)
            self._pending[sender] = pending
        if message_id == dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            if not 0 <= msg.id < self.n_sensors:
                raise MalformedFrame(f"DISTANCE_SENSOR.id {msg.id} is outside 0..{self.n_sensors - 1}")
            pending.parts[1 << msg.id] = msg
        elif message_id == dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            pending.parts[PART_POSITION] = msg
        else:
            pending.parts[PART_ATTITUDE] = msg

    def complete(self, sender: tuple[int, int], marker: Any) -> CollectedFrame | None:
        """The frame a SWARM_SENSOR_FRAME ends, if every part it announces arrived; else None (counted)."""
        pending = self._pending.pop(sender, None)
        required = distance_parts(self.n_sensors)
        if marker.flags & FLAG_POSE_VALID:
            required |= PARTS_POSE
        got = pending.mask if pending is not None and pending.time_boot_ms == marker.time_boot_ms else 0
        announced = marker.parts
        if announced & ~_PARTS_KNOWN or announced & required != required or got & announced != announced:
            self.incomplete += 1
            log.debug(
                "sensor frame seq %d from %s incomplete: parts 0x%x of 0x%x", marker.seq, sender, got, announced
            )
            return None
        assert pending is not None  # got covers the required parts, so parts arrived
        have_pose = announced & PARTS_POSE == PARTS_POSE
        return CollectedFrame(
            marker=marker,
            distances=tuple(pending.parts[1 << k] for k in range(self.n_sensors)),
            position=pending.parts[PART_POSITION] if have_pose else None,
            attitude=pending.parts[PART_ATTITUDE] if have_pose else None,
        )

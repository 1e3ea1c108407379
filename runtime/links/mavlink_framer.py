"""MAVLink 2 framing: received bytes -> whole frames whose CRC checks, and frames -> dialect messages.

:class:`MavlinkFramer` finds frames in what a socket or a serial port delivered: a
frame starts at a magic byte, its length byte says where it ends, and it is a frame
only if its CRC (with the message's CRC_EXTRA from the generated dialect) checks.
Anything else is resynchronised over, one magic byte at a time, and reported as one
:class:`MalformedFrame` per run of junk.  MAVLink 1 frames (magic ``0xFE``) are framed
and CRC-checked as well, so the codec can *refuse* them rather than count them as noise.

Parse limits (datagram framing only; the values live in :mod:`runtime.protocol`): a
datagram longer than :data:`~runtime.protocol.MAVLINK_MAX_DATAGRAM_BYTES` is dropped unread,
and parsing a datagram stops after :data:`~runtime.protocol.MAVLINK_MAX_FRAMES_PER_DATAGRAM`
frames or :data:`~runtime.protocol.MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM` false frame starts
(its rest is dropped).  Each cut is one :class:`ParseLimitExceeded` (a MalformedFrame), so no
datagram costs more than a few valid frames: without them a datagram of magic bytes costs one
frame check per byte.  A serial stream has no such cut (it would hide the frames after a burst
of noise); the line's baud rate bounds what it can cost.

The CRC is checked here, once.  :func:`parse_message` then unpacks the payload of an
accepted frame into the generated dialect's message class without checking it again
(pymavlink's own parser would recompute it, and would honour its ``MAV_IGNORE_CRC``
environment variable, which this module never reads).

These are the serialisation constants of MAVLink 2 (the MAVLink specification, not a
choice of this project); the signing code shares them.
"""

from __future__ import annotations

import functools
import itertools
import re
import struct
from typing import Any

from runtime.links.base import MalformedFrame
from runtime.links.dialect import swarm as dialect
from runtime.protocol import (
    MAVLINK_MAX_DATAGRAM_BYTES,
    MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM,
    MAVLINK_MAX_FRAMES_PER_DATAGRAM,
)

__all__ = [
    "MAGIC_V2",
    "MAGIC_V1",
    "MAX_FRAME_BYTES",
    "HEADER_LEN_V2",
    "HEADER_LEN_V1",
    "CRC_LEN",
    "SIGNATURE_LEN",
    "IFLAG_SIGNED",
    "ParseLimitExceeded",
    "MavlinkFramer",
    "frame_crc",
    "message_id",
    "parse_message",
]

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


def frame_crc(covered: bytes | bytearray, crc_extra: int) -> int:
    """The X.25 CRC of a frame: over ``covered`` (header after the magic byte, and payload), then CRC_EXTRA."""
    crc = dialect.x25crc(covered)
    crc.accumulate(bytes((crc_extra,)))
    return crc.crc


def message_id(frame: bytes) -> int:
    """The message id in a MAVLink 2 frame's header."""
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


def _is_valid(frame: bytes) -> bool:
    """Whether ``frame`` (complete, by its length byte) is a frame: known flags and message id, CRC right."""
    if frame[0] == MAGIC_V2:
        if len(frame) < HEADER_LEN_V2 + CRC_LEN or frame[2] & ~IFLAG_SIGNED:
            return False  # too short, or incompat_flags this link does not know
        msgid = message_id(frame)
        end = HEADER_LEN_V2 + frame[1]
    else:
        if len(frame) < HEADER_LEN_V1 + CRC_LEN:
            return False
        msgid = frame[5]
        end = HEADER_LEN_V1 + frame[1]
    msgtype = dialect.mavlink_map.get(msgid)
    if msgtype is None:
        return False  # an unknown message id: its CRC cannot be checked
    return frame_crc(frame[1:end], msgtype.crc_extra) == _CRC.unpack_from(frame, end)[0]


def _header_refused(buf: bytes | bytearray, pos: int) -> bool:
    """Whether the MAVLink 2 header at ``buf[pos]`` already rules a frame out (unknown flags or message id).

    The same rules as :func:`_is_valid`, read in place: a false start costs no copy and no CRC.
    """
    if buf[pos] != MAGIC_V2 or len(buf) - pos < HEADER_LEN_V2:
        return False  # MAVLink 1, or a header cut short: :func:`_is_valid` decides
    if buf[pos + 2] & ~IFLAG_SIGNED:
        return True
    return (buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)) not in dialect.mavlink_map


def _frame_size(buf: bytes | bytearray, pos: int) -> int | None:
    """Bytes of the frame starting at ``buf[pos]`` (a magic byte), or None until its header arrived."""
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


class ParseLimitExceeded(MalformedFrame):
    """Bytes dropped unparsed because a datagram broke a parse limit (see the module docstring).

    ``limit`` names it: ``"datagram_bytes"`` (dropped unread), ``"frames"`` or
    ``"false_starts"`` (the rest of the datagram dropped).
    """

    def __init__(self, message: str, limit: str) -> None:
        super().__init__(message)
        self.limit = limit


class MavlinkFramer:
    """Bytes -> whole, CRC-valid MAVLink frames, in order, with :class:`MalformedFrame` for the junk between.

    ``stream=False`` (UDP): every :meth:`feed` is whole datagrams; bytes left after the
    last frame are one MalformedFrame, and the parse limits of the module docstring apply
    (a :class:`ParseLimitExceeded` for each cut).  ``stream=True`` (serial): a partial
    frame, or a short run of junk that more bytes may extend, waits for the next
    :meth:`feed`, so a run of line noise is one MalformedFrame however the reads split it;
    at most about :data:`MAX_FRAME_BYTES` are held.
    """

    def __init__(self, stream: bool = False) -> None:
        self.stream = stream
        self._buf = bytearray()

    @property
    def buffered(self) -> int:
        """Bytes held for the next :meth:`feed` (always 0 in datagram framing)."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes | MalformedFrame]:
        """The frames and junk runs in ``data`` (after what an earlier feed left, in stream framing)."""
        out: list[bytes | MalformedFrame] = []
        if not self.stream:
            self._split_datagram(data, out)
            return out
        self._buf += data
        used = self._split(self._buf, out, final=False)
        del self._buf[:used]  # what is left (<= MAX_FRAME_BYTES): a frame start, or junk a next read may continue
        return out

    def split(self, datagram: bytes | bytearray) -> list[bytes | MalformedFrame]:
        """The frames and junk runs of one whole datagram, leaving the stream buffer untouched."""
        out: list[bytes | MalformedFrame] = []
        self._split_datagram(datagram, out)
        return out

    @classmethod
    def _split_datagram(cls, datagram: bytes | bytearray | memoryview, out: list[bytes | MalformedFrame]) -> None:
        if len(datagram) > MAVLINK_MAX_DATAGRAM_BYTES:
            out.append(ParseLimitExceeded(
                f"a datagram of {len(datagram)} bytes (limit {MAVLINK_MAX_DATAGRAM_BYTES}) dropped unread",
                "datagram_bytes"))
            return
        cls._split(bytearray(datagram), out, final=True, limited=True)

    @staticmethod
    def _split(buf: bytearray, out: list[bytes | MalformedFrame], final: bool, limited: bool = False) -> int:
        """Append the frames and junk of ``buf`` to ``out``; returns how many bytes were used.

        ``limited``: apply the per-datagram frame and false-start budgets.
        """
        pos = 0
        junk_from = -1
        n = len(buf)
        frames = false_starts = 0
        while pos < n:
            if buf[pos] != MAGIC_V2 and buf[pos] != MAGIC_V1:
                if junk_from < 0:
                    junk_from = pos
                m = _MAGIC_RE.search(buf, pos)
                pos = n if m is None else m.start()
                continue
            if limited and (frames >= MAVLINK_MAX_FRAMES_PER_DATAGRAM
                            or false_starts >= MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM):
                if junk_from >= 0:
                    out.append(MalformedFrame(f"{pos - junk_from} bytes that are no valid MAVLink frame"))
                if frames >= MAVLINK_MAX_FRAMES_PER_DATAGRAM:
                    what, limit = f"{MAVLINK_MAX_FRAMES_PER_DATAGRAM} frames", "frames"
                else:
                    what, limit = f"{MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM} false frame starts", "false_starts"
                out.append(ParseLimitExceeded(f"{n - pos} bytes after {what} in one datagram dropped", limit))
                return n
            size = _frame_size(buf, pos)
            if size is None or n - pos < size:
                if not final:
                    break  # the start of a frame: wait for the rest
                size = 0  # nothing more will come: a false start, or a frame cut short
            frame = b"" if size == 0 or _header_refused(buf, pos) else bytes(buf[pos : pos + size])
            if not frame or not _is_valid(frame):
                # not a frame after all: resynchronise on the next magic byte
                if junk_from < 0:
                    junk_from = pos
                pos += 1
                false_starts += 1
                continue
            if junk_from >= 0:
                out.append(MalformedFrame(f"{pos - junk_from} bytes that are no valid MAVLink frame"))
                junk_from = -1
            out.append(frame)
            pos += size
            frames += 1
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


@functools.cache
def _field_slices(msgtype: type) -> tuple[tuple[int, int], ...]:
    """(first item, item count) in the unpacked payload of each field, in the message's declared order.

    The payload is laid out largest type first (``msgtype.lengths`` in that wire order,
    arrays as several items, a char array as one bytes item); ``msgtype.orders`` gives each
    declared field's place in it.
    """
    starts = list(itertools.accumulate(msgtype.lengths, initial=0))
    return tuple((starts[k], msgtype.lengths[k]) for k in msgtype.orders)


def parse_message(frame: bytes) -> Any:
    """The dialect message a MAVLink 2 frame the framer accepted carries (the CRC is not checked again)."""
    msgtype = dialect.mavlink_map[message_id(frame)]
    unpacker = msgtype.unpacker
    payload = frame[HEADER_LEN_V2 : HEADER_LEN_V2 + frame[1]]
    if len(payload) < unpacker.size:
        payload += bytes(unpacker.size - len(payload))  # MAVLink 2 senders drop trailing zero bytes
    items = unpacker.unpack_from(payload)
    fields: list[Any] = []
    for first, count in _field_slices(msgtype):
        value = items[first]
        if isinstance(value, bytes):
            value = value.rstrip(b"\x00")  # a char array: a NUL-terminated (or full-length) string
        elif count > 1:
            value = list(items[first : first + count])
        fields.append(value)
    return msgtype(*fields)

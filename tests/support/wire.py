"""Bytes on the wire: MAVLink 2 datagrams split into their frames, and hand-built frames for fuzzing."""

from __future__ import annotations

import hashlib
import struct
import time

from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_signing import signing_timestamp

__all__ = ["split_mavlink_frames", "build_mavlink_frame"]

_HEADER_BYTES = 10
_CRC_BYTES = 2
_SIGNATURE_BYTES = 13
_FLAG_SIGNED = 0x01


def split_mavlink_frames(datagram: bytes) -> list[bytes]:
    """The MAVLink 2 frames of one datagram, by their length bytes (no checks: the datagram is trusted)."""
    frames, pos = [], 0
    while pos < len(datagram):
        size = _HEADER_BYTES + datagram[pos + 1] + _CRC_BYTES
        if datagram[pos + 2] & _FLAG_SIGNED:
            size += _SIGNATURE_BYTES
        frames.append(datagram[pos : pos + size])
        pos += size
    return frames


def build_mavlink_frame(msgid: int, payload: bytes, sysid: int, compid: int, key: bytes | None = None,
                        seq: int = 0) -> bytes:
    """A correctly framed MAVLink 2 frame (valid CRC; signed now with ``key`` if given) around any payload.

    The payload need not be a valid message: that is the point (a parser must refuse or ignore it).
    """
    flags = _FLAG_SIGNED if key is not None else 0x00
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    crc = dialect.x25crc(header[1:] + payload)
    crc.accumulate(bytes((dialect.mavlink_map[msgid].crc_extra,)))
    frame = header + payload + struct.pack("<H", crc.crc)
    if key is not None:
        frame += bytes((0,)) + signing_timestamp(time.time()).to_bytes(6, "little")
        frame += hashlib.sha256(key + frame).digest()[:6]
    return frame

"""Looking at bytes on the wire: MAVLink 2 datagrams split into their frames."""

from __future__ import annotations

__all__ = ["split_mavlink_frames"]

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

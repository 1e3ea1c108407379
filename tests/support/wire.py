"""Bytes on the wire: MAVLink 2 datagrams split into their frames, hand-built frames for fuzzing, and a spoofer."""

from __future__ import annotations

import hashlib
import struct
import time

from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_codec import MavlinkCodec
from runtime.links.mavlink_link import MavlinkLink
from runtime.links.mavlink_signing import SigningConfig, signing_timestamp
from runtime.messages import Record, Role

__all__ = ["split_mavlink_frames", "build_mavlink_frame", "SpoofedSender"]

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


class SpoofedSender:
    """Records a rogue sends with the source address of ``link`` (a genuine end), as a spoofer on the wire would.

    The rogue encodes with a codec of its own (``role``, ``robot_id``, ``signing_key``: none,
    or one that is not the swarm's) and ``link`` transmits the bytes unchanged
    (:meth:`MavlinkLink.inject_datagram`), so they pass a connected socket's address
    filter and reach the signature check.  ``close`` does nothing: the link is not its own.
    """

    def __init__(self, link: MavlinkLink, role: Role | str = Role.BRIDGE, robot_id: int | None = None, *,
                 signing_key: bytes | None = None) -> None:
        self.link = link
        self.codec = MavlinkCodec(role, robot_id, signing=None if signing_key is None else SigningConfig(signing_key))

    def send(self, record: Record) -> None:
        self.link.inject_datagram(self.codec.encode(record))

    def close(self) -> None:
        pass

    def __enter__(self) -> "SpoofedSender":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

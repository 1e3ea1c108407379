"""MAVLink 2 message signing: the key, outgoing signatures, and incoming verification with replay state.

With a :class:`SigningConfig`, every frame a codec sends is signed (:class:`FrameSigner`)
and every frame it receives must verify (:class:`FrameVerifier`), on the raw frame bytes,
before any field is parsed.  ``docs/protocol_mavlink.md`` section 7 is the specification.

pymavlink's own ``check_signature`` is never used: it moves a stream's timestamp floor
*before* checking the HMAC, so one forged frame with a far-future timestamp would lock out
every later genuine frame.  Here the HMAC is checked first and a stream's replay state
moves only after the frame fully verified.
"""

from __future__ import annotations

import hashlib
import hmac
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from runtime.errors import ConfigError
from runtime.links.base import RejectedFrame
from runtime.links.mavlink_framer import CRC_LEN, HEADER_LEN_V2, IFLAG_SIGNED, SIGNATURE_LEN, frame_crc
from runtime.messages import MessageError

__all__ = [
    "MAVLINK_EPOCH_UNIX_S",
    "SigningConfig",
    "FrameSigner",
    "FrameVerifier",
    "load_signing_key",
    "signing_timestamp",
]

#: Signing timestamps count 10 us units since 2015-01-01T00:00:00Z (MAVLink 2 signing spec).
MAVLINK_EPOCH_UNIX_S = 1420070400
_TIMESTAMP_UNITS_PER_S = 100_000
_TIMESTAMP_LIMIT = 1 << 48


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


class FrameSigner:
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
        out[-CRC_LEN:] = frame_crc(out[1:-CRC_LEN], crc_extra).to_bytes(CRC_LEN, "little")
        out.append(self._link_id)
        out += self.next_timestamp().to_bytes(6, "little")
        out += hashlib.sha256(self._key + out).digest()[:6]
        return bytes(out)


class FrameVerifier:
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
        """Return if ``frame`` (CRC already checked) is genuine and new; else raise :class:`RejectedFrame`."""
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

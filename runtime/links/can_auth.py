"""Authenticated CAN, in the style of AUTOSAR SecOC: a truncated HMAC-SHA256 and a freshness value per record.

With a key, a CAN link seals every record it sends (:class:`CanSigner`) and accepts only
records that open (:class:`CanVerifier`).  ``docs/protocol_can.md`` ("Authenticated CAN")
is the specification; in short:

* the CAN key is HMAC-SHA256(swarm key, ``b"swarm-can-auth-v1"``) (:func:`derive_can_key`),
  so the one swarm key file that signs MAVLink also authenticates CAN, and a MAC of one
  protocol is never valid in the other;
* each stream (message type, source robot) has a freshness counter F: the sender's UNIX
  time in milliseconds, made strictly increasing per stream.  A record carries F's low 32
  bits; the receiver takes as F the value with those bits nearest its own clock;
* the MAC is the first 8 bytes of HMAC-SHA256(CAN key, type, source, destination, F as an
  unsigned 64-bit little-endian integer, payload);
* an authenticated body is ``payload | F mod 2**32 (uint32) | MAC (8 bytes) | CRC``, the CRC
  (as on every body) over type, source, destination and all bytes before it.

A receiver refuses (:class:`~runtime.links.base.RejectedFrame`, counted as ``rejected``) a
record whose F lies further than ``window_s`` from its own clock (stale, or from a clock
running ahead), whose F is not newer than the last one it accepted on that stream
(replayed), or whose MAC differs (forged, or sealed with another key).  The cheap checks
come first; only a record that passed all of them moves its stream's last F.

Restarts need no resynchronisation: a restarted sender's F is its clock again, newer
than anything it sent before; a restarted receiver takes the first record of each stream
that lies within the window.  Both ends' clocks must agree to well within ``window_s``
(the same requirement MAVLink signing's timestamps have).
"""

from __future__ import annotations

import hmac
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.links import can_codec as codec
from runtime.links.base import RejectedFrame
from runtime.links.can_codec import CanFrame, CanHeader
from runtime.messages import Record
from runtime.protocol import (
    CAN_AUTH_FRESHNESS_BYTES,
    CAN_AUTH_FRESHNESS_UNIT_S,
    CAN_AUTH_KEY_LABEL,
    CAN_AUTH_MAC_BYTES,
    CAN_AUTH_WINDOW_S,
)

__all__ = ["CanAuthConfig", "CanSigner", "CanVerifier", "derive_can_key", "freshness_at"]

_FRESHNESS = struct.Struct("<I")
_FULL_FRESHNESS = struct.Struct("<Q")
_MODULUS = 1 << (8 * CAN_AUTH_FRESHNESS_BYTES)
_HALF = _MODULUS // 2
#: the widest window the truncated freshness can express unambiguously, with a margin
_MAX_WINDOW_S = _HALF * CAN_AUTH_FRESHNESS_UNIT_S / 4
assert _FRESHNESS.size == CAN_AUTH_FRESHNESS_BYTES


def derive_can_key(swarm_key: bytes) -> bytes:
    """The CAN key of a swarm key: HMAC-SHA256(swarm key, :data:`~runtime.protocol.CAN_AUTH_KEY_LABEL`)."""
    return hmac.digest(bytes(swarm_key), CAN_AUTH_KEY_LABEL, "sha256")


def freshness_at(unix_time_s: float) -> int:
    """The freshness counter's value at a UNIX time (milliseconds, never negative)."""
    return max(0, int(unix_time_s / CAN_AUTH_FRESHNESS_UNIT_S))


def _mac(can_key: bytes, header: CanHeader, freshness: int, payload: bytes) -> bytes:
    message = bytes(header.key) + _FULL_FRESHNESS.pack(freshness) + payload
    return hmac.digest(can_key, message, "sha256")[:CAN_AUTH_MAC_BYTES]


@dataclass(frozen=True)
class CanAuthConfig:
    """Authenticated CAN for one link: the swarm ``key`` (32 bytes) and the freshness ``window_s``."""

    key: bytes = field(repr=False)
    window_s: float = CAN_AUTH_WINDOW_S
    can_key: bytes = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.key, (bytes, bytearray)) or len(self.key) != 32:
            raise ConfigError("the swarm key for CAN authentication must be 32 bytes")
        window = self.window_s
        if isinstance(window, bool) or not isinstance(window, (int, float)) or not 0 < window <= _MAX_WINDOW_S:
            raise ConfigError(f"auth_window_s must be > 0 and <= {_MAX_WINDOW_S:.0f} seconds; got {window!r}")
        object.__setattr__(self, "can_key", derive_can_key(self.key))


class CanSigner:
    """Seals outgoing records: freshness (strictly increasing per stream) and MAC.  Thread-safe."""

    def __init__(self, config: CanAuthConfig, clock: Callable[[], float] = time.time) -> None:
        self._key = config.can_key
        self._clock = clock
        self._last: dict[tuple[int, int], int] = {}
        self._lock = threading.Lock()

    def next_freshness(self, header: CanHeader) -> int:
        stream = (int(header.msg_type), header.source)
        with self._lock:
            # strictly increasing even if the clock steps back or two records share a millisecond
            value = max(freshness_at(self._clock()), self._last.get(stream, -1) + 1)
            self._last[stream] = value
        return value

    def seal(self, header: CanHeader, payload: bytes, freshness: int | None = None) -> bytes:
        """``payload`` followed by the truncated freshness and the MAC (no CRC yet).

        ``freshness`` defaults to the stream's next value; tests pass one to build stale or
        replayed records.
        """
        value = self.next_freshness(header) if freshness is None else freshness
        return payload + _FRESHNESS.pack(value % _MODULUS) + _mac(self._key, header, value, payload)

    def seal_body(self, header: CanHeader, body: bytes, freshness: int | None = None) -> bytes:
        """An unauthenticated body (payload, CRC) as the authenticated body for ``header`` (which has the bit set)."""
        sealed = self.seal(header, body[: -codec.CRC_BYTES], freshness)
        return codec.append_crc(header, sealed)

    def encode(self, record: Record, link_seq: int, *, fd: bool = False, source: int | None = None,
               contract: Contract = CONTRACT_V1, freshness: int | None = None) -> list[CanFrame]:
        """All frames of one authenticated record (as :func:`runtime.links.can_codec.encode`, sealed)."""
        header = replace(codec.header_for(record, source), authenticated=True)
        body = self.seal_body(header, codec.encode_body(record, link_seq, header, contract), freshness)
        return codec.split_body(header, body, fd)


class CanVerifier:
    """Opens incoming authenticated records: window, replay, MAC, in that order; state moves last.

    :attr:`streams` holds, per (message type, source), the freshness of the last record
    accepted.  Only one thread may call :meth:`open` at a time (a link receives on one).
    """

    def __init__(self, config: CanAuthConfig, clock: Callable[[], float] = time.time) -> None:
        self._key = config.can_key
        self._clock = clock
        self.window_s = config.window_s
        self._window = int(round(config.window_s / CAN_AUTH_FRESHNESS_UNIT_S))
        self.streams: dict[tuple[int, int], int] = {}

    def open(self, header: CanHeader, sealed: bytes) -> bytes:
        """The payload of ``sealed`` (an authenticated body without its CRC), or :class:`RejectedFrame`."""
        n = len(sealed) - CAN_AUTH_FRESHNESS_BYTES - CAN_AUTH_MAC_BYTES
        payload, tag = sealed[:n], sealed[n + CAN_AUTH_FRESHNESS_BYTES:]
        (low,) = _FRESHNESS.unpack_from(sealed, n)
        now = freshness_at(self._clock())
        value = now + (low - now + _HALF) % _MODULUS - _HALF  # the value with these low bits nearest now
        name = f"{header.msg_type.name} from robot {header.source}"
        ahead_s = (value - now) * CAN_AUTH_FRESHNESS_UNIT_S
        if value < now - self._window:
            raise RejectedFrame(f"{name}: stale (freshness {-ahead_s:.3f} s old; window {self.window_s:g} s)")
        if value > now + self._window:
            raise RejectedFrame(f"{name}: freshness {ahead_s:.3f} s ahead of this clock (window {self.window_s:g} s)")
        stream = (int(header.msg_type), header.source)
        last = self.streams.get(stream)
        if last is not None and value <= last:
            raise RejectedFrame(f"{name}: replayed (freshness {value} not newer than {last}, already accepted)")
        if not hmac.compare_digest(tag, _mac(self._key, header, value, payload)):
            raise RejectedFrame(f"{name}: bad MAC (forged, or sealed with another key)")
        self.streams[stream] = value
        return payload

"""MAVLink 2 message signing: the key, outgoing signatures, and incoming verification with replay state.

With a :class:`SigningConfig`, every frame a codec sends is signed (:class:`FrameSigner`)
and every frame it receives must verify (:class:`FrameVerifier`), on the raw frame bytes,
before any field is parsed.  ``docs/protocol_mavlink.md`` section 7 is the specification.

Replay state belongs to a process, not to a link: a :class:`ReplayGuard` holds, for every
stream (system id, component id, signing link id), the last timestamp any link of the
process accepted, hands each of the process's links a link id of its own, and knows the
streams the process itself signs.  So a frame heard on one link cannot be replayed into
another as a "new stream", and a frame one link signed, replayed into another link of the
same process, is refused.  ``MavlinkLink`` shares :func:`process_replay_guard` by default.

pymavlink's own ``check_signature`` is never used: it moves a stream's timestamp floor
*before* checking the HMAC, so one forged frame with a far-future timestamp would lock out
every later genuine frame.  Here the HMAC is checked first and a stream's replay state
moves only after the frame fully verified.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

from runtime.errors import ConfigError
from runtime.links.base import RejectedFrame
from runtime.links.mavlink_framer import CRC_LEN, HEADER_LEN_V2, IFLAG_SIGNED, SIGNATURE_LEN, frame_crc
from runtime.messages import MessageError

__all__ = [
    "MAVLINK_EPOCH_UNIX_S",
    "SigningConfig",
    "FrameSigner",
    "FrameVerifier",
    "ReplayGuard",
    "process_replay_guard",
    "signing_timestamp",
]

#: Signing timestamps count 10 us units since 2015-01-01T00:00:00Z (MAVLink 2 signing spec).
MAVLINK_EPOCH_UNIX_S = 1420070400
_TIMESTAMP_UNITS_PER_S = 100_000
_TIMESTAMP_LIMIT = 1 << 48
_LINK_IDS = 256
#: permission bits that let users other than the owner read or replace a key file


def signing_timestamp(unix_time_s: float) -> int:
    """MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) for a UNIX time."""
    return max(0, int((unix_time_s - MAVLINK_EPOCH_UNIX_S) * _TIMESTAMP_UNITS_PER_S))




@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 message signing.  With a config, every frame out is signed and every frame in must be.

    ``link_id`` is this sender's signing link id (part of the replay-protection stream key);
    ``None``: the lowest id no other link sharing the :class:`ReplayGuard` holds.
    ``max_future_s``: a frame whose timestamp is further ahead of the local clock is refused.
    ``max_new_stream_age_s``: the first frame of a stream may be at most this far behind the
    local clock (refuses replays of recorded traffic after a restart); ``None`` disables it.
    """

    key: bytes
    link_id: int | None = None
    max_future_s: float = 60.0
    max_new_stream_age_s: float | None = 60.0

    def __post_init__(self) -> None:
        if not isinstance(self.key, (bytes, bytearray)) or len(self.key) != 32:
            raise ConfigError("MAVLink signing key must be 32 bytes")
        if self.link_id is not None and (not isinstance(self.link_id, int) or not 0 <= self.link_id < _LINK_IDS):
            raise ConfigError(f"signing link_id must be 0..255; got {self.link_id!r}")
        if not self.max_future_s > 0:
            raise ConfigError(f"max_future_s must be > 0; got {self.max_future_s!r}")
        if self.max_new_stream_age_s is not None and not self.max_new_stream_age_s > 0:
            raise ConfigError(f"max_new_stream_age_s must be > 0 or None; got {self.max_new_stream_age_s!r}")


class ReplayGuard:
    """The replay state of one process's signed MAVLink links (share one per process; thread-safe).

    * **Received streams**: (system id, component id, link id) -> the last timestamp any
      link of the process accepted.  A timestamp not above it is a replay, whichever link
      it arrives on.
    * **Link ids**: each link holds its own (:meth:`claim_link_id`), so the streams the
      process sends on different links differ.
    * **Own streams**: every stream the process signs, and on which link id.  A frame of
      one of them arriving on *another* link is the process's own traffic replayed (or a
      second process signing as this one): refused.  Heard on its own link (multicast
      loopback) it is an echo, let through for the codec to drop, and moves nothing.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        #: (system id, component id, link id) -> last accepted timestamp
        self.streams: dict[tuple[int, int, int], int] = {}
        self._link_ids: set[int] = set()
        self._own: dict[tuple[int, int], set[int]] = {}  # (system id, component id) -> link ids signing it

    def claim_link_id(self, link_id: int | None = None) -> int:
        """Hold ``link_id`` (None: the lowest free one) for a link; ConfigError if another link holds it."""
        with self._lock:
            if link_id is None:
                free = [k for k in range(_LINK_IDS) if k not in self._link_ids]
                if not free:
                    raise ConfigError(f"all {_LINK_IDS} MAVLink signing link ids of this process are in use")
                link_id = free[0]
            elif link_id in self._link_ids:
                raise ConfigError(f"signing link id {link_id} is already used by another MAVLink link of this process")
            self._link_ids.add(link_id)
            return link_id

    def release_link_id(self, link_id: int) -> None:
        """A link closed: its id is free again (the streams it signed stay known as this process's own)."""
        with self._lock:
            self._link_ids.discard(link_id)

    def note_signed(self, system_id: int, component_id: int, link_id: int) -> None:
        """This process signs stream (system, component, link id)."""
        with self._lock:
            self._own.setdefault((system_id, component_id), set()).add(link_id)

    def check(self, system_id: int, component_id: int, link_id: int, timestamp: int, *, receiver_link_id: int,
              now: int, max_future: int, max_new_age: int | None) -> None:
        """Accept a frame whose HMAC verified (the stream's floor moves) or raise :class:`RejectedFrame`.

        ``receiver_link_id`` is the link id of the receiving link; times in signing units.
        """
        what = f"system {system_id} component {component_id} link id {link_id}"
        with self._lock:
            signers = self._own.get((system_id, component_id), ())
            if link_id in signers:
                if link_id != receiver_link_id:
                    raise RejectedFrame(f"frame of {what} was signed by another link of this process (a replay)")
                return  # our own frame heard back: an echo, which the codec drops
            if timestamp > now + max_future:
                raise RejectedFrame(
                    f"signed frame of {what} is {(timestamp - now) / _TIMESTAMP_UNITS_PER_S:.1f} s "
                    f"in the future (limit {max_future / _TIMESTAMP_UNITS_PER_S:.0f} s)"
                )
            stream = (system_id, component_id, link_id)
            last = self.streams.get(stream)
            if last is not None:
                if timestamp <= last:
                    raise RejectedFrame(f"replayed or reordered frame of {what} (timestamp {timestamp} <= {last})")
            elif max_new_age is not None and timestamp < now - max_new_age:
                raise RejectedFrame(
                    f"first signed frame of {what} is {(now - timestamp) / _TIMESTAMP_UNITS_PER_S:.1f} s old"
                )
            self.streams[stream] = timestamp


_process_guard: tuple[int, ReplayGuard] | None = None
_process_guard_lock = threading.Lock()


def process_replay_guard() -> ReplayGuard:
    """The :class:`ReplayGuard` this process's links share unless given one (made on first use; a forked child gets its own)."""
    global _process_guard
    with _process_guard_lock:
        if _process_guard is None or _process_guard[0] != os.getpid():
            _process_guard = (os.getpid(), ReplayGuard())
        return _process_guard[1]


class FrameSigner:
    """Outgoing signatures: HMAC-SHA256 (first 6 bytes) over frame + link id + timestamp.

    ``link_id`` is the id this signer's link holds in ``guard``, which learns every stream it signs.
    """

    def __init__(self, config: SigningConfig, clock: Callable[[], float], guard: ReplayGuard, link_id: int) -> None:
        self._key = bytes(config.key)
        self._link_id = link_id
        self._clock = clock
        self._guard = guard
        self._noted: set[tuple[int, int]] = set()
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
        sender = (frame[5], frame[6])
        if sender not in self._noted:
            self._guard.note_signed(*sender, self._link_id)
            self._noted.add(sender)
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
    acceptable advances its stream's floor (in ``guard``, shared by the process's links).
    (pymavlink advances the floor first.)  ``link_id`` is the receiving link's own.
    """

    def __init__(self, config: SigningConfig, clock: Callable[[], float], guard: ReplayGuard, link_id: int) -> None:
        self._key = bytes(config.key)
        self._clock = clock
        self._guard = guard
        self._link_id = link_id
        self._max_future = int(config.max_future_s * _TIMESTAMP_UNITS_PER_S)
        self._max_new_age = (
            None if config.max_new_stream_age_s is None else int(config.max_new_stream_age_s * _TIMESTAMP_UNITS_PER_S)
        )

    def verify(self, frame: bytes, system_id: int, component_id: int) -> None:
        """Return if ``frame`` (CRC already checked) is genuine and new; else raise :class:`RejectedFrame`."""
        if len(frame) < HEADER_LEN_V2 + CRC_LEN + SIGNATURE_LEN or not frame[2] & IFLAG_SIGNED:
            raise RejectedFrame(f"unsigned frame from system {system_id} component {component_id}; signing is required")
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            raise RejectedFrame(f"bad signature on a frame from system {system_id} component {component_id}")
        self._guard.check(
            system_id, component_id, frame[-SIGNATURE_LEN], int.from_bytes(frame[-12:-6], "little"),
            receiver_link_id=self._link_id, now=signing_timestamp(self._clock()),
            max_future=self._max_future, max_new_age=self._max_new_age,
        )

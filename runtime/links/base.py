"""The `Link` base class: public ``send``/``recv`` written once, transports add hooks.

Modelled on python-can's ``BusABC``.  A transport subclasses :class:`Link` and
implements three private hooks:

``_send_record(record)``
    encode and transmit one record (raise :class:`LinkBusy` when the OS buffer is
    full and the frame was dropped after backing off, :class:`LinkError` for a dead link);
``_recv_record(timeout_s) -> Record | None``
    wait at most ``timeout_s`` for one decoded record; return ``None`` on timeout;
    raise :class:`MalformedFrame` for bytes that do not decode (counted, then the base
    keeps waiting), :class:`RejectedFrame` for a frame refused by policy (bad
    signature, unsigned when signing is on, wrong destination; counted likewise);
``_close()``
    release OS resources (called once).

A transport may also report lost frames it detected (sequence gaps) through
``self._count_dropped(k)``, and may pack several records into one transmission by
overriding ``_send_records(records)`` (the hook behind :meth:`Link.send_many`; the default
sends them one by one; an override counts what it sent and dropped with
``self._count_sent(k)`` / ``self._count_dropped(k)``).

The base owns: the monotonic-clock timeout loop, closed-link checks, the optional
receive filter, and :class:`LinkStats`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from runtime.errors import SwarmError
from runtime.messages import Record

__all__ = [
    "Link",
    "LinkError",
    "LinkClosedError",
    "LinkBusy",
    "MalformedFrame",
    "RejectedFrame",
    "LinkStats",
]

log = logging.getLogger(__name__)


class LinkError(SwarmError, OSError):
    """A link cannot be opened or used (port in use, no such interface, dead socket)."""


class LinkClosedError(LinkError):
    """``send`` or ``recv`` on a link that was closed."""


class LinkBusy(LinkError):
    """The transmit buffer stayed full after backing off; the frame was not sent."""


class MalformedFrame(SwarmError, ValueError):
    """Bytes on the wire that do not decode into a valid record (CRC, length, field range)."""


class RejectedFrame(SwarmError, ValueError):
    """A well-formed frame refused by policy (unsigned, bad signature, replayed, foreign)."""


@dataclass
class LinkStats:
    """Counters every link keeps; ``as_dict`` goes into logs and SIL reports."""

    sent: int = 0
    received: int = 0
    dropped: int = 0  # lost in transit (sequence gaps) or not sent (buffer full)
    malformed: int = 0
    rejected: int = 0
    filtered: int = 0  # decoded fine but not wanted by this receiver's filter

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Link:
    """One bidirectional link carrying :mod:`runtime.messages` records.

    Use as a context manager; ``close()`` twice is fine.  ``recv`` returns ``None``
    when nothing (wanted) arrived within the timeout; it never returns a sentinel for
    errors: bad frames are counted in :attr:`stats` and skipped.
    """

    #: Address scheme this transport registers under (``"can"``, ``"mavlink"``).
    scheme: str = ""

    @classmethod
    def check_address(cls, address: str) -> None:
        """Raise what opening ``address`` would for its form alone (a malformed address), opening nothing."""

    def __init__(self, address: str = "", *, accept: Callable[[Record], bool] | None = None) -> None:
        self.address = address
        self.stats = LinkStats()
        self._accept = accept
        self._closed = False
        self._close_lock = threading.Lock()
        self._stats_lock = threading.Lock()

    # ---- public API (written once) --------------------------------------------------------
    def send(self, record: Record) -> None:
        """Transmit one record.  Raises LinkClosedError after close, LinkError if the link died.

        A full transmit buffer is not an exception the caller must handle: the frame is
        counted as dropped and ``LinkBusy`` is logged at debug level.
        """
        self._check_open()
        try:
            self._send_record(record)
        except LinkBusy as exc:
            self._count_dropped(1)
            log.debug("%s: frame dropped, transmit buffer full: %s", self.address, exc)
            return
        self._count_sent(1)

    def send_many(self, records: Iterable[Record]) -> None:
        """Transmit ``records`` in order, in as few transmissions as the transport allows.

        What each receiver gets is what one :meth:`send` per record would give it, in the
        same order; only the packing differs (MAVLink over UDP puts several records' frames
        in one datagram, so that datagram arrives or is lost whole).  Counted per record in
        :attr:`stats` as :meth:`send` counts; a full transmit buffer drops (and counts) the
        records of that transmission.  Raises what :meth:`send` raises.
        """
        self._check_open()
        batch = list(records)
        if batch:
            self._send_records(batch)

    def recv(self, timeout_s: float | None = 0.0) -> Record | None:
        """Next wanted record, or ``None`` if none arrived within ``timeout_s`` (None = wait forever)."""
        self._check_open()
        deadline = None if timeout_s is None else time.monotonic() + max(0.0, timeout_s)
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                record = self._recv_record(remaining)
            except MalformedFrame as exc:
                with self._stats_lock:
                    self.stats.malformed += 1
                log.debug("%s: malformed frame: %s", self.address, exc)
                record = None
            except RejectedFrame as exc:
                with self._stats_lock:
                    self.stats.rejected += 1
                log.debug("%s: rejected frame: %s", self.address, exc)
                record = None
            else:
                if record is not None:
                    if self._accept is not None and not self._accept(record):
                        with self._stats_lock:
                            self.stats.filtered += 1
                    else:
                        with self._stats_lock:
                            self.stats.received += 1
                        return record
            if self._closed:
                raise LinkClosedError(f"link {self.address} was closed while receiving")
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def recv_all(self) -> list[Record]:
        """Every wanted record already waiting, without blocking."""
        out: list[Record] = []
        while (record := self.recv(0.0)) is not None:
            out.append(record)
        return out

    def fileno(self) -> int:
        """A descriptor that ``select`` reports readable when frames arrive, or -1 if none.

        -1 means the transport has no descriptor (python-can's ``virtual`` bus): poll with
        ``recv(timeout_s)`` instead.  A wake-up may carry several records (and a link may
        hold decoded records of an earlier read), so drain with :meth:`recv_all`.
        """
        self._check_open()
        return self._fileno()

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._close()

    def quantise(self, record: Record) -> Record:
        """``record`` as a receiver of this link gets it: fields rounded to what the wire carries.

        The identity for a transport that carries every field exactly; a transport that
        rounds (centimetre readings, float32 poses, ...) overrides it, so tests and the
        twin can apply the link's documented quantisation without sending anything.
        """
        return record

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.address!r} {state}>"

    # ---- helpers for transports ----------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise LinkClosedError(f"link {self.address} is closed")

    def _count_sent(self, records: int) -> None:
        if records > 0:
            with self._stats_lock:
                self.stats.sent += records

    def _count_dropped(self, frames: int) -> None:
        if frames > 0:
            with self._stats_lock:
                self.stats.dropped += frames

    # ---- hooks ---------------------------------------------------------------------------
    def _send_record(self, record: Record) -> None:
        raise NotImplementedError

    def _send_records(self, records: list[Record]) -> None:
        """Transmit several records (:meth:`send_many`); the default sends each on its own."""
        for record in records:
            self.send(record)

    def _recv_record(self, timeout_s: float | None) -> Record | None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _fileno(self) -> int:
        return -1

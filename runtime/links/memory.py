"""In-process transport: links on the same ``memory:<channel>`` deliver records to each other.

Like python-can's ``virtual`` bus, it exists for tests and tools that run every party in
one process (a runtime and a scripted firmware, a monitor beside them) without sockets,
ports or timing of a real network::

    firmware = open_link("memory:bench", robot_id=3, role="firmware")
    runtime = open_link("memory:bench", robot_id=3, role="runtime")
    firmware.send(SensorFrame(3, 0, 0.0, (0.1,) * 8, (0.0, 0.0, 0.0)))
    runtime.recv(1.0)  # -> that SensorFrame, every field exact

A record sent on a channel is offered to every *other* link open on it (never back to
its sender) and screened by the receiver's ``role`` (a :class:`~runtime.messages.Role` or
its label) and ``robot_id`` with the CAN bus's
addressing rules (:func:`runtime.links.can_codec.screen`): a runtime gets its own robot's
SensorFrames and firmware Heartbeat, other robots' NeighbourStates and runtime
Heartbeats, and bridge Heartbeats; a firmware gets WheelCommands for its robot (from
another robot's runtime they are *rejected*); ``bridge`` and ``monitor`` need no robot id
(``monitor`` gets everything).  Records are carried as objects, so :meth:`quantise` is
the identity.  There is no signing.

Each link numbers what it sends; a receiver counts a gap in a sender's numbers as
``stats.dropped``, so :meth:`MemoryLink.simulate_loss` loses records the way a wire does,
and :meth:`MemoryLink.simulate_corruption` delivers one that fails its check (counted
``stats.malformed``).  A receiver whose queue holds ``queue_size`` records drops what
arrives next (counted as dropped by it; the sender and the other receivers go on).
``fileno()`` is -1: poll with ``recv(timeout_s)``.  Channels exist while a link is open
on them and are shared by the threads of one process only.
"""

from __future__ import annotations

import collections
import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from runtime.errors import ConfigError
from runtime.links import can_codec
from runtime.links.base import Link, LinkError, MalformedFrame, RejectedFrame
from runtime.messages import MAX_ROBOT_ID, Record, Role

__all__ = ["MemoryLink", "DEFAULT_QUEUE_SIZE"]

#: records a receiver holds before it drops new arrivals (a reader that stopped reading)
DEFAULT_QUEUE_SIZE = 10_000
#: longest single wait inside recv, so a link closed by another thread is noticed
_WAIT_SLICE_S = 0.25
_OPTIONS = ("robot_id", "role", "queue_size", "accept")


@dataclass(frozen=True)
class _Delivery:
    """One record on its way to one receiver: who sent it, with which link sequence number."""

    sender: int  # the sending link's endpoint number
    seq: int  # numbers count what one sender sent one receiver
    record: Record | None  # None: it arrived corrupted
    verdict: can_codec.Verdict


class _Channel:
    """The links open on one channel name."""

    def __init__(self) -> None:
        self.links: list[MemoryLink] = []


_channels: dict[str, _Channel] = {}
_channels_lock = threading.Lock()
#: endpoint numbers, unique for the life of the process (``id()`` may be reused after a close)
_endpoint_numbers = itertools.count(1)


def _parse_channel(address: str) -> str:
    scheme, _, channel = address.partition(":")
    if scheme != "memory" or not channel:
        raise LinkError(f"{address}: a memory address looks like memory:<channel>, e.g. memory:swarm")
    return channel


class MemoryLink(Link):
    """One endpoint of an in-process channel (see the module docstring for what it delivers)."""

    scheme = "memory"

    def __init__(
        self,
        address: str,
        *,
        robot_id: int | None = None,
        role: Role | str = Role.RUNTIME,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        accept: Callable[[Record], bool] | None = None,
        **unknown: Any,
    ) -> None:
        if unknown:
            signing = sorted(k for k in unknown if k.startswith("signing"))
            if signing:
                raise ConfigError(f"the memory transport has no message signing; drop {', '.join(signing)}")
            raise ConfigError(
                f"unknown memory link option(s) {', '.join(sorted(unknown))}; valid: {', '.join(_OPTIONS)}"
            )
        try:
            parsed_role = Role.parse(role)
        except ValueError:
            raise ConfigError(
                f"memory link role must be one of {', '.join(can_codec.CAN_ROLES)}; got {role!r}"
            ) from None
        if robot_id is None:
            if parsed_role.needs_robot_id:
                raise ConfigError(f"memory link role {parsed_role.label!r} needs robot_id (1..{MAX_ROBOT_ID})")
        elif not isinstance(robot_id, int) or isinstance(robot_id, bool) or not 1 <= robot_id <= MAX_ROBOT_ID:
            raise ConfigError(f"robot_id must be an integer in 1..{MAX_ROBOT_ID}; got {robot_id!r}")
        if not isinstance(queue_size, int) or isinstance(queue_size, bool) or queue_size < 1:
            raise ConfigError(f"queue_size must be an integer >= 1 (records); got {queue_size!r}")
        channel_name = _parse_channel(address)
        super().__init__(address, accept=accept)
        self.channel = channel_name
        self.robot_id = robot_id
        self.role = parsed_role
        self.queue_size = queue_size
        self._inbox: collections.deque[_Delivery] = collections.deque()
        self._arrived = threading.Condition()
        self.endpoint = next(_endpoint_numbers)
        self._next_seq: dict[int, int] = {}  # receiver endpoint -> number of the next record sent to it
        self._lose_next = 0
        self._corrupt_next = 0
        self._send_lock = threading.Lock()
        self._last_seq: dict[int, int] = {}  # sender -> last sequence number received from it
        with _channels_lock:
            self._channel = _channels.setdefault(channel_name, _Channel())
            self._channel.links.append(self)

    # ---- fault injection -------------------------------------------------------------------
    def simulate_loss(self, records: int = 1) -> None:
        """The next ``records`` sends are numbered but never delivered (receivers count them dropped)."""
        self._lose_next += records

    def simulate_corruption(self, records: int = 1) -> None:
        """The next ``records`` sends arrive corrupted: receivers count them malformed, never as records."""
        self._corrupt_next += records

    # ---- hooks -----------------------------------------------------------------------------
    def _send_record(self, record: Record) -> None:
        header = can_codec.header_for(record, source=self.robot_id)  # also refuses what is no record
        with self._send_lock:
            corrupt = self._corrupt_next > 0
            lose = not corrupt and self._lose_next > 0
            if corrupt:
                self._corrupt_next -= 1
            elif lose:
                self._lose_next -= 1
            with _channels_lock:
                receivers = [link for link in self._channel.links if link is not self]
            for receiver in receivers:
                verdict = can_codec.screen(receiver.role, receiver.robot_id, header)
                if verdict is can_codec.Verdict.IGNORE:
                    continue  # not for this receiver: it never learns the record existed
                if corrupt:  # its number cannot be read: the receiver sees no gap
                    receiver._deliver(_Delivery(self.endpoint, -1, None, verdict))
                    continue
                seq = self._next_seq.get(receiver.endpoint, 0)
                self._next_seq[receiver.endpoint] = seq + 1
                if not lose:  # a lost record's number is used up: the receiver counts the gap
                    receiver._deliver(_Delivery(self.endpoint, seq, record, verdict))

    def _deliver(self, delivery: _Delivery) -> None:
        with self._arrived:
            if self._closed:
                return
            if len(self._inbox) >= self.queue_size:
                self._count_dropped(1)
                return
            self._inbox.append(delivery)
            self._arrived.notify()

    def _recv_record(self, timeout_s: float | None) -> Record | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._arrived:
            while not self._inbox:
                if self._closed:
                    return None
                remaining = _WAIT_SLICE_S if deadline is None else deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._arrived.wait(min(remaining, _WAIT_SLICE_S))
            delivery = self._inbox.popleft()
        if delivery.record is None:
            raise MalformedFrame(f"{self.address}: a corrupted record arrived")
        self._count_gap(delivery)
        if delivery.verdict is can_codec.Verdict.REJECT:
            raise RejectedFrame(f"{self.address}: {type(delivery.record).__name__} for robot "
                                f"{delivery.record.robot_id} from another robot refused")
        return delivery.record

    def _count_gap(self, delivery: _Delivery) -> None:
        last = self._last_seq.get(delivery.sender)
        if last is not None and delivery.seq > last + 1:
            self._count_dropped(delivery.seq - last - 1)
        self._last_seq[delivery.sender] = delivery.seq

    def _close(self) -> None:
        with _channels_lock:
            self._channel.links.remove(self)
            if not self._channel.links:
                _channels.pop(self.channel, None)
        with self._arrived:
            self._inbox.clear()
            self._arrived.notify_all()

"""MAVLink 2 transport: the swarm records over UDP (unicast, broadcast, multicast), TCP or serial.

Address forms (``open_link(address, robot_id=3, role="runtime", signing_key=key)``)::

    mavlink:udpin:<host>:<port>            bind and listen; replies go to the pinned peer
    mavlink:udpout:<host>:<port>           send to host:port; only host:port is heard (connected)
    mavlink:udpbcast:<broadcast addr>:<port>  broadcast to the subnet, listen on the port
    mavlink:mcast:<group>:<port>           IP multicast (loopback on, port shared by processes);
                                           [ff11::239:0:0:1]:<port>: interface-local, never leaves the host
    mavlink:tcp:<host>:<port>              TCP client; reconnects when the server goes away
    mavlink:tcpin:<host>:<port>            TCP server; every client that connects is served
    mavlink:serial:<device>:<baud>         serial port (needs ``pip install pyserial``)

``tcp``/``tcpin`` mean what they mean to pymavlink's ``mavutil`` (ArduPilot SITL listens on
``tcp:5760``); TCP and serial are byte streams (:mod:`~runtime.links.mavlink_tcp`,
:mod:`~runtime.links.mavlink_serial`), framed per connection.

Options: ``robot_id`` (= MAVLink system id; optional only for ``role="bridge"``, where it
makes a ``udpin`` bridge link answer only that robot's runtime),
``role`` (a :class:`~runtime.messages.Role` or its label: ``runtime``, ``firmware``,
``bridge``, ``neighbour``; it decides the component id and what is delivered, see
:data:`~runtime.links.mavlink_codec.MAVLINK_ROLES`), ``signing_key``
(32 bytes) or ``signing_key_file`` (private to its owner: ``chmod 600``),
``signing_link_id`` (default: the lowest id no other link of the process holds),
``replay_guard`` (the signing replay state, a :class:`~runtime.links.mavlink_signing.ReplayGuard`;
default: the one every link of this process shares, so a frame accepted on one link is a
replay on all of them; give each simulated device its own when several share a process),
``interface`` (multicast: for an IPv4 group the address of the interface to use, for an IPv6
group its name or index; default: the kernel's choice), ``velocity_frame`` (the coordinate_frame of the WheelCommands this end sends:
``body_ned`` (default), ``body_frd`` or ``local_ned``; see
:mod:`~runtime.links.mavlink_velocity`), ``contract``, ``accept`` (receive filter, as every link).

Each record is sent as one datagram holding all its MAVLink frames (a SensorFrame is
11 frames), so UDP loses or delivers a record whole; :meth:`~runtime.links.base.Link.send_many`
packs several records' frames into one datagram (never splitting a record), within
:data:`~runtime.protocol.MAVLINK_MAX_DATAGRAM_BYTES` and
:data:`~runtime.protocol.MAVLINK_MAX_FRAMES_PER_DATAGRAM`, the limits the receiving framer
enforces.  Peers:

* ``udpout`` connects its socket to host:port, so the kernel drops datagrams from any
  other address (an ICMP port-unreachable from a peer not yet listening costs nothing).
* ``udpin`` learns its reply address only from a datagram holding a frame that verified
  (with signing on, a correctly signed and fresh one) and comes from the peer its role
  talks to (:meth:`~runtime.links.mavlink_codec.MavlinkCodec.answers_to`: a runtime's
  firmware, a firmware's or bridge's runtime, another robot's neighbour channel), and
  pins it: no other address takes it over while the pinned peer keeps talking.  A
  restarted peer (a new address) re-pins with a frame that would itself have pinned and
  comes from the same system and component, once the pinned address has sent no such
  frame for longer than :data:`~runtime.protocol.MAVLINK_PEER_REPIN_SILENCE_S`
  (:class:`~runtime.links.mavlink_udp.PeerPin`).  Refused moves are counted in
  :attr:`MavlinkLink.peer_moves_refused`.

Timeouts the protocol relies on (``docs/protocol_mavlink.md``): the firmware stops its
wheels when no WheelCommand arrived for 0.5 s; the runtime sends a stop command when no
SensorFrame arrived for more than 2 tau = 0.4 s.  Neither is implemented here: the link
moves records; the runtime loop and the firmware own those timers.
"""

from __future__ import annotations

import collections
import errno
import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, UnknownNameError
from runtime.links.base import Link, LinkBusy, LinkError, MalformedFrame, RejectedFrame
from runtime.links.mavlink_codec import CodecCounters, Decoded, MavlinkCodec, SequenceGap
from runtime.keys import load_signing_key
from runtime.links.mavlink_serial import SerialPort
from runtime.links.mavlink_signing import ReplayGuard, SigningConfig, process_replay_guard
from runtime.links.mavlink_tcp import TcpClient, TcpServer, open_tcp
from runtime.links.mavlink_udp import PeerPin, open_udp_socket, send_datagram
from runtime.messages import Record, Role
from runtime.protocol import MAVLINK_MAX_DATAGRAM_BYTES, MAVLINK_MAX_FRAMES_PER_DATAGRAM

__all__ = ["MavlinkLink", "MavlinkAddress", "DatagramPacker", "parse_mavlink_address", "ADDRESS_FORMS"]

log = logging.getLogger(__name__)

#: every address form, for error messages
ADDRESS_FORMS = (
    "mavlink:udpin:<host>:<port>",
    "mavlink:udpout:<host>:<port>",
    "mavlink:udpbcast:<broadcast-address>:<port>",
    "mavlink:mcast:<group>:<port>",
    "mavlink:tcp:<host>:<port>",
    "mavlink:tcpin:<host>:<port>",
    "mavlink:serial:<device>:<baud>",
)
_KINDS = ("udpin", "udpout", "udpbcast", "mcast", "tcp", "tcpin", "serial")
#: the kinds that are byte streams (framed per connection by their port, not per datagram)
_STREAM_KINDS = ("tcp", "tcpin", "serial")
#: one byte more than a datagram may hold, so a longer one shows as too long (the kernel drops the rest)
_RECV_BYTES = MAVLINK_MAX_DATAGRAM_BYTES + 1
#: datagrams read after a recv deadline before giving up (a flood must not stall the caller)
_LATE_READS = 64
#: longest single wait inside recv, so a link closed by another thread is noticed
_WAIT_SLICE_S = 0.25
_OPTIONS = (
    "robot_id", "role", "signing_key", "signing_key_file", "signing_link_id", "signing_max_future_s",
    "replay_guard", "interface", "contract", "accept", "clock", "velocity_frame",
)


@dataclass(frozen=True)
class MavlinkAddress:
    """A parsed ``mavlink:<kind>:<host-or-device>:<port-or-baud>`` address."""

    kind: str
    host: str
    port: int  # UDP port, or baud rate for serial

    def __str__(self) -> str:
        return f"mavlink:{self.kind}:{self.host}:{self.port}"


def parse_mavlink_address(address: str) -> MavlinkAddress:
    """Parse a MAVLink link address; errors list the valid forms."""
    forms = "; ".join(ADDRESS_FORMS)
    scheme, _, rest = address.partition(":")
    kind, _, target = rest.partition(":")
    if scheme != "mavlink" or kind not in _KINDS:
        raise UnknownNameError(f"unknown MAVLink address {address!r}; valid forms: {forms}")
    host, sep, number = target.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]  # [IPv6]:port
    what = "baud rate" if kind == "serial" else "port"
    if not sep or not host or not number.isdigit():
        where = "device" if kind == "serial" else "host"
        raise ConfigError(f"MAVLink address {address!r} needs a {where} and a {what}; valid forms: {forms}")
    value = int(number)
    if kind != "serial" and not 0 <= value <= 65535:
        raise ConfigError(f"MAVLink address {address!r}: port must be 0..65535; got {value}")
    if kind == "serial" and value <= 0:
        raise ConfigError(f"MAVLink address {address!r}: baud rate must be positive; got {value}")
    return MavlinkAddress(kind, host, value)


class DatagramPacker:
    """Whole records' frames gathered into datagrams within the receiving framer's limits.

    :meth:`add` one record's frames at a time; it hands back the datagram gathered so far
    (bytes, records in it) when this record would not fit in it any more (at most
    :data:`~runtime.protocol.MAVLINK_MAX_DATAGRAM_BYTES` bytes and
    :data:`~runtime.protocol.MAVLINK_MAX_FRAMES_PER_DATAGRAM` frames; a record that alone
    exceeds them still goes whole, in a datagram of its own).  :meth:`take` hands back the last one.
    """

    def __init__(self) -> None:
        self._frames: list[bytes] = []
        self._bytes = 0
        self._records = 0

    def add(self, frames: list[bytes]) -> tuple[bytes, int] | None:
        size = sum(len(f) for f in frames)
        full = None
        if self._records and (self._bytes + size > MAVLINK_MAX_DATAGRAM_BYTES
                              or len(self._frames) + len(frames) > MAVLINK_MAX_FRAMES_PER_DATAGRAM):
            full = self.take()
        self._frames += frames
        self._bytes += size
        self._records += 1
        return full

    def take(self) -> tuple[bytes, int] | None:
        """The datagram gathered so far and how many records it holds (None if empty); starts a new one."""
        if not self._records:
            return None
        out = (b"".join(self._frames), self._records)
        self._frames, self._bytes, self._records = [], 0, 0
        return out


class MavlinkLink(Link):
    """MAVLink 2 link (see the module docstring for addresses and options).

    Extra attributes: :attr:`codec` (its :class:`CodecCounters` in ``codec.counters``),
    :attr:`peer` (where datagrams go), :attr:`peer_pin` (udpin: the
    :class:`~runtime.links.mavlink_udp.PeerPin` choosing it; :attr:`peer_identity` and
    :attr:`peer_moves_refused` read it), :attr:`local_address` (the bound UDP address).
    """

    @classmethod
    def check_address(cls, address: str) -> None:
        parse_mavlink_address(address)


    scheme = "mavlink"

    def __init__(
        self,
        address: str,
        *,
        robot_id: int | None = None,
        role: Role | str = Role.RUNTIME,
        signing_key: bytes | None = None,
        signing_key_file: str | Path | None = None,
        signing_link_id: int | None = None,
        signing_max_future_s: float = 60.0,
        replay_guard: ReplayGuard | None = None,
        interface: str | None = None,
        contract: Contract = CONTRACT_V1,
        accept: Callable[[Record], bool] | None = None,
        clock: Callable[[], float] = time.time,
        velocity_frame: str | int | None = None,
        **unknown: Any,
    ) -> None:
        if unknown:
            raise ConfigError(
                f"unknown MAVLink link option(s) {', '.join(sorted(unknown))}; valid: {', '.join(_OPTIONS)}"
            )
        super().__init__(address, accept=accept)
        self.parsed_address = parse_mavlink_address(address)
        key = load_signing_key(signing_key, signing_key_file)
        signing = None
        if key is not None:
            signing = SigningConfig(key, link_id=signing_link_id, max_future_s=signing_max_future_s)
            if replay_guard is None:
                replay_guard = process_replay_guard()
        kind = self.parsed_address.kind
        self.codec = MavlinkCodec(
            role,
            robot_id,
            signing=signing,
            contract=contract,
            framing="stream" if kind in _STREAM_KINDS else "datagram",
            clock=clock,
            replay_guard=replay_guard,
            velocity_frame=velocity_frame,
        )
        self._queue: collections.deque[Decoded] = collections.deque()
        self._send_lock = threading.Lock()
        self._lose_next = 0
        self._sock: socket.socket | None = None
        self._port: SerialPort | TcpClient | TcpServer | None = None  # a byte stream (serial, tcp, tcpin)
        self._peer: tuple[Any, ...] | None = None  # where a udpout/udpbcast/mcast link sends
        #: udpin: the rule choosing where replies go (None for the other kinds)
        self.peer_pin: PeerPin | None = None
        self.local_address: tuple[Any, ...] | None = None
        try:
            if kind == "serial":
                self._port = SerialPort(self.parsed_address.host, self.parsed_address.port, self.address)
            elif kind in ("tcp", "tcpin"):
                self._port = open_tcp(kind, self.parsed_address.host, self.parsed_address.port, self.address)
                if isinstance(self._port, TcpServer):
                    self.local_address = self._port.local_address
            else:
                self._open_udp(kind, interface)
        except BaseException:
            self.codec.release()
            raise

    # ---- opening ---------------------------------------------------------------------------
    def _open_udp(self, kind: str, interface: str | None) -> None:
        addr = self.parsed_address
        self._sock, self._peer = open_udp_socket(kind, addr.host, addr.port, interface=interface, name=self.address)
        self.local_address = self._sock.getsockname()
        if kind == "udpin":
            self.peer_pin = PeerPin(self.address)

    # ---- hooks -----------------------------------------------------------------------------
    def _send_record(self, record: Record) -> None:
        with self._send_lock:
            data = self.codec.encode(record)
            if self._lose_next:
                self._lose_next -= 1  # encoded (header seqs used up), never transmitted
                return
            self._transmit(data)

    def _send_records(self, records: list[Record]) -> None:
        """Records back to back, as many whole records per datagram as the receiver's limits allow.

        Each record's frames take the header seqs one ``send`` each would give them; a full
        buffer drops the records of that datagram (counted); a record that cannot be encoded
        raises after the records before it went out.
        """
        with self._send_lock:
            packer = DatagramPacker()
            try:
                for record in records:
                    frames = self.codec.encode_frames(record)
                    if self._lose_next:
                        self._lose_next -= 1  # encoded (header seqs used up), never transmitted
                        self._count_sent(1)
                        continue
                    full = packer.add(frames)
                    if full is not None:
                        self._transmit_counted(*full)
            finally:
                rest = packer.take()
                if rest is not None:
                    self._transmit_counted(*rest)

    def _transmit_counted(self, data: bytes, records: int) -> None:
        """Transmit one datagram of ``records`` records and count them sent, or dropped when the buffer is full."""
        try:
            self._transmit(data)
        except LinkBusy as exc:
            self._count_dropped(records)
            log.debug("%s: %d records dropped, transmit buffer full: %s", self.address, records, exc)
            return
        self._count_sent(records)

    def send_message(self, message: Any, system_id: int | None = None, component_id: int | None = None) -> None:
        """Send any message of the swarm dialect (e.g. STATUSTEXT) with this link's ids and signing.

        ``system_id`` / ``component_id`` override the ids (:meth:`MavlinkCodec.encode_message`).
        """
        self._check_open()
        with self._send_lock:
            self._transmit(self.codec.encode_message(message, system_id, component_id))

    def simulate_loss(self, records: int = 1) -> None:
        """Fault injection: the next ``records`` sends are encoded but not transmitted.

        Their header sequence numbers are used up, so the receiver counts the loss as a
        sequence gap (in MAVLink frames), exactly as a loss on the wire.
        """
        self._lose_next += records

    def inject_datagram(self, data: bytes) -> None:
        """Fault injection: transmit ``data`` as it is, from this link's socket (or serial port), to its peer.

        What a spoofer forging this link's source address puts on the wire: junk, or
        frames encoded elsewhere (other ids, no or a wrong key).  Counts nothing.
        """
        self._check_open()
        with self._send_lock:
            self._transmit(bytes(data))

    def _transmit(self, data: bytes) -> None:
        if self._port is not None:
            self._port.write(data)  # a stream: LinkBusy while a TCP peer is missing, LinkError when dead
            return
        assert self._sock is not None
        if self.peer is None:
            raise LinkBusy(f"{self.address}: no peer heard yet, nowhere to send")
        send_datagram(self._sock, data, self.peer, connected=self.parsed_address.kind == "udpout", name=self.address,
                      closed=lambda: self._closed)

    def _recv_record(self, timeout_s: float | None) -> Record | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        late = 0
        while True:
            while self._queue:
                item = self._queue.popleft()
                if isinstance(item, SequenceGap):
                    self._count_dropped(item.frames)
                    continue
                if isinstance(item, (MalformedFrame, RejectedFrame)):
                    raise item
                return item
            remaining = _WAIT_SLICE_S if deadline is None else max(0.0, deadline - time.monotonic())
            got = self._read_into_queue(min(remaining, _WAIT_SLICE_S))
            if self._closed:
                return None
            if deadline is not None and time.monotonic() >= deadline:
                # past the deadline, keep reading what is already waiting, but not forever
                late += 1
                if not got or late > _LATE_READS:
                    return None

    def _read_into_queue(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` for bytes and decode them; False on timeout or close."""
        if self._closed:
            return False
        if self._port is not None:
            framed = self._port.read(timeout_s)
            self._queue.extend(self.codec.feed_frames(framed))
            return bool(framed)
        sock = self._sock
        assert sock is not None
        try:
            ready, _, _ = select.select([sock], [], [], timeout_s)
        except (OSError, ValueError) as exc:
            if self._closed:
                return False
            raise LinkError(f"{self.address}: waiting for data failed: {exc}") from None
        if not ready:
            return False
        try:
            data, source = sock.recvfrom(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as exc:
            if self._closed:
                return False
            if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                return True  # ICMP port-unreachable from an earlier send: nothing to read
            raise LinkError(f"{self.address}: receive failed: {exc.strerror or exc}") from None
        items = self.codec.feed(data)
        if self.peer_pin is not None and self.codec.last_feed_peer is not None:
            self.peer_pin.heard(source, self.codec.last_feed_peer)
        self._queue.extend(items)
        return True

    def _fileno(self) -> int:
        if self._sock is not None:
            return self._sock.fileno()
        if self._port is not None:
            return self._port.fileno()
        return -1

    def _close(self) -> None:
        self.codec.release()
        if self._sock is not None:
            self._sock.close()
        if self._port is not None:
            self._port.close()

    @property
    def counters(self) -> CodecCounters:
        return self.codec.counters

    @property
    def peer(self) -> tuple[Any, ...] | None:
        """Where datagrams go: the address given (udpout, udpbcast, mcast) or the pinned peer (udpin)."""
        return self.peer_pin.address if self.peer_pin is not None else self._peer

    @property
    def peer_identity(self) -> tuple[int, int] | None:
        """udpin: the (system id, component id) the pinned peer speaks as."""
        return self.peer_pin.identity if self.peer_pin is not None else None

    @property
    def peer_moves_refused(self) -> int:
        """udpin: datagrams from another address that would have moved the reply address."""
        return self.peer_pin.moves_refused if self.peer_pin is not None else 0

    @property
    def robot_id(self) -> int | None:
        """This end's robot id (the MAVLink system id); None for a bridge."""
        return self.codec.robot_id

    @property
    def role(self) -> Role:
        return self.codec.role

    def quantise(self, record: Record) -> Record:
        """``record`` as the receiving end decodes it: 1 ms times, 1 cm readings, float32 poses and speeds."""
        return self.codec.quantise(record)

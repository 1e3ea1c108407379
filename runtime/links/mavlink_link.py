"""MAVLink 2 transport: the swarm records over UDP (unicast, broadcast, multicast) or serial.

Address forms (``open_link(address, robot_id=3, role="runtime", signing_key=key)``)::

    mavlink:udpin:<host>:<port>            bind and listen; replies go to the last peer heard
    mavlink:udpout:<host>:<port>           send to host:port; replies arrive on the same socket
    mavlink:udpbcast:<broadcast addr>:<port>  broadcast to the subnet, listen on the port
    mavlink:mcast:<group>:<port>           IP multicast (loopback on, port shared by processes)
    mavlink:serial:<device>:<baud>         serial port (needs ``pip install pyserial``)

Options: ``robot_id`` (= MAVLink system id; optional only for ``role="bridge"``),
``role`` (a :class:`~runtime.messages.Role` or its label: ``runtime``, ``firmware``,
``bridge``, ``neighbour``; it decides the component id and what is delivered, see
:data:`~runtime.links.mavlink_codec.MAVLINK_ROLES`), ``signing_key``
(32 bytes) or ``signing_key_file``, ``signing_link_id``, ``interface`` (multicast:
the IPv4 address of the interface to use, default: the kernel's choice),
``contract``, ``accept`` (receive filter, as every link).

Each record is sent as one datagram holding all its MAVLink frames (a SensorFrame is
11 frames), so UDP loses or delivers a record whole.  ``udpin`` learns its peer only
from datagrams that carried at least one frame that verified (with signing on, a
correctly signed one), so a rogue sender cannot redirect the replies.

Timeouts the protocol relies on (``docs/protocol_mavlink.md``): the firmware stops its
wheels when no WheelCommand arrived for 0.5 s; the runtime sends a stop command when no
SensorFrame arrived for more than 2 tau = 0.4 s.  Neither is implemented here: the link
moves records; the runtime loop and the firmware own those timers.
"""

from __future__ import annotations

import collections
import errno
import importlib
import logging
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, UnknownNameError
from runtime.links.base import Link, LinkBusy, LinkClosedError, LinkError, MalformedFrame, RejectedFrame
from runtime.links.mavlink_codec import CodecCounters, Decoded, MavlinkCodec, SequenceGap
from runtime.links.mavlink_signing import SigningConfig, load_signing_key
from runtime.messages import Record, Role

__all__ = ["MavlinkLink", "MavlinkAddress", "parse_mavlink_address", "ADDRESS_FORMS"]

log = logging.getLogger(__name__)

#: every address form, for error messages
ADDRESS_FORMS = (
    "mavlink:udpin:<host>:<port>",
    "mavlink:udpout:<host>:<port>",
    "mavlink:udpbcast:<broadcast-address>:<port>",
    "mavlink:mcast:<group>:<port>",
    "mavlink:serial:<device>:<baud>",
)
_KINDS = ("udpin", "udpout", "udpbcast", "mcast", "serial")
_MAX_DATAGRAM = 65535
_SEND_BACKOFF_S = (0.001, 0.002, 0.004)
#: datagrams read after a recv deadline before giving up (a flood must not stall the caller)
_LATE_READS = 64
#: longest single wait inside recv, so a link closed by another thread is noticed
_WAIT_SLICE_S = 0.25
_OPTIONS = (
    "robot_id", "role", "signing_key", "signing_key_file", "signing_link_id", "signing_max_future_s",
    "interface", "contract", "accept", "clock",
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


class MavlinkLink(Link):
    """MAVLink 2 link (see the module docstring for addresses and options).

    Extra attributes: :attr:`codec` (its :class:`CodecCounters` in ``codec.counters``),
    :attr:`peer` (where datagrams go), :attr:`local_address` (the bound UDP address).
    """

    scheme = "mavlink"

    def __init__(
        self,
        address: str,
        *,
        robot_id: int | None = None,
        role: Role | str = Role.RUNTIME,
        signing_key: bytes | None = None,
        signing_key_file: str | Path | None = None,
        signing_link_id: int = 0,
        signing_max_future_s: float = 60.0,
        interface: str | None = None,
        contract: Contract = CONTRACT_V1,
        accept: Callable[[Record], bool] | None = None,
        clock: Callable[[], float] = time.time,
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
        kind = self.parsed_address.kind
        self.codec = MavlinkCodec(
            role,
            robot_id,
            signing=signing,
            contract=contract,
            framing="stream" if kind == "serial" else "datagram",
            clock=clock,
        )
        self._queue: collections.deque[Decoded] = collections.deque()
        self._send_lock = threading.Lock()
        self._lose_next = 0
        self._sock: socket.socket | None = None
        self._serial: Any = None
        self.peer: tuple[Any, ...] | None = None
        self.local_address: tuple[Any, ...] | None = None
        if kind == "serial":
            self._open_serial()
        else:
            self._open_udp(kind, interface)

    # ---- opening ---------------------------------------------------------------------------
    def _resolve(self, host: str, port: int) -> tuple[int, tuple[Any, ...]]:
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(f"{self.address}: cannot resolve host {host!r}: {exc.strerror}") from None
        family, _, _, _, sockaddr = infos[0]
        return family, sockaddr

    def _open_udp(self, kind: str, interface: str | None) -> None:
        addr = self.parsed_address
        family, sockaddr = self._resolve(addr.host, addr.port)
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if kind == "udpin":
                self._bind(sock, sockaddr)
            elif kind == "udpout":
                self._bind(sock, ("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0))
                self.peer = sockaddr
            elif kind == "udpbcast":
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                self._share_port(sock)
                self._bind(sock, ("", addr.port))
                self.peer = sockaddr
            else:  # mcast
                if family != socket.AF_INET:
                    raise LinkError(f"{self.address}: multicast needs an IPv4 group address")
                self._share_port(sock)
                group = socket.inet_aton(sockaddr[0])
                iface = socket.inet_aton(interface or "0.0.0.0")
                try:
                    self._bind(sock, (sockaddr[0], addr.port))  # only this group's datagrams (Linux, BSD)
                except LinkError:
                    self._bind(sock, ("", addr.port))
                try:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, struct.pack("4s4s", group, iface))
                except OSError as exc:
                    reason = exc.strerror or exc
                    raise LinkError(f"{self.address}: cannot join multicast group {sockaddr[0]}: {reason}") from None
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)  # processes on one host hear each other
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
                if interface:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
                self.peer = (sockaddr[0], addr.port)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self.local_address = sock.getsockname()

    @staticmethod
    def _share_port(sock: socket.socket) -> None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            except OSError:
                pass

    def _bind(self, sock: socket.socket, sockaddr: tuple[Any, ...]) -> None:
        try:
            sock.bind(sockaddr)
        except OSError as exc:
            port = sockaddr[1]
            if exc.errno == errno.EADDRINUSE:
                raise LinkError(f"{self.address}: port {port} is already in use") from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise LinkError(f"{self.address}: address {sockaddr[0]!r} is not on this host") from None
            if exc.errno == errno.EACCES:
                raise LinkError(f"{self.address}: no permission to bind port {port}") from None
            raise LinkError(f"{self.address}: cannot bind {sockaddr[0]}:{port}: {exc.strerror or exc}") from None

    def _open_serial(self) -> None:
        try:
            serial = importlib.import_module("serial")
        except ImportError:
            raise LinkError(
                f"{self.address}: MAVLink over serial needs pyserial, which is not installed: pip install pyserial"
            ) from None
        try:
            self._serial = serial.Serial(self.parsed_address.host, self.parsed_address.port, timeout=0)
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            raise LinkError(f"{self.address}: cannot open serial port: {exc}") from None

    # ---- hooks -----------------------------------------------------------------------------
    def _send_record(self, record: Record) -> None:
        with self._send_lock:
            data = self.codec.encode(record)
            if self._lose_next:
                self._lose_next -= 1  # encoded (header seqs used up), never transmitted
                return
            self._transmit(data)

    def send_message(self, message: Any) -> None:
        """Send any message of the swarm dialect (e.g. STATUSTEXT) with this link's ids and signing."""
        self._check_open()
        with self._send_lock:
            self._transmit(self.codec.encode_message(message))

    def simulate_loss(self, records: int = 1) -> None:
        """Fault injection: the next ``records`` sends are encoded but not transmitted.

        Their header sequence numbers are used up, so the receiver counts the loss as a
        sequence gap (in MAVLink frames), exactly as a loss on the wire.
        """
        self._lose_next += records

    def _transmit(self, data: bytes) -> None:
        if self._serial is not None:
            try:
                self._serial.write(data)
            except (OSError, ValueError) as exc:
                raise LinkError(f"{self.address}: serial write failed: {exc}") from None
            return
        assert self._sock is not None
        if self.peer is None:
            raise LinkBusy(f"{self.address}: no peer heard yet, nowhere to send")
        for pause in (*_SEND_BACKOFF_S, None):
            try:
                self._sock.sendto(data, self.peer)
                return
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                if exc.errno != errno.ENOBUFS:
                    if self._closed:
                        raise LinkClosedError(f"link {self.address} was closed while sending") from None
                    raise LinkError(f"{self.address}: send to {self.peer} failed: {exc.strerror or exc}") from None
            if pause is None:
                break
            time.sleep(pause)
        raise LinkBusy(f"{self.address}: transmit buffer full after {len(_SEND_BACKOFF_S)} retries")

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
        if self._serial is not None:
            return self._read_serial(timeout_s)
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
            data, source = sock.recvfrom(_MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as exc:
            if self._closed:
                return False
            if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                return True  # ICMP port-unreachable from an earlier send: nothing to read
            raise LinkError(f"{self.address}: receive failed: {exc.strerror or exc}") from None
        items = self.codec.feed(data)
        if self.parsed_address.kind == "udpin" and self.codec.last_feed_verified:
            self.peer = source  # only a sender whose frames verified may receive our replies
        self._queue.extend(items)
        return True

    def _read_serial(self, timeout_s: float) -> bool:
        ser = self._serial
        try:
            ser.timeout = timeout_s
            waiting = ser.in_waiting
            data = ser.read(waiting if waiting else 1)
            if data and not waiting:
                more = ser.in_waiting
                if more:
                    data += ser.read(more)
        except (OSError, ValueError, TypeError) as exc:
            if self._closed:
                return False
            raise LinkError(f"{self.address}: serial read failed: {exc}") from None
        if not data:
            return False
        self._queue.extend(self.codec.feed(data))
        return True

    def _fileno(self) -> int:
        if self._sock is not None:
            return self._sock.fileno()
        if self._serial is not None:
            return int(self._serial.fileno())
        return -1

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception:  # closing must not fail
                log.debug("%s: error closing serial port", self.address, exc_info=True)

    @property
    def counters(self) -> CodecCounters:
        return self.codec.counters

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

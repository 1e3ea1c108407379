"""CAN transport (python-can): every interface python-can knows, classic CAN or CAN FD.

Addresses::

    can:virtual:<channel>                      python-can virtual bus (one process; tests)
    can:udp_multicast[:<group>[:<port>]]       between processes; default [ff11::239:74:163:2]:43113
    can:udp_multicast:[ff11::1]:43113          IPv6 group (brackets when a port follows)
    can:udp_multicast:239.74.163.2:43113       IPv4 group: reaches every machine on the subnet
    can:socketcan:<ifname>                     a real interface (can0, vcan0)
    can:<interface>[:<channel>]                any other python-can interface (pcan, slcan, ...)

Options (keywords of :func:`runtime.links.open_link`): see :class:`CanLinkOptions`.
The frame layout lives in :mod:`runtime.links.can_codec` and ``docs/protocol_can.md``.

Receive design.  ``_recv_record`` calls ``bus.recv`` directly, in slices of at most
``poll_s`` so that a ``close()`` from another thread ends a blocking ``recv``; there is
no reader thread and no python-can ``Notifier`` (which stops for good when a listener
raises).  Frames are screened by role before reassembly (foreign traffic and this
link's own multicast echo are ignored without counting), reassembled
(:mod:`runtime.links.can_reassembly`), CRC-checked, then passed through the sequence
tracker.  Any unexpected exception while decoding one frame is logged and counted as
malformed; reception goes on.  Only one thread should receive on a link at a time (a
lock enforces it); sending from another thread is fine.

Authentication.  With ``signing_key`` or ``signing_key_file`` (the swarm key, the file
MAVLink signing uses) every record goes out sealed (:mod:`runtime.links.can_auth`:
freshness and a truncated HMAC-SHA256, identifier bit 8 set) and only sealed records
whose freshness and MAC check out are accepted; unauthenticated, stale, replayed and
forged ones are counted as rejected.

Send design.  A record's frames go out back to back.  A full transmit buffer
(``ENOBUFS``/``EAGAIN`` on SocketCAN, a full receiver queue on the virtual bus, a send
timeout) is retried ``send_retries`` times with exponential sleeps from
``send_backoff_s``; then the rest of the record is abandoned and :class:`LinkBusy`
raised, which the base counts as dropped.  An interface that went away (``ENETDOWN``,
``ENODEV``, a closed socket) raises :class:`LinkError`.

Departures from python-can defaults: the udp_multicast default group is
:data:`~runtime.protocol.CAN_UDP_GROUP`, IPv6 interface-local (``ff11::``), which never leaves
this machine (python-can's own defaults, IPv6 ff15:: and IPv4 239.74.163.2, reach other
machines); own echoes of udp_multicast (which loops multicast back to the sender) are dropped by role.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import can

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, check_known_keys
from runtime.links import can_codec as codec
from runtime.links.base import Link, LinkBusy, LinkError, MalformedFrame, RejectedFrame
from runtime.links.can_auth import CanAuthConfig, CanSigner, CanVerifier
from runtime.links.can_reassembly import Reassembler, SequenceTracker
from runtime.links.locality import IPV6_MULTICAST_HINT
from runtime.protocol import CAN_AUTH_WINDOW_S, CAN_REASSEMBLY_TIMEOUT_S, CAN_UDP_GROUP, CAN_UDP_PORT
from runtime.messages import MAX_ROBOT_ID, Heartbeat, NeighbourState, Record, Role, SensorFrame, WheelCommand

__all__ = ["CanLink", "CanLinkOptions", "CanAddress", "parse_can_address", ]

log = logging.getLogger(__name__)


_BUSY_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR})
#: Frames read past a recv deadline before giving up (> 8 classic transfers).
_LATE_FRAMES = 64


@dataclass(frozen=True)
class CanLinkOptions:
    """Options of a CAN link.

    ``robot_id``: this endpoint's robot (1..250); required except for roles
    ``bridge`` and ``monitor``.  ``role`` (a :class:`~runtime.messages.Role`, or its
    label as users type it: ``"runtime"``; stored as the Role) decides what the link
    accepts (see :func:`runtime.links.can_codec.screen` and the protocol document):

    * ``runtime``  SensorFrame and firmware Heartbeat of its own robot, NeighbourState
      and runtime Heartbeats of other robots, bridge Heartbeats;
    * ``firmware`` WheelCommands addressed to its robot (from any other sender they
      are *rejected*), its runtime's Heartbeat;
    * ``neighbour`` NeighbourState and runtime Heartbeats of other robots;
    * ``bridge``   every WheelCommand, NeighbourState and runtime Heartbeat (the
      twin speaking the firmware side for all robots);
    * ``monitor``  everything.

    ``fd`` sends CAN FD single frames (the bus is opened in FD mode), else classic
    8-byte frames; a receiver accepts both.  ``bitrate``/``data_bitrate`` go to
    interfaces that configure the controller (SocketCAN takes it from ``ip link``).
    ``bus_options`` are passed to ``can.Bus`` as they are.

    ``signing_key`` (32 bytes) or ``signing_key_file`` (the swarm key file, as MAVLink
    signing reads it): authenticated CAN (see the module docstring); ``auth_window_s``: how
    far a record's freshness may lie from this endpoint's clock.  The resolved key is
    :attr:`auth` (None without one).
    """

    robot_id: int | None = None
    role: Role = Role.RUNTIME
    fd: bool = False
    bitrate: int | None = None
    data_bitrate: int | None = None
    reassembly_timeout_s: float = CAN_REASSEMBLY_TIMEOUT_S
    send_retries: int = 3
    send_backoff_s: float = 0.002
    poll_s: float = 0.05
    bus_options: Mapping[str, Any] = field(default_factory=dict)
    contract: Contract = CONTRACT_V1
    signing_key: bytes | None = field(default=None, repr=False)
    signing_key_file: str | Path | None = None
    auth_window_s: float = CAN_AUTH_WINDOW_S
    auth: CanAuthConfig | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            role = Role.parse(self.role)
        except ValueError:
            role = None
        if role not in codec.CAN_LINK_ROLES:
            raise ConfigError(f"CAN link role must be one of {', '.join(codec.CAN_ROLES)}; got {self.role!r}")
        object.__setattr__(self, "role", role)
        rid = self.robot_id
        if rid is None:
            if role.needs_robot_id:
                raise ConfigError(f"CAN link role {role.label!r} needs robot_id (1..{MAX_ROBOT_ID})")
        elif not isinstance(rid, int) or isinstance(rid, bool) or not 1 <= rid <= MAX_ROBOT_ID:
            raise ConfigError(f"robot_id must be an integer in 1..{MAX_ROBOT_ID}; got {rid!r}")
        if not isinstance(self.fd, bool):
            raise ConfigError(f"fd must be True (CAN FD) or False (classic CAN); got {self.fd!r}")
        for name in ("bitrate", "data_bitrate"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value <= 0):
                raise ConfigError(f"{name} must be a positive integer (bit/s) or None; got {value!r}")
        for name in ("reassembly_timeout_s", "poll_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0 seconds; got {getattr(self, name)!r}")
        if not isinstance(self.send_retries, int) or self.send_retries < 0:
            raise ConfigError(f"send_retries must be an integer >= 0; got {self.send_retries!r}")
        if not self.send_backoff_s >= 0:
            raise ConfigError(f"send_backoff_s must be >= 0 seconds; got {self.send_backoff_s!r}")
        if self.signing_key is not None or self.signing_key_file is not None:
            # the one swarm key loader (file checks included); imported here so that
            # unauthenticated CAN does not load the MAVLink modules
            from runtime.keys import load_signing_key

            key = load_signing_key(self.signing_key, self.signing_key_file)
            object.__setattr__(self, "auth", CanAuthConfig(key, self.auth_window_s))

    @classmethod
    def from_kwargs(cls, options: Mapping[str, Any]) -> "CanLinkOptions":
        check_known_keys(options, [f.name for f in fields(cls) if f.init], "CAN link option")
        return cls(**options)


@dataclass(frozen=True)
class CanAddress:
    """A parsed ``can:`` address: what to hand to ``can.Bus``."""

    interface: str
    channel: str | None
    kwargs: Mapping[str, Any] = field(default_factory=dict)


def parse_can_address(address: str) -> CanAddress:
    """Parse ``can:<interface>[:<channel>]``; :class:`LinkError` if malformed or the interface is unknown."""
    scheme, _, rest = address.partition(":")
    if scheme != "can" or not rest:
        raise LinkError(f"{address}: a CAN address looks like can:<interface>:<channel>, e.g. can:socketcan:can0")
    interface, _, channel = rest.partition(":")
    known = sorted(can.interfaces.VALID_INTERFACES)
    if interface not in known:
        raise LinkError(f"{address}: unknown CAN interface {interface!r}; python-can knows: {', '.join(known)}")
    if interface == "udp_multicast":
        return _parse_udp(address, channel)
    if interface == "virtual" and not channel:
        raise LinkError(f"{address}: the virtual interface needs a channel name, e.g. can:virtual:swarm")
    return CanAddress(interface, channel or None)


def _parse_udp(address: str, rest: str) -> CanAddress:
    group, port_text = CAN_UDP_GROUP, ""
    if rest.startswith("["):
        inner, sep, tail = rest[1:].partition("]")
        if not sep or (tail and not tail.startswith(":")):
            raise LinkError(f"{address}: an IPv6 group with a port is written [group]:port")
        group, port_text = inner, tail[1:]
    elif rest.count(":") == 1:
        group, port_text = rest.split(":")
    elif rest:
        group = rest  # a bare IPv6 group (several colons) or an IPv4 group
        try:
            ipaddress.ip_address(group)
        except ValueError:
            if ":" in group:  # e.g. ff11::1:43201, an IPv6 group and a port without the brackets
                raise LinkError(f"{address}: an IPv6 group with a port is written [group]:port, "
                                f"e.g. can:udp_multicast:[{CAN_UDP_GROUP}]:{CAN_UDP_PORT}") from None
    port = CAN_UDP_PORT
    if port_text:
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise LinkError(f"{address}: UDP port must be 1..65535; got {port_text!r}")
        port = int(port_text)
    return CanAddress("udp_multicast", group, {"port": port})


def _errno_of(exc: BaseException) -> int | None:
    seen: BaseException | None = exc
    while seen is not None:
        code = getattr(seen, "error_code", None) or getattr(seen, "errno", None)
        if isinstance(code, int):
            return code
        seen = seen.__cause__ or seen.__context__
    return None


def _describe(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    if exc.__cause__ is not None:
        text += f" ({type(exc.__cause__).__name__}: {exc.__cause__})"
    return text


def _open_failure(address: str, target: CanAddress, exc: BaseException) -> LinkError:
    code = _errno_of(exc)
    if target.interface == "udp_multicast":
        what = f"cannot join multicast group {target.channel} port {target.kwargs.get('port')}"
        if code == errno.ENODEV and ":" in (target.channel or ""):
            what += f"; {IPV6_MULTICAST_HINT}"
    elif code == errno.ENODEV:
        what = "no such CAN interface"
    elif code == errno.EAFNOSUPPORT:
        what = "this machine has no SocketCAN support"
    elif code in (errno.EACCES, errno.EPERM):
        what = "permission denied"
    elif isinstance(exc, can.CanInterfaceNotImplementedError) or isinstance(exc, ImportError):
        what = f"python-can interface {target.interface!r} is not usable here"
    else:
        what = f"cannot open {target.interface} channel {target.channel!r}"
    return LinkError(f"{address}: {what} (python-can says {_describe(exc)})")


class CanLink(Link):
    """A :class:`Link` over a python-can bus; see the module docstring for the design."""

    scheme = "can"

    @classmethod
    def check_address(cls, address: str) -> None:
        parse_can_address(address)

    def __init__(self, address: str, *, accept: Callable[[Record], bool] | None = None, **options: Any) -> None:
        super().__init__(address, accept=accept)
        self.options = CanLinkOptions.from_kwargs(options)
        self.target = parse_can_address(address)
        opts = self.options
        auth = opts.auth
        self._signer = CanSigner(auth) if auth is not None else None
        verifier = CanVerifier(auth) if auth is not None else None
        self._reassembler = Reassembler(opts.reassembly_timeout_s, opts.contract, verifier=verifier)
        # with authentication freshness refuses replays; the sequence only counts losses
        self._tracker = SequenceTracker(refuse_repeats=auth is None)
        self._tx_seq: dict[tuple[int, int], int] = {}
        self._tx_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        kwargs: dict[str, Any] = {
            "interface": self.target.interface,
            "can_filters": codec.acceptance_filters(opts.role, opts.robot_id, authenticated=auth is not None),
            "fd": opts.fd,
            **self.target.kwargs,
        }
        if self.target.channel is not None:
            kwargs["channel"] = self.target.channel
        if opts.bitrate is not None:
            kwargs["bitrate"] = opts.bitrate
        if opts.data_bitrate is not None:
            kwargs["data_bitrate"] = opts.data_bitrate
        kwargs.update(opts.bus_options)
        try:
            self._bus: can.BusABC = can.Bus(**kwargs)
        except Exception as exc:  # python-can raises OSError, CanError, ValueError, ImportError...
            self._closed = True
            raise _open_failure(address, self.target, exc) from exc
        log.debug(
            "%s: open as %s robot %s (%s%s)", address, opts.role.label, opts.robot_id, "FD" if opts.fd else "classic",
            ", authenticated" if auth is not None else "",
        )

    # ---- helpers ---------------------------------------------------------------------------
    @property
    def robot_id(self) -> int | None:
        return self.options.robot_id

    @property
    def role(self) -> Role:
        return self.options.role

    @property
    def authenticated(self) -> bool:
        """Whether this link seals what it sends and accepts only authenticated records."""
        return self._signer is not None

    @property
    def bus(self) -> can.BusABC:
        """The python-can bus (for diagnostics; sending on it bypasses the link's sequence)."""
        return self._bus

    def quantise(self, record: Record) -> Record:
        return codec.quantise(record, self.options.contract)

    def _check_identity(self, record: Record) -> None:
        me = self.options.robot_id
        if me is None or not self.options.role.needs_robot_id:
            return
        if isinstance(record, (SensorFrame, NeighbourState, Heartbeat)) and record.robot_id != me:
            raise ConfigError(
                f"{self.address}: {type(record).__name__} of robot {record.robot_id} sent on the link of robot {me}; "
                f"only a bridge link speaks for other robots"
            )

    def _next_link_seq(self, key: tuple[int, int]) -> int:
        with self._tx_lock:
            seq = self._tx_seq.get(key, 0)
            self._tx_seq[key] = (seq + 1) % 256
            return seq

    # ---- hooks -----------------------------------------------------------------------------
    def _send_record(self, record: Record) -> None:
        self._check_identity(record)
        opts = self.options
        source = opts.robot_id if isinstance(record, WheelCommand) else None
        header = codec.header_for(record, source)
        link_seq = self._next_link_seq((int(header.msg_type), header.source))
        if self._signer is None:
            body = codec.encode_body(record, link_seq, header, opts.contract)
        else:
            header = replace(header, authenticated=True)
            body = self._signer.seal_body(header, codec.encode_body(record, link_seq, header, opts.contract))
        for frame in codec.split_body(header, body, opts.fd):
            message = can.Message(
                arbitration_id=frame.can_id,
                is_extended_id=True,
                data=frame.data,
                is_fd=frame.is_fd,
                bitrate_switch=frame.is_fd and opts.data_bitrate is not None,
            )
            self._transmit(message)

    def _transmit(self, message: can.Message) -> None:
        opts = self.options
        for attempt in range(opts.send_retries + 1):
            if self._closed:
                raise LinkError(f"{self.address}: closed while sending")
            try:
                self._bus.send(message, timeout=0.0)
                return
            except (can.CanError, OSError) as exc:
                code = _errno_of(exc)
                busy = code in _BUSY_ERRNOS or (code is None and isinstance(exc, can.CanError))
                if not busy:
                    # ENETDOWN, ENODEV, a closed socket, EINVAL...: retrying will not help
                    raise LinkError(f"{self.address}: CAN send failed ({_describe(exc)})") from exc
                if attempt == opts.send_retries:
                    raise LinkBusy(
                        f"{self.address}: transmit buffer still full after {opts.send_retries} retries "
                        f"({_describe(exc)})"
                    ) from exc
                time.sleep(opts.send_backoff_s * (2**attempt))

    def _recv_record(self, timeout_s: float | None) -> Record | None:
        with self._rx_lock:
            return self._recv_locked(timeout_s)

    def _recv_locked(self, timeout_s: float | None) -> Record | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        poll = self.options.poll_s
        late = 0
        while True:
            self._count_incomplete(time.monotonic())
            if self._closed:
                return None
            wait = poll if deadline is None else min(poll, max(0.0, deadline - time.monotonic()))
            try:
                message = self._bus.recv(wait)
            except (can.CanError, OSError) as exc:
                if self._closed:
                    return None
                if isinstance(exc, OSError) or isinstance(exc.__cause__, OSError):
                    raise LinkError(f"{self.address}: CAN receive failed ({_describe(exc)})") from exc
                # the interface got bytes it could not make a frame of (e.g. a stray datagram)
                raise MalformedFrame(f"undecodable frame from the interface ({_describe(exc)})") from exc
            expired = deadline is not None and time.monotonic() >= deadline
            if message is None:
                if expired:
                    return None
                continue
            record = self._handle(message)
            if record is not None:
                return record
            # frames already queued are still read after the deadline (the rest of a
            # multi-frame transfer); the cap keeps a flooded bus from holding recv forever
            if expired:
                late += 1
                if late > _LATE_FRAMES:
                    return None

    def _handle(self, message: can.Message) -> Record | None:
        if message.is_error_frame or message.is_remote_frame or not message.is_extended_id:
            return None  # not part of this protocol
        now = time.monotonic()
        try:
            header = codec.CanHeader.from_id(message.arbitration_id)
            verdict = codec.screen(self.options.role, self.options.robot_id, header)
            if verdict is codec.Verdict.IGNORE:
                return None
            if verdict is codec.Verdict.REJECT:
                if header.index:
                    return None  # counted once, at the transfer's first frame
                raise RejectedFrame(
                    f"{header.msg_type.name} for robot {header.dest} from robot {header.source}: "
                    f"only robot {header.dest}'s own runtime may send it"
                )
            done = self._reassembler.push(message.arbitration_id, bytes(message.data), now)
            self._count_incomplete(now)
            if done is None:
                return None
            record, link_seq, header = done
            self._count_dropped(self._tracker.observe(header.msg_type, header.source, link_seq, record))
            return record
        except (MalformedFrame, RejectedFrame):
            raise
        except Exception as exc:
            # a decoder defect must not stop reception: log it, count the frame, go on
            log.exception("%s: unexpected error decoding frame 0x%X", self.address, message.arbitration_id)
            raise MalformedFrame(f"frame 0x{message.arbitration_id:X} could not be decoded: {exc!r}") from exc

    def _count_incomplete(self, now: float) -> None:
        self._reassembler.expire(now)
        lost = self._reassembler.take_incomplete()
        refused = self._reassembler.take_refused()
        if lost or refused:
            log.debug("%s: %d incomplete multi-frame transfer(s) discarded, %d refused", self.address, lost, refused)
            with self._stats_lock:
                self.stats.malformed += lost
                self.stats.rejected += refused

    def _fileno(self) -> int:
        try:
            fd = int(self._bus.fileno())
        except NotImplementedError:  # python-can's default: the interface has no descriptor
            return -1
        return fd if fd >= 0 else -1

    def _close(self) -> None:
        try:
            self._bus.shutdown()
        except Exception:  # shutdown must not raise out of close()
            log.warning("%s: error while shutting the CAN bus down", self.address, exc_info=True)

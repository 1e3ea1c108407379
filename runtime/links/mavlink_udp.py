"""The UDP side of a MAVLink link: opening its socket (udpin, udpout, udpbcast, mcast) and the udpin peer pin.

:func:`open_udp_socket` binds (and, for ``udpout``, connects) the socket a
:class:`~runtime.links.mavlink_link.MavlinkLink` of each address kind uses, with one-line
:class:`LinkError` messages for what goes wrong.  :class:`PeerPin` is the rule by which a
``udpin`` link chooses where its replies go (``docs/protocol_mavlink.md`` section 3).
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import logging
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

from runtime.links.base import LinkBusy, LinkClosedError, LinkError
from runtime.links.locality import IPV6_MULTICAST_HINT
from runtime.protocol import MAVLINK_PEER_REPIN_SILENCE_S

__all__ = ["open_udp_socket", "send_datagram", "PeerPin"]

log = logging.getLogger(__name__)

#: pauses between tries when the kernel's send buffer is full (then the send is given up: LinkBusy)
_SEND_BACKOFF_S = (0.001, 0.002, 0.004)
#: Linux's IPV6_MULTICAST_ALL (<linux/in6.h>; not in every Python's socket module): 0 = a socket
#: hears only the groups it joined itself
_IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)


def send_datagram(sock: socket.socket, data: bytes, peer: tuple[Any, ...], *, connected: bool, name: str,
                  closed: Callable[[], bool]) -> None:
    """One datagram to ``peer`` (``connected``: the socket's own peer), backing off briefly when the buffer is full.

    A full buffer after the backoff, or a peer not listening yet, is :class:`LinkBusy` (the caller
    counts it and goes on); a socket closed meanwhile is :class:`LinkClosedError`.
    """
    refused_once = False
    for pause in (*_SEND_BACKOFF_S, None):
        try:
            if connected:
                sock.send(data)
            else:
                sock.sendto(data, peer)
            return
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as exc:
            if exc.errno == errno.ECONNREFUSED:
                # a connected socket reports an earlier datagram's ICMP port-unreachable
                # (the peer was not listening yet) instead of sending: send again at once
                if refused_once:
                    raise LinkBusy(f"{name}: {peer} is not listening (port unreachable)") from None
                refused_once = True
                continue
            if exc.errno != errno.ENOBUFS:
                if closed():
                    raise LinkClosedError(f"link {name} was closed while sending") from None
                raise LinkError(f"{name}: send to {peer} failed: {exc.strerror or exc}") from None
        if pause is None:
            break
        time.sleep(pause)
    raise LinkBusy(f"{name}: transmit buffer full after {len(_SEND_BACKOFF_S)} retries")


def open_udp_socket(kind: str, host: str, port: int, *, interface: str | None, name: str
                    ) -> tuple[socket.socket, tuple[Any, ...] | None]:
    """The non-blocking socket of a ``kind`` link to ``host:port`` and where it sends (None: udpin, not known yet).

    ``udpout`` is connected, so the kernel drops datagrams from any other address;
    ``udpbcast`` and ``mcast`` share their port with other processes.  ``name`` (the link's
    address) starts every error message.
    """
    family, sockaddr = _resolve(host, port, name)
    sock = socket.socket(family, socket.SOCK_DGRAM)
    peer: tuple[Any, ...] | None = None
    try:
        if kind == "udpin":
            _bind(sock, sockaddr, name)
        elif kind == "udpout":
            _bind(sock, ("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0), name)
            try:
                sock.connect(sockaddr)
            except OSError as exc:
                raise LinkError(f"{name}: cannot reach {host}:{port}: {exc.strerror or exc}") from None
            peer = sockaddr
        elif kind == "udpbcast":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            _share_port(sock)
            _bind(sock, ("", port), name)
            peer = sockaddr
        else:  # mcast
            _join_group(sock, family, sockaddr, port, interface, name)
            peer = (sockaddr[0], port)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock, peer


def _join_group(sock: socket.socket, family: int, sockaddr: tuple[Any, ...], port: int, interface: str | None,
                name: str) -> None:
    """Join ``sockaddr``'s group on ``port``: loopback on (processes on one host hear each other), TTL / hop limit 1.

    ``interface``: IPv4, the address of the interface to use; IPv6, its name or index (default:
    the kernel's choice).  An interface-local IPv6 group (``ff?1::``) never leaves the host.
    """
    group_text = sockaddr[0]
    if not ipaddress.ip_address(group_text).is_multicast:
        raise LinkError(f"{name}: {group_text} is not a multicast group (IPv4 224.0.0.0/4, IPv6 ff00::/8)")
    _share_port(sock)
    if family == socket.AF_INET6:
        _join_group_v6(sock, group_text, port, interface, name)
        return
    group = socket.inet_aton(group_text)
    iface = socket.inet_aton(interface or "0.0.0.0")
    try:
        _bind(sock, (group_text, port), name)  # only this group's datagrams (Linux, BSD)
    except LinkError:
        _bind(sock, ("", port), name)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, struct.pack("4s4s", group, iface))
    except OSError as exc:
        reason = exc.strerror or exc
        raise LinkError(f"{name}: cannot join multicast group {group_text}: {reason}") from None
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)  # processes on one host hear each other
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    if interface:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)


def _join_group_v6(sock: socket.socket, group: str, port: int, interface: str | None, name: str) -> None:
    try:
        index = 0 if not interface else int(interface) if interface.isdigit() else socket.if_nametoindex(interface)
    except OSError:
        raise LinkError(f"{name}: no network interface {interface!r} (ip link lists them)") from None
    # binding to the group itself needs a scope id for interface-local groups: bind the port, and
    # (Linux) hear only the groups this socket joined, not every group another socket of the host joined
    _bind(sock, ("::", port), name)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
    try:
        sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP,
                        socket.inet_pton(socket.AF_INET6, group) + struct.pack("@I", index))
    except OSError as exc:
        hint = f"; {IPV6_MULTICAST_HINT}" if exc.errno == errno.ENODEV and not index else ""
        raise LinkError(f"{name}: cannot join multicast group {group}: {exc.strerror or exc}{hint}") from None
    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 1)
    if index:
        sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, index)


def _resolve(host: str, port: int, name: str) -> tuple[int, tuple[Any, ...]]:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise LinkError(f"{name}: cannot resolve host {host!r}: {exc.strerror}") from None
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


def _share_port(sock: socket.socket) -> None:
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if hasattr(socket, "SO_REUSEPORT"):
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        except OSError:
            pass


def _bind(sock: socket.socket, sockaddr: tuple[Any, ...], name: str) -> None:
    try:
        sock.bind(sockaddr)
    except OSError as exc:
        port = sockaddr[1]
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(f"{name}: port {port} is already in use") from None
        if exc.errno == errno.EADDRNOTAVAIL:
            raise LinkError(f"{name}: address {sockaddr[0]!r} is not on this host") from None
        if exc.errno == errno.EACCES:
            raise LinkError(f"{name}: no permission to bind port {port}") from None
        raise LinkError(f"{name}: cannot bind {sockaddr[0]}:{port}: {exc.strerror or exc}") from None


class PeerPin:
    """Where a ``udpin`` link's replies go: the first peer heard, pinned.

    :meth:`heard` is told of every datagram that held a verified frame of the peer the
    link's role talks to (its codec decides which).  The first such sender is pinned:
    :attr:`address`, speaking as :attr:`identity` (system id, component id).  The pin moves
    to another address only for the same identity, and only once the pinned address has
    sent no such frame for longer than ``silence_s``
    (:data:`~runtime.protocol.MAVLINK_PEER_REPIN_SILENCE_S`): a restarted peer re-pins, a
    rogue cannot take the seat of a peer that talks.  :attr:`moves_refused` counts the
    datagrams from another address that would have moved it.
    """

    def __init__(self, name: str, silence_s: float | None = None,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.silence_s = MAVLINK_PEER_REPIN_SILENCE_S if silence_s is None else silence_s
        self.address: tuple[Any, ...] | None = None
        self.identity: tuple[int, int] | None = None
        self.moves_refused = 0
        self._monotonic = monotonic
        self._heard_s = -float("inf")

    def heard(self, source: tuple[Any, ...], identity: tuple[int, int]) -> None:
        now = self._monotonic()
        if self.address is None:
            self.address, self.identity, self._heard_s = source, identity, now
            log.debug("%s: peer %s pinned (system %d component %d)", self.name, source, *identity)
            return
        if identity != self.identity:
            self.moves_refused += int(source != self.address)
            return
        if source == self.address:
            self._heard_s = now
            return
        silent_s = now - self._heard_s
        if silent_s <= self.silence_s:
            self.moves_refused += 1
            if self.moves_refused == 1 or self.moves_refused % 100 == 0:
                log.warning("%s: %s speaks as the peer, which talks from %s: not followed (%d refused so far)",
                            self.name, source, self.address, self.moves_refused)
            return
        log.info("%s: peer moved from %s to %s after %.1f s of silence", self.name, self.address, source, silent_s)
        self.address, self._heard_s = source, now

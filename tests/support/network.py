"""UDP and TCP port helpers: ports nobody on this host uses, so parallel test runs never collide."""

from __future__ import annotations

import random
import socket

from runtime.protocol import interface_local_group, sil_radio_address

__all__ = ["ANY_INTERFACE", "LOOPBACK", "free_tcp_port", "free_udp_port", "udp_port_is_free", "radio_address"]

LOOPBACK = "127.0.0.1"
#: bind address meaning every interface, IPv6 and (dual-stack) IPv4: a port free here is free for
#: a multicast group of either family too
ANY_INTERFACE = "::"


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def free_udp_port(host: str = LOOPBACK) -> int:
    """A UDP port free on ``host`` right now (:data:`ANY_INTERFACE`: free on all of them)."""
    with socket.socket(_family(host), socket.SOCK_DGRAM) as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def free_tcp_port(host: str = LOOPBACK) -> int:
    """A TCP port free on ``host`` right now (nothing listens there)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def udp_port_is_free(port: int, host: str = LOOPBACK) -> bool:
    """Whether a UDP socket could bind ``port`` on ``host`` now (a test checks it released its ports)."""
    with socket.socket(_family(host), socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((host, port))
        except OSError:
            return False
        return True


def radio_address() -> str:
    """A neighbour radio of its own: ``mavlink:mcast`` on an IPv6 interface-local group (never leaves
    the host) with a random channel and a free port, so tests running side by side never share one."""
    return sil_radio_address(free_udp_port(ANY_INTERFACE), interface_local_group(random.getrandbits(32)))


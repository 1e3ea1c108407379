"""Links: one interface, many transports, opened by address string.

Address forms (scheme, then the transport's own part)::

    can:virtual:swarm                     python-can virtual bus "swarm" (one process, tests)
    can:udp_multicast:[ff11::239:74:163:2]:43113  python-can udp_multicast between processes (this host only)
    can:udp_multicast:239.74.163.2:43113  the same on an IPv4 group: every host on the subnet
    can:socketcan:can0                    a real CAN interface on the robot
    mavlink:udpin:0.0.0.0:14553           MAVLink 2 listening on a UDP port
    mavlink:udpout:127.0.0.1:14553        MAVLink 2 sending to a UDP peer
    mavlink:tcp:127.0.0.1:5760            MAVLink 2 TCP client (ArduPilot SITL's port); reconnects
    mavlink:tcpin:0.0.0.0:5760            MAVLink 2 TCP server (every client that connects)
    mavlink:serial:/dev/ttyAMA0:115200    MAVLink 2 on a serial port
    memory:swarm                          in-process channel "swarm" (one process: tests, tools)

The registry maps a scheme to ``"module:Class"`` and imports the transport only
when a link of that scheme is opened, so ``import runtime`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from runtime.errors import UnknownNameError
from runtime.links.base import (
    Link,
    LinkBusy,
    LinkClosedError,
    LinkError,
    LinkStats,
    MalformedFrame,
    RejectedFrame,
)

__all__ = [
    "Link",
    "LinkBusy",
    "LinkClosedError",
    "LinkError",
    "LinkStats",
    "MalformedFrame",
    "RejectedFrame",
    "TRANSPORTS",
    "open_link",
    "check_address",
    "link_class",
    "register_transport",
]

#: scheme -> "module:Class", imported lazily by :func:`link_class`.
TRANSPORTS: dict[str, str] = {
    "can": "runtime.links.can_link:CanLink",
    "mavlink": "runtime.links.mavlink_link:MavlinkLink",
    "memory": "runtime.links.memory:MemoryLink",
}


def register_transport(scheme: str, target: str) -> None:
    """Register a transport class given as ``"package.module:ClassName"``."""
    if ":" not in target:
        raise ValueError(f"transport target must look like 'module:Class'; got {target!r}")
    TRANSPORTS[scheme] = target


def link_class(scheme: str) -> type[Link]:
    try:
        target = TRANSPORTS[scheme]
    except KeyError:
        known = ", ".join(sorted(TRANSPORTS))
        raise UnknownNameError(f"unknown link scheme {scheme!r}; known schemes: {known}") from None
    module_name, _, class_name = target.partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def check_address(address: str) -> None:
    """Raise what :func:`open_link` would for an unknown scheme or a malformed address, opening nothing.

    A command checks every address this way, then whether it may use them (signing), then opens them:
    a refused run touches no network (joining an IPv4 group alone sends a membership report).
    """
    scheme, sep, rest = address.partition(":")
    if not sep or not rest:
        known = ", ".join(sorted(TRANSPORTS))
        raise UnknownNameError(
            f"link address {address!r} must look like 'scheme:transport-address' with scheme one of: {known}"
        )
    link_class(scheme).check_address(address)


def open_link(address: str, **options: Any) -> Link:
    """Open a link from an address such as ``"mavlink:udpin:0.0.0.0:14553"``.

    ``options`` go to the transport (e.g. ``robot_id=3``, ``signing_key=b"..."``).
    """
    check_address(address)  # the scheme and the form; the transport then opens it
    return link_class(address.partition(":")[0])(address, **options)

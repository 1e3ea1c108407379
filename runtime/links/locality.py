"""Which link addresses stay on this machine, and the rule that the others must be signed.

One definition, used by ``swarm-runtime`` and ``swarm-sim`` (and ``swarm-sil`` for the links
it gives its processes).  An address is **local** when nothing outside this host can
send on it or hear it:

* ``memory:...`` (one process) and ``can:virtual:...`` (python-can's in-process bus);
* ``mavlink:udpin|udpout|udpbcast|mcast|tcp|tcpin:<host>:<port>`` whose host is a loopback address
  (127.0.0.0/8, ``::1``, ``localhost``) -- a ``udpin`` (or ``tcpin``) on ``0.0.0.0`` listens on
  every interface and is *not* local;
* ``can:udp_multicast:<group>`` and ``mavlink:mcast:<group>:<port>`` whose group is IPv6
  interface-local (``ff?1::/16``), the one multicast scope that never leaves the host (the
  SIL defaults, :data:`runtime.protocol.CAN_UDP_GROUP` and :data:`~runtime.protocol.SIL_RADIO_GROUP`).

Everything else is not: a LAN or radio address, any IPv4 multicast group (sent with TTL 1,
so a group such as python-can's 239.74.163.2 reaches the local subnet), a serial port
(it may be a telemetry radio), a SocketCAN or other CAN interface (a bus other devices share).

:func:`require_signing` is the rule: links on a non-local address need a signing key,
unless the user said ``--insecure``, which is allowed with a loud warning.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Iterable

from runtime.errors import ConfigError
from runtime.protocol import CAN_UDP_GROUP

__all__ = ["is_local_address", "non_local_addresses", "require_signing", "IPV6_MULTICAST_HINT"]

log = logging.getLogger(__name__)

#: Why an IPv6 group (the SIL's interface-local defaults) cannot be joined: no interface carries
#: IPv6 multicast (a container with IPv6 off, a namespace with only lo); the words of the one-line error.
IPV6_MULTICAST_HINT = ("this machine has no interface for IPv6 multicast (ip -6 route show table local lists "
                       "none for ff00::/8); enable IPv6, or name another bus (e.g. --link 'can:socketcan:vcan{id}')")
#: MAVLink address kinds whose host decides locality (UDP and TCP; serial never is local)
_MAVLINK_UDP_KINDS = ("udpin", "udpout", "udpbcast", "mcast", "tcp", "tcpin")


def _is_loopback_host(host: str) -> bool:
    host = host.strip()
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve anywhere


def _is_interface_local_group(group: str) -> bool:
    try:
        ip = ipaddress.ip_address(group.strip("[]"))
    except ValueError:
        return False
    return ip.version == 6 and ip.is_multicast and (ip.packed[1] & 0x0F) == 1  # ff?1::/16


def _udp_multicast_group(channel: str) -> str:
    """The group of ``can:udp_multicast:<channel>`` (``[v6]:port``, ``v4:port``, a bare group, or the default)."""
    if channel.startswith("["):
        return channel[1 : channel.find("]")] if "]" in channel else channel
    if channel.count(":") == 1:
        return channel.split(":")[0]
    return channel or CAN_UDP_GROUP


def is_local_address(address: str) -> bool:
    """Whether nothing outside this host can speak or listen on ``address`` (see the module docstring)."""
    scheme, _, rest = address.partition(":")
    kind, _, target = rest.partition(":")
    if scheme == "memory":
        return True
    if scheme == "can":
        if kind == "virtual":
            return True
        return kind == "udp_multicast" and _is_interface_local_group(_udp_multicast_group(target))
    if scheme == "mavlink" and kind in _MAVLINK_UDP_KINDS:
        host, sep, _port = target.rpartition(":")
        if kind == "mcast" and _is_interface_local_group(host):
            return bool(sep)
        return bool(sep) and _is_loopback_host(host)
    return False


def non_local_addresses(addresses: Iterable[str | None]) -> list[str]:
    """The addresses among ``addresses`` (None entries skipped) that are not local, in order."""
    return [a for a in addresses if a is not None and not is_local_address(a)]


def require_signing(addresses: Iterable[str | None], *, signed: bool, insecure: bool, key_option: str) -> None:
    """Refuse unsigned links on non-local addresses unless ``insecure``; then warn, loudly, once.

    ``key_option`` names the option that gives the key (``--signing-key``), for the message.
    """
    exposed = non_local_addresses(addresses)
    if signed or not exposed:
        return
    where = ", ".join(exposed)
    if not insecure:
        raise ConfigError(
            f"{where} is reachable from other machines and would be unsigned: anyone there could "
            f"command the robot or feed it false data; give {key_option} FILE (the swarm key), or --insecure "
            "to run without signing on purpose"
        )
    log.warning("INSECURE: links %s are not signed (--insecure): any machine that reaches them can command "
                "the robots and feed them false sensor and neighbour data", where)

"""A SIL layout belongs to one bridge at a time: two runs on one machine never share a robot's link.

A bridge holds a :class:`LayoutClaim` on its layout's ports (``port_base + 1 .. port_base + n``)
while it runs.  MAVLink alone would not need it (the bridge's ``udpin`` ports are exclusive), but
CAN does: every process joins a ``udp_multicast`` bus with ``SO_REUSEPORT``, so a second run on
the same ports would join the first run's buses and the two swarms would drive each other.

The claim is a TCP socket bound (not listening) on :data:`~runtime.protocol.SIL_HOST` at each
of those port numbers: a bind is atomic and exclusive, so of two runs started at the same time
exactly one gets the ports; the kernel releases them when the process ends, however it ends (no
stale lock files); and TCP is another port space than the links' UDP, so the claim never stands
in the way of the robots' own sockets.  A run that finds its ports claimed refuses with one line
naming ``--port-base``.  A user's CAN template (``can:socketcan:vcan{id}``) has no ports: its
buses are the user's to share or not.
"""

from __future__ import annotations

import errno
import socket

from runtime.errors import ConfigError
from runtime.protocol import SIL_HOST
from sim_bridge.sil.config import LinkPlan

__all__ = ["LayoutClaim", "LayoutInUse"]


class LayoutInUse(ConfigError):
    """Another run on this machine holds the layout's ports (one line naming ``--port-base``)."""


class LayoutClaim:
    """Hold ``plan``'s ports for robots 1..``n_robots`` until :meth:`close`; :class:`LayoutInUse` if another run does."""

    def __init__(self, plan: LinkPlan, n_robots: int) -> None:
        self._sockets: list[socket.socket] = []
        try:
            for port in plan.ports(n_robots):
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self._sockets.append(sock)
                try:
                    sock.bind((SIL_HOST, port))
                except OSError as exc:
                    if exc.errno != errno.EADDRINUSE:
                        raise ConfigError(f"cannot claim the SIL layout's port {port}: {exc.strerror or exc}") from None
                    raise LayoutInUse(
                        f"the SIL layout {plan.describe()} is in use by another run on this machine (port {port}); "
                        "stop it or give this run another --port-base"
                    ) from None
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for sock in self._sockets:
            sock.close()
        self._sockets.clear()

    def __enter__(self) -> "LayoutClaim":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

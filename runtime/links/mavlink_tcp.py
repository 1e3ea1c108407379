"""The TCP side of a MAVLink link: ``mavlink:tcp:<host>:<port>`` (client) and ``mavlink:tcpin:<host>:<port>`` (server).

The names are pymavlink's (``mavutil.mavlink_connection("tcp:host:port")`` connects,
``"tcpin:host:port"`` listens), so an address means the same to a ground station, MAVProxy
and a swarm link.  ArduPilot SITL listens on ``tcp:5760``: ``swarm-runtime --firmware-link
mavlink:tcp:127.0.0.1:5760`` talks to it.

TCP is a byte stream, like a serial line: frames follow each other and are found by the
stream framer (:class:`~runtime.links.mavlink_framer.MavlinkFramer` in stream mode, no
datagram cuts), one framer per connection, so bytes of two peers never mix.  A record's
frames are written whole, in one ``sendall``.

* :class:`TcpClient` connects when the link opens (a refused or unreachable address is a
  :class:`~runtime.links.base.LinkError` then, so a wrong address is refused at once) and,
  once connected, **reconnects** by itself: when the server closes or resets the connection
  it tries again every :data:`RECONNECT_INTERVAL_S` (a restarted autopilot or SITL is back
  within a second or two).  Sends while disconnected are dropped (:class:`LinkBusy`: the link
  counts them), never blocking the caller.
* :class:`TcpServer` listens and serves every client that connects (a ground station, a
  firmware that dials in): a record sent goes to each; what any of them sends is received.
  A client that stops reading (its socket buffer full for :data:`WRITE_TIMEOUT_S`) is
  dropped, so one stalled ground station cannot hold up the bridge or the runtime.

Both offer what :class:`~runtime.links.mavlink_link.MavlinkLink` needs of a transport:
``write(data)``, ``read(timeout_s)`` (the frames that arrived, each connection framed on its
own), ``fileno()`` and ``close()``.  ``fileno()`` is -1 ("poll with ``recv(timeout)``", as
for python-can's virtual bus): the sockets come and go (reconnects, clients), so no one
descriptor stays readable whenever frames arrive.  Thread-safe: a runtime receives on one
thread and sends on another.
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from runtime.links.base import LinkBusy, LinkError, MalformedFrame
from runtime.links.mavlink_framer import MavlinkFramer

__all__ = ["TcpClient", "TcpServer", "open_tcp", "RECONNECT_INTERVAL_S", "WRITE_TIMEOUT_S"]

log = logging.getLogger(__name__)

#: A client that lost its server tries to connect again this often.
RECONNECT_INTERVAL_S = 0.5
#: How long one connect attempt may take (the first one, at open, and every reconnect).
CONNECT_TIMEOUT_S = 1.0
#: A peer whose socket takes no more bytes for this long is dropped (it stopped reading).
WRITE_TIMEOUT_S = 0.5
#: Bytes read from a connection at a time.
_READ_BYTES = 65536

Framed = list[bytes | MalformedFrame]


class _Connection:
    """One TCP connection and the stream framer of its bytes."""

    def __init__(self, sock: socket.socket, peer: Any) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a record is small: no Nagle delay
        sock.settimeout(WRITE_TIMEOUT_S)  # reads only after select says readable; writes may wait this long
        self.sock = sock
        self.peer = peer
        self.framer = MavlinkFramer(stream=True)

    def write(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read(self) -> bytes:
        """What the peer sent (b"" when it closed); raises OSError when the connection broke."""
        return self.sock.recv(_READ_BYTES)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


def _resolve(host: str, port: int, name: str) -> tuple[int, tuple[Any, ...]]:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise LinkError(f"{name}: cannot resolve host {host!r}: {exc.strerror}") from None
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


def _wait_readable(sockets: list[socket.socket], timeout_s: float, name: str) -> list[socket.socket]:
    if not sockets:
        time.sleep(max(0.0, timeout_s))
        return []
    try:
        ready, _, _ = select.select(sockets, [], [], max(0.0, timeout_s))
    except (OSError, ValueError):
        return []  # a socket closed by another thread meanwhile: the caller looks again
    return ready


class TcpClient:
    """``mavlink:tcp:<host>:<port>``: connect to a server, reconnect when it goes away (module docstring)."""

    def __init__(self, host: str, port: int, name: str, *, monotonic: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.family, self.address = _resolve(host, port, name)
        self.reconnects = 0
        self._monotonic = monotonic
        self._lock = threading.Lock()
        self._conn: _Connection | None = None
        self._next_attempt_s = 0.0
        self._closed = False
        error = self._connect()
        if error is not None:
            raise LinkError(f"{name}: cannot connect to {host}:{port}: {error}")

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def _connect(self) -> str | None:
        """One connect attempt; None when connected, else why not."""
        sock = socket.socket(self.family, socket.SOCK_STREAM)
        sock.settimeout(CONNECT_TIMEOUT_S)
        try:
            sock.connect(self.address)
        except OSError as exc:
            sock.close()
            return str(exc.strerror or exc)
        self._conn = _Connection(sock, self.address)
        return None

    def _ensure(self) -> _Connection | None:
        """The connection, reconnecting first when one is due (under the lock)."""
        if self._conn is None and not self._closed and self._monotonic() >= self._next_attempt_s:
            if self._connect() is None:
                self.reconnects += 1
                log.info("%s: connected again to %s", self.name, self.address)
            else:
                self._next_attempt_s = self._monotonic() + RECONNECT_INTERVAL_S
        return self._conn

    def _lost(self, conn: _Connection, why: str) -> None:
        if self._conn is conn:
            log.warning("%s: connection to %s lost (%s); reconnecting every %.1f s", self.name, self.address, why,
                        RECONNECT_INTERVAL_S)
            conn.close()
            self._conn = None
            self._next_attempt_s = self._monotonic() + RECONNECT_INTERVAL_S

    def write(self, data: bytes) -> None:
        with self._lock:
            conn = self._ensure()
            if conn is None:
                raise LinkBusy(f"{self.name}: not connected to {self.address} (reconnecting)")
            try:
                conn.write(data)
            except OSError as exc:
                self._lost(conn, str(exc.strerror or exc))
                raise LinkBusy(f"{self.name}: send failed, reconnecting: {exc.strerror or exc}") from None

    def read(self, timeout_s: float) -> Framed:
        with self._lock:
            conn = self._ensure()
        if conn is None:
            time.sleep(min(max(0.0, timeout_s), RECONNECT_INTERVAL_S))
            return []
        if not _wait_readable([conn.sock], timeout_s, self.name):
            return []
        try:
            data = conn.read()
        except (BlockingIOError, InterruptedError, socket.timeout):
            return []
        except OSError as exc:
            with self._lock:
                self._lost(conn, str(exc.strerror or exc))
            return []
        if not data:
            with self._lock:
                self._lost(conn, "closed by the server")
            return []
        return conn.framer.feed(data)

    def fileno(self) -> int:
        """-1: the socket changes on every reconnect (module docstring)."""
        return -1

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._conn is not None:
                self._conn.close()
                self._conn = None


class TcpServer:
    """``mavlink:tcpin:<host>:<port>``: listen, serve every client that connects (module docstring)."""

    def __init__(self, host: str, port: int, name: str) -> None:
        self.name = name
        family, sockaddr = _resolve(host, port, name)
        listener = socket.socket(family, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restarted server may bind at once
        try:
            listener.bind(sockaddr)
            listener.listen(8)
        except OSError as exc:
            listener.close()
            if exc.errno == errno.EADDRINUSE:
                raise LinkError(f"{name}: port {port} is already in use") from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise LinkError(f"{name}: address {host!r} is not on this host") from None
            raise LinkError(f"{name}: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        listener.setblocking(False)
        self.listener = listener
        self.local_address = listener.getsockname()
        self.accepted = 0
        self._lock = threading.Lock()
        self._conns: list[_Connection] = []

    @property
    def peers(self) -> list[Any]:
        """The addresses of the clients connected now."""
        with self._lock:
            return [c.peer for c in self._conns]

    def _drop(self, conn: _Connection, why: str) -> None:
        with self._lock:
            if conn in self._conns:
                self._conns.remove(conn)
        conn.close()
        log.info("%s: client %s gone (%s)", self.name, conn.peer, why)

    def write(self, data: bytes) -> None:
        while self._accept():  # a server that only sends (a ground-station feed) takes its clients here
            pass
        with self._lock:
            conns = list(self._conns)
        if not conns:
            raise LinkBusy(f"{self.name}: no client connected, nowhere to send")
        for conn in conns:
            try:
                conn.write(data)
            except OSError as exc:  # a timeout included: that client stopped reading
                self._drop(conn, str(exc.strerror or exc) if not isinstance(exc, socket.timeout) else "stopped reading")

    def _accept(self) -> bool:
        """Take one waiting client, if any; whether one was taken."""
        try:
            sock, peer = self.listener.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return False
        conn = _Connection(sock, peer)
        with self._lock:
            self._conns.append(conn)
        self.accepted += 1
        log.info("%s: client %s connected", self.name, peer)
        return True

    def read(self, timeout_s: float) -> Framed:
        with self._lock:
            by_socket = {c.sock: c for c in self._conns}
        ready = _wait_readable([self.listener, *by_socket], timeout_s, self.name)
        framed: Framed = []
        for sock in ready:
            if sock is self.listener:
                self._accept()
                continue
            conn = by_socket[sock]
            try:
                data = conn.read()
            except (BlockingIOError, InterruptedError, socket.timeout):
                continue
            except OSError as exc:
                self._drop(conn, str(exc.strerror or exc))
                continue
            if not data:
                self._drop(conn, "closed by the client")
                continue
            framed.extend(conn.framer.feed(data))
        return framed

    def fileno(self) -> int:
        """-1: clients come and go (module docstring)."""
        return -1

    def close(self) -> None:
        with self._lock:
            conns, self._conns = self._conns, []
        for conn in conns:
            conn.close()
        self.listener.close()


def open_tcp(kind: str, host: str, port: int, name: str) -> TcpClient | TcpServer:
    """The transport of a ``tcp`` (client) or ``tcpin`` (server) address; LinkError with one line if it cannot open."""
    if kind == "tcp":
        return TcpClient(host, port, name)
    return TcpServer(host, port, name)

"""Count the packets this host sends out of its network interfaces while a test runs (``AF_PACKET``).

:class:`OffHostCapture` opens one ``AF_PACKET`` raw socket (every protocol, every interface; needs
root or ``CAP_NET_RAW``, Linux only) and counts, per interface, the frames the kernel hands a
device to transmit (``PACKET_OUTGOING``).  A frame on a non-loopback interface left, or was about
to leave, this machine.  Multicast the kernel loops back to local sockets (an interface-local IPv6
group) is never handed to a device, so it is never counted anywhere.

Other processes on the machine may send meanwhile (package downloads, ...), so a frame is the
run's when it is UDP or TCP with one of the run's ``ports`` at either end, or IP addressed to one of
its multicast ``groups``; :attr:`off_host` counts those, :attr:`off_host_any` every outgoing frame.
:attr:`loopback` counts the run's frames on ``lo``: a capture that sees them is known to work
(a positive control).
"""

from __future__ import annotations

import ipaddress
import socket
import struct
import threading
from collections import Counter
from collections.abc import Iterable

__all__ = ["OffHostCapture", "capture_unavailable", "frame_of_run"]

_ETH_P_ALL = 0x0003
_PACKET_OUTGOING = 4
_ETH_HEADER = 14
_IPV4, _IPV6, _VLAN = 0x0800, 0x86DD, 0x8100
_UDP, _TCP = 17, 6


def capture_unavailable() -> str | None:
    """Why this process cannot capture (a skip reason), or None when it can."""
    if not hasattr(socket, "AF_PACKET"):
        return "no AF_PACKET sockets on this platform (Linux only)"
    try:
        socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(_ETH_P_ALL)).close()
    except PermissionError:
        return "an AF_PACKET capture needs root or CAP_NET_RAW"
    except OSError as exc:
        return f"cannot open an AF_PACKET socket: {exc.strerror or exc}"
    return None


def _ports_and_destination(frame: bytes) -> tuple[tuple[int, int] | None, str | None]:
    """(source port, destination port) of a UDP/TCP frame and its IP destination (None where it has none)."""
    offset, ethertype = _ETH_HEADER, struct.unpack_from("!H", frame, 12)[0] if len(frame) >= _ETH_HEADER else 0
    if ethertype == _VLAN and len(frame) >= offset + 4:
        ethertype, offset = struct.unpack_from("!H", frame, offset + 2)[0], offset + 4
    if ethertype == _IPV4 and len(frame) >= offset + 20:
        header = (frame[offset] & 0x0F) * 4
        proto, destination = frame[offset + 9], str(ipaddress.IPv4Address(frame[offset + 16:offset + 20]))
        transport = offset + header
    elif ethertype == _IPV6 and len(frame) >= offset + 40:
        proto, destination = frame[offset + 6], str(ipaddress.IPv6Address(frame[offset + 24:offset + 40]))
        transport = offset + 40  # extension headers: not followed (the links send none)
    else:
        return None, None
    if proto in (_UDP, _TCP) and len(frame) >= transport + 4:
        return struct.unpack_from("!HH", frame, transport), destination
    return None, destination


def frame_of_run(frame: bytes, ports: set[int], groups: set[str]) -> bool:
    """Whether an Ethernet ``frame`` is a run's: UDP/TCP with one of ``ports`` at either end, or IP to one of ``groups``."""
    endpoints, destination = _ports_and_destination(frame)
    return (endpoints is not None and bool(ports.intersection(endpoints))) or destination in groups


class OffHostCapture:
    """Count outgoing frames per interface while the ``with`` block runs (see the module docstring)."""

    def __init__(self, ports: Iterable[int] = (), groups: Iterable[str] = ()) -> None:
        self.ports = set(ports)
        self.groups = {str(ipaddress.ip_address(g)) for g in groups}
        self.outgoing: Counter[str] = Counter()  # interface -> every frame it sent
        self.ours: Counter[str] = Counter()  # interface -> the run's frames it sent
        self._sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(_ETH_P_ALL))
        self._sock.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="off-host-capture", daemon=True)
        self._lock = threading.Lock()

    def __enter__(self) -> "OffHostCapture":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._sock.close()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                frame, (interface, _proto, kind, *_rest) = self._sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if kind != _PACKET_OUTGOING:
                continue
            mine = frame_of_run(frame, self.ports, self.groups)
            with self._lock:
                self.outgoing[interface] += 1
                self.ours[interface] += int(mine)

    @property
    def off_host(self) -> int:
        """The run's frames sent out of a non-loopback interface."""
        with self._lock:
            return sum(n for interface, n in self.ours.items() if interface != "lo")

    @property
    def off_host_any(self) -> int:
        """Every frame sent out of a non-loopback interface, the run's or not."""
        with self._lock:
            return sum(n for interface, n in self.outgoing.items() if interface != "lo")

    @property
    def loopback(self) -> int:
        """The run's frames on the loopback interface (each datagram once)."""
        with self._lock:
            return self.ours["lo"]

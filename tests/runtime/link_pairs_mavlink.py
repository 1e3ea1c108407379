"""MAVLink link pairs for the contract suite (tests/runtime/test_link_contract.py).

* ``mavlink-udp``: runtime ``udpin`` on 127.0.0.1 (an ephemeral port: no collisions
  between parallel runs), firmware ``udpout`` to it.
* ``mavlink-udp-signed``: the same with MAVLink 2 signing on both ends.
* ``mavlink-mcast``: firmware and runtime of robot 3 plus ``neighbour`` (the runtime of
  robot 4) on one IPv6 interface-local group (``ff11::``: it never leaves the host), a group
  and port of its own; ``mavlink-mcast-ipv4-lo``: the same on an IPv4 group, sent over the
  loopback interface (``interface="127.0.0.1"``), so that path stays on the host too.
* ``mavlink-tcp`` (and ``-signed``): the firmware listens (``tcpin`` on an ephemeral port, as
  ArduPilot SITL does), the runtime connects (``tcp``); one byte stream each way.

Each end is a device of its own, so each has its own signing replay state
(``replay_guard=ReplayGuard()``): ends sharing one process's state would take each
other's frames for this process's own traffic replayed between its links.

Fault injection: a corrupted frame is a genuine (signed, where signing is on) HEARTBEAT
of robot 3 with one payload bit flipped, sent from a raw socket (on TCP: written into the
firmware's stream to the runtime); a lost record is one the firmware link encodes (using up
its header sequence numbers) and does not transmit.
"""

from __future__ import annotations

import hashlib
import random
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from runtime.links import Link, open_link
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_codec import MavlinkCodec
from runtime.links.mavlink_signing import ReplayGuard, SigningConfig
from runtime.links.mavlink_link import MavlinkLink
from runtime.messages import Heartbeat, Role
from runtime.protocol import interface_local_group, sil_radio_address
from tests.runtime.link_pairs import LinkPair
from tests.support.network import ANY_INTERFACE, free_udp_port

ROBOT = 3
NEIGHBOUR = 4
#: the suite's signing key (any 32 bytes; derived so it is obviously a test key)
TEST_KEY = hashlib.sha256(b"swarm-deploy contract-suite key").digest()


@dataclass
class MavlinkLinkPair(LinkPair):
    #: a second runtime (another robot) on the same network as ``runtime``, where there is one
    neighbour: Link | None = None


def corrupt_heartbeat(key: bytes | None, bit: int = 3) -> bytes:
    """A valid robot-3 HEARTBEAT frame (signed with ``key`` if given) with one payload bit flipped."""
    injector = MavlinkCodec("bridge", signing=None if key is None else SigningConfig(key))
    frame = bytearray(injector.encode(Heartbeat(ROBOT, 12345, Role.FIRMWARE)))
    frame[10] ^= 1 << bit  # first payload byte (custom_mode): the CRC must catch it
    return bytes(frame)


def _injector(target: tuple[Any, ...], key: bytes | None) -> Callable[[], None]:
    def inject() -> None:
        with socket.socket(socket.AF_INET6 if ":" in target[0] else socket.AF_INET, socket.SOCK_DGRAM) as raw:
            if target[0].startswith("239."):
                raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            raw.sendto(corrupt_heartbeat(key), target)

    return inject


def prime_udpin(firmware: MavlinkLink, runtime: MavlinkLink, timeout_s: float = 2.0) -> None:
    """Let the listening runtime learn its peer from a frame that is no record (SYSTEM_TIME).

    A udpin link replies to the last peer it heard; priming this way leaves every
    LinkStats counter at zero.
    """
    firmware.send_message(dialect.MAVLink_system_time_message(int(time.time() * 1e6), 0))
    deadline = time.monotonic() + timeout_s
    while runtime.peer is None:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{runtime.address} never heard the firmware's SYSTEM_TIME")
        runtime.recv(0.02)


def make_udp_pair(key: bytes | None) -> MavlinkLinkPair:
    runtime = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="runtime", signing_key=key,
                        replay_guard=ReplayGuard())
    try:
        port = runtime.local_address[1]
        firmware = open_link(f"mavlink:udpout:127.0.0.1:{port}", robot_id=ROBOT, role="firmware", signing_key=key,
                             replay_guard=ReplayGuard())
    except BaseException:
        runtime.close()
        raise
    try:
        prime_udpin(firmware, runtime)
    except BaseException:
        firmware.close()
        runtime.close()
        raise

    def close() -> None:
        firmware.close()
        runtime.close()

    return MavlinkLinkPair(
        firmware=firmware,
        runtime=runtime,
        inject_corrupt_to_runtime=_injector(("127.0.0.1", port), key),
        lose_next_from_firmware=firmware.simulate_loss,
        close=close,
    )


def make_mcast_pair(key: bytes | None = None, *, ipv4_on_loopback: bool = False) -> MavlinkLinkPair:
    if ipv4_on_loopback:
        group, port, interface = f"239.255.{random.randint(1, 254)}.{random.randint(1, 254)}", free_udp_port(), "127.0.0.1"
    else:
        group, port, interface = interface_local_group(random.getrandbits(32)), free_udp_port(ANY_INTERFACE), None
    address = sil_radio_address(port, group)
    links: list[MavlinkLink] = []
    try:
        for robot, role in ((ROBOT, "firmware"), (ROBOT, "runtime"), (NEIGHBOUR, "runtime")):
            links.append(open_link(address, robot_id=robot, role=role, signing_key=key, interface=interface,
                                   replay_guard=ReplayGuard()))
    except BaseException:
        for link in links:
            link.close()
        raise

    def close() -> None:
        for link in links:
            link.close()

    firmware, runtime, neighbour = links
    return MavlinkLinkPair(
        firmware=firmware,
        runtime=runtime,
        inject_corrupt_to_runtime=_injector((group, port), key),
        lose_next_from_firmware=firmware.simulate_loss,
        close=close,
        neighbour=neighbour,
    )


def make_tcp_pair(key: bytes | None) -> MavlinkLinkPair:
    firmware = open_link("mavlink:tcpin:127.0.0.1:0", robot_id=ROBOT, role="firmware", signing_key=key,
                         replay_guard=ReplayGuard())
    try:
        port = firmware.local_address[1]
        runtime = open_link(f"mavlink:tcp:127.0.0.1:{port}", robot_id=ROBOT, role="runtime", signing_key=key,
                            replay_guard=ReplayGuard())
    except BaseException:
        firmware.close()
        raise

    def close() -> None:
        runtime.close()
        firmware.close()

    return MavlinkLinkPair(
        firmware=firmware,
        runtime=runtime,
        inject_corrupt_to_runtime=lambda: firmware.inject_datagram(corrupt_heartbeat(key)),
        lose_next_from_firmware=firmware.simulate_loss,
        close=close,
    )


PAIRS: dict[str, Callable[[], LinkPair]] = {
    "mavlink-udp": lambda: make_udp_pair(None),
    "mavlink-udp-signed": lambda: make_udp_pair(TEST_KEY),
    "mavlink-mcast": lambda: make_mcast_pair(None),
    "mavlink-mcast-signed": lambda: make_mcast_pair(TEST_KEY),
    "mavlink-mcast-ipv4-lo": lambda: make_mcast_pair(None, ipv4_on_loopback=True),
    "mavlink-tcp": lambda: make_tcp_pair(None),
    "mavlink-tcp-signed": lambda: make_tcp_pair(TEST_KEY),
}

"""CAN link pairs for the contract suite: virtual (classic, FD), udp_multicast (classic), and authenticated ones.

Each pair is firmware and runtime of robot 3, plus ``neighbour``: the runtime of
robot 4 on the same bus (for NeighbourState runtime <-> runtime).  Fault injection
goes through the firmware link's python-can bus, so the frames really travel the
bus the links use.  The authenticated pairs share one swarm key; the corrupt frame they
get is unauthenticated (refused and counted as rejected).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import can

from runtime.links import Link, open_link
from runtime.links import can_codec as codec
from runtime.messages import SensorFrame
from runtime.protocol import CAN_UDP_GROUP
from tests.runtime.link_pairs import LinkPair
from tests.support.network import ANY_INTERFACE, free_udp_port

ROBOT = 3
NEIGHBOUR = 4


@dataclass
class CanLinkPair(LinkPair):
    #: a second runtime (another robot) on the same network as ``runtime``
    neighbour: Link | None = None


def _lose_next_transfer(bus: can.BusABC) -> Callable[[], None]:
    """Make the next record sent on ``bus`` vanish: all of its frames, its link sequence used up."""

    def arm() -> None:
        def dropping_send(msg: can.Message, timeout: float | None = None) -> None:
            # nothing is transmitted; after the transfer's last frame the class's send is back
            header = codec.CanHeader.from_id(msg.arbitration_id)
            if msg.is_fd or header.index == codec.frame_count(header.msg_type, False, header.authenticated) - 1:
                del bus.send

        bus.send = dropping_send  # type: ignore[method-assign]

    return arm


def _inject_corrupt(bus: can.BusABC, fd: bool) -> Callable[[], None]:
    """Put one SensorFrame of robot ``ROBOT`` on ``bus`` with one payload bit flipped."""

    def inject() -> None:
        record = SensorFrame(ROBOT, 99, 1.0, (0.1,) * 8, (0.5, 0.5, 0.0))
        frames = codec.encode(record, 200, fd=fd)
        victim = frames[len(frames) // 2]
        data = bytearray(victim.data)
        data[1] ^= 0x10
        frames[len(frames) // 2] = codec.CanFrame(victim.can_id, bytes(data), victim.is_fd)
        for frame in frames:
            bus.send(can.Message(arbitration_id=frame.can_id, is_extended_id=True, data=frame.data, is_fd=frame.is_fd))

    return inject


def make_pair(address: str, fd: bool, signing_key: bytes | None = None) -> CanLinkPair:
    firmware = open_link(address, robot_id=ROBOT, role="firmware", fd=fd, signing_key=signing_key)
    runtime = open_link(address, robot_id=ROBOT, role="runtime", fd=fd, signing_key=signing_key)
    neighbour = open_link(address, robot_id=NEIGHBOUR, role="runtime", fd=fd, signing_key=signing_key)
    links = (firmware, runtime, neighbour)

    def close() -> None:
        for link in links:
            link.close()

    return CanLinkPair(
        firmware=firmware,
        runtime=runtime,
        inject_corrupt_to_runtime=_inject_corrupt(firmware.bus, fd),
        lose_next_from_firmware=_lose_next_transfer(firmware.bus),
        close=close,
        neighbour=neighbour,
    )


def _virtual(fd: bool, signed: bool = False) -> Callable[[], CanLinkPair]:
    return lambda: make_pair(f"can:virtual:contract-{uuid.uuid4().hex}", fd, os.urandom(32) if signed else None)


def _udp_multicast(signed: bool = False) -> Callable[[], CanLinkPair]:
    return lambda: make_pair(f"can:udp_multicast:[{CAN_UDP_GROUP}]:{free_udp_port(ANY_INTERFACE)}", False,
                             os.urandom(32) if signed else None)


PAIRS: dict[str, Callable[[], LinkPair]] = {
    "can-virtual-classic": _virtual(False),
    "can-virtual-fd": _virtual(True),
    "can-udp_multicast-classic": _udp_multicast(),
    "can-virtual-classic-authenticated": _virtual(False, signed=True),
    "can-virtual-fd-authenticated": _virtual(True, signed=True),
    "can-udp_multicast-classic-authenticated": _udp_multicast(signed=True),
}

"""Memory link pairs for the contract suite: firmware, runtime and a neighbour runtime on one channel.

Fault injection uses the transport's own hooks: a corrupted record is one the firmware
sends with :meth:`~runtime.links.memory.MemoryLink.simulate_corruption` armed, a lost one
is numbered and not delivered (:meth:`~runtime.links.memory.MemoryLink.simulate_loss`).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from dataclasses import dataclass

from runtime.links import Link, open_link
from runtime.links.memory import MemoryLink
from runtime.messages import SensorFrame
from tests.runtime.link_pairs import LinkPair

ROBOT = 3
NEIGHBOUR = 4


@dataclass
class MemoryLinkPair(LinkPair):
    #: a second runtime (another robot) on the same channel as ``runtime``
    neighbour: Link | None = None


def _corrupt_one(firmware: MemoryLink) -> Callable[[], None]:
    def inject() -> None:
        firmware.simulate_corruption()
        firmware.send(SensorFrame(ROBOT, 99, 1.0, (0.1,) * 8, (0.5, 0.5, 0.0)))

    return inject


def make_pair() -> MemoryLinkPair:
    address = f"memory:contract-{uuid.uuid4().hex}"
    firmware = open_link(address, robot_id=ROBOT, role="firmware")
    runtime = open_link(address, robot_id=ROBOT, role="runtime")
    neighbour = open_link(address, robot_id=NEIGHBOUR, role="runtime")
    links = (firmware, runtime, neighbour)

    def close() -> None:
        for link in links:
            link.close()

    return MemoryLinkPair(
        firmware=firmware,
        runtime=runtime,
        inject_corrupt_to_runtime=_corrupt_one(firmware),
        lose_next_from_firmware=firmware.simulate_loss,
        close=close,
        neighbour=neighbour,
    )


PAIRS: dict[str, Callable[[], LinkPair]] = {"memory": make_pair}

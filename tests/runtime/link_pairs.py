"""What the one link contract suite (test_link_contract.py) needs from each transport.

Each transport's test helper module exposes ``PAIRS: dict[str, Callable[[], LinkPair]]``;
the suite is parametrised over the union of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from runtime.links import Link


@dataclass
class LinkPair:
    """Two connected links plus fault-injection handles for the suite.

    ``firmware`` plays the robot's firmware side (sends SensorFrame, receives WheelCommand),
    ``runtime`` the per-robot runtime side; for neighbour links both are runtimes.
    """

    firmware: Link
    runtime: Link
    #: put one corrupted frame on the wire towards ``runtime`` (bit flip in a valid frame)
    inject_corrupt_to_runtime: Callable[[], None]
    #: make the next frame ``firmware`` sends be lost in transit (its sequence number is used up)
    lose_next_from_firmware: Callable[[], None]
    #: release everything (links, sockets, buses); called once by the suite
    close: Callable[[], None]

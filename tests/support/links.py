"""The far end of a ``memory:`` link, for tests that step a runtime by hand.

:func:`memory_link` opens a link for the code under test and a :class:`LinkRecorder` on
the same fresh channel: the recorder keeps every record the link sent (``recorder.sent``)
and puts records on the channel for it (``recorder.inject``).
"""

from __future__ import annotations

import uuid

from runtime.links import Link, open_link
from runtime.messages import Record

__all__ = ["LinkRecorder", "memory_link"]


class LinkRecorder:
    """A ``monitor`` endpoint on a memory channel: records what the others send, injects records."""

    def __init__(self, address: str) -> None:
        self.link = open_link(address, role="monitor")
        self._sent: list[Record] = []

    @property
    def sent(self) -> list[Record]:
        """Every record sent on the channel so far, oldest first (a list the test may slice or clear)."""
        self._sent.extend(self.link.recv_all())
        return self._sent

    def inject(self, record: Record) -> None:
        """Send ``record`` to the channel's other links (screened by their roles, as any record)."""
        self.link.send(record)

    def close(self) -> None:
        self.link.close()


def memory_link(robot_id: int | None, role: str = "runtime", name: str = "test") -> tuple[Link, LinkRecorder]:
    """A memory link for ``robot_id`` / ``role`` on a fresh channel, and the recorder beside it."""
    address = f"memory:{name}-{uuid.uuid4().hex}"
    recorder = LinkRecorder(address)
    return open_link(address, robot_id=robot_id, role=role), recorder

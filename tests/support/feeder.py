"""A scripted firmware for one ``swarm-runtime`` run in the test process: SensorFrames every tau.

:class:`FrameFeeder` opens a ``mavlink:udpin`` bridge link on loopback, waits for the
runtime's first heartbeat (its reply address), then sends robot ``robot_id``'s SensorFrames
once per tau, plus any extra records the test scheduled after a given frame, and keeps
everything the runtime sent.  Use it as a context manager around an in-process ``main()``
(the runtime's ``--port-base`` is :attr:`port_base`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from runtime.contract import CONTRACT_V1
from runtime.links import open_link
from runtime.messages import Record, WheelCommand
from tests.support.records import sensor_frame

__all__ = ["FrameFeeder"]


@dataclass
class FrameFeeder:
    """Feeds ``frames`` SensorFrames of ``robot_id``; ``extra[k]``: records sent right after frame k."""

    robot_id: int
    frames: int = 50
    extra: dict[int, list[Record]] = field(default_factory=dict)
    received: list[tuple[float, Record]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.bridge = open_link("mavlink:udpin:127.0.0.1:0", role="bridge")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def port_base(self) -> int:
        """``--port-base`` for the runtime: its default firmware link is then this bridge."""
        return self.bridge.local_address[1] - self.robot_id

    def commands(self) -> list[WheelCommand]:
        return [r for _, r in self.received if isinstance(r, WheelCommand)]

    def __enter__(self) -> "FrameFeeder":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.1)  # the runtime's last stop is on its way
        self._stop.set()
        self._thread.join(2.0)
        self.bridge.close()

    def _run(self) -> None:
        deadline = time.monotonic() + 10.0
        while self.bridge.peer is None and time.monotonic() < deadline and not self._stop.is_set():
            self._keep(self.bridge.recv(0.05))
        t, next_send = 0, time.monotonic()
        while not self._stop.is_set():
            if t < self.frames and time.monotonic() >= next_send:
                self.bridge.send(sensor_frame(t, self.robot_id))
                for record in self.extra.get(t, []):
                    self.bridge.send(record)
                t += 1
                next_send += CONTRACT_V1.tau_s
            self._keep(self.bridge.recv(0.02))

    def _keep(self, record: Record | None) -> None:
        if record is not None:
            self.received.append((time.monotonic(), record))

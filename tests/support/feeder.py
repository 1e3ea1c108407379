"""A scripted firmware for one ``swarm-runtime`` run: SensorFrames every tau, and optionally a neighbour.

:class:`FrameFeeder` opens a ``mavlink:udpin`` bridge link on loopback, waits for the
runtime's first heartbeat (its reply address), then sends robot ``robot_id``'s SensorFrames
once per tau (:func:`tests.support.records.sensor_frame`: a robot standing still), plus any
extra records the test scheduled after a given frame, and keeps everything the runtime sent.
With ``neighbour_link`` it also plays another robot on that link: after frame t it sends
``neighbour_states(t, frame)``.  ``signing_key_file`` signs both.  The runtime (in this
process or a real one) finds the firmware with ``--port-base`` :attr:`port_base`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.contract import CONTRACT_V1
from runtime.links import open_link
from runtime.messages import NeighbourState, Record, SensorFrame, WheelCommand
from tests.support.records import sensor_frame

__all__ = ["FrameFeeder"]


@dataclass
class FrameFeeder:
    """Feeds ``frames`` SensorFrames of ``robot_id``; ``extra[k]``: records sent right after frame k.

    ``neighbour_link`` / ``neighbour_id`` / ``neighbour_states``: the robot it also plays on the
    neighbour link (a :class:`~runtime.messages.NeighbourState` builder per frame).
    """

    robot_id: int
    frames: int = 50
    extra: dict[int, list[Record]] = field(default_factory=dict)
    neighbour_link: str | None = None
    neighbour_id: int = 5
    neighbour_states: Callable[[int, SensorFrame], list[NeighbourState]] | None = None
    signing_key_file: Path | None = None
    received: list[tuple[float, Record]] = field(default_factory=list)
    frames_sent: int = 0

    def __post_init__(self) -> None:
        options: dict[str, Any] = {"role": "bridge"}
        if self.signing_key_file is not None:
            options["signing_key_file"] = self.signing_key_file
        self.bridge = open_link("mavlink:udpin:127.0.0.1:0", **options)
        self.radio = None
        if self.neighbour_link is not None:
            options.update(role="neighbour", robot_id=self.neighbour_id)
            self.radio = open_link(self.neighbour_link, **options)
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
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.bridge.close()
        if self.radio is not None:
            self.radio.close()

    def wait_done(self, timeout_s: float) -> bool:
        """Wait until every frame was sent (True) or ``timeout_s`` passed."""
        end = time.monotonic() + timeout_s
        while self.frames_sent < self.frames and time.monotonic() < end:
            time.sleep(0.05)
        return self.frames_sent >= self.frames

    def _run(self) -> None:
        deadline = time.monotonic() + 30.0
        while self.bridge.peer is None and time.monotonic() < deadline and not self._stop.is_set():
            self._keep(self.bridge.recv(0.05))
        next_send = time.monotonic()
        while not self._stop.is_set():
            t = self.frames_sent
            if t < self.frames and time.monotonic() >= next_send:
                frame = sensor_frame(t, self.robot_id)
                self.bridge.send(frame)
                if self.radio is not None and self.neighbour_states is not None:
                    for state in self.neighbour_states(t, frame):
                        self.radio.send(state)
                for record in self.extra.get(t, []):
                    self.bridge.send(record)
                self.frames_sent = t + 1
                next_send += CONTRACT_V1.tau_s
            self._keep(self.bridge.recv(0.02))

    def _keep(self, record: Record | None) -> None:
        if record is not None:
            self.received.append((time.monotonic(), record))

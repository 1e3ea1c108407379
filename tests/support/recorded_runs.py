"""A robot's run recorded in this process, on a clock the test owns: what ``swarm-replay`` is checked against.

:func:`record_scripted_run` plays the firmware (and the radio) of robot :data:`ROBOT` on a
``memory:`` channel, in lockstep rounds or in real time with neighbour states arriving at
random moments and a stretch of firmware silence (the failsafe), and drives a
:class:`~runtime.loop.RobotRuntime` by hand the way its own loop would: every timer due
before a record arrives fires first, then the record is received through the recording
link (which writes it) and handled.  Nothing depends on the machine's speed, so the
recording and the commands sent are the same on every run.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.links import open_link
from runtime.loop import RobotRuntime, RuntimeConfig
from runtime.messages import Heartbeat, Record, Role, RobotStatus, WheelCommand
from runtime.recording import Recorder, RecordingLink
from tests.support.fakes import FakeClock
from tests.support.records import as_float32, neighbour_state_near, random_sensor_frame

__all__ = ["ROBOT", "NEIGHBOURS", "UNIX_EPOCH_S", "ScriptedRun", "record_scripted_run"]

ROBOT = 3
NEIGHBOURS = (1, 2, 5)
#: the recording's UNIX time at the fake clock's zero (timestamps of a plausible date)
UNIX_EPOCH_S = 1.8e9
TAU = CONTRACT_V1.tau_s


@dataclass(frozen=True)
class ScriptedRun:
    """What the recorded runtime sent its firmware (every WheelCommand, in order)."""

    commands: tuple[WheelCommand, ...]


def _events(lockstep: bool, ticks: int, rng: np.random.Generator) -> list[tuple[float, list[Record]]]:
    """(time, records the firmware side sends then) for the whole run, in time order."""
    events: list[tuple[float, list[Record]]] = []
    silent = range(ticks // 2, ticks // 2 + 4) if not lockstep else range(0)  # 0.8 s without frames: failsafe
    for t in range(ticks):
        if t in silent:
            continue
        start = 1.0 + t * TAU + (0.0 if lockstep else rng.uniform(0.0, 0.004))
        pose = as_float32((0.1 * np.sin(t / 5), 0.05 * t % 0.3, 0.1 * t))  # what every link carries exactly
        frame = random_sensor_frame(t, rng, pose=pose, robot=ROBOT)
        states = [neighbour_state_near(j, t, frame.time_s, frame, rng) for j in NEIGHBOURS if rng.random() < 0.8]
        if lockstep:
            marker = Heartbeat(ROBOT, t, Role.BRIDGE, RobotStatus.OK)
            events.append((start, [frame]))
            events.append((start + 0.003, [*states, marker]))
        else:
            events.append((start, [frame]))
            for state in states:  # the other robots act at their own phase: some states land before the tick
                events.append((start + rng.uniform(0.0, TAU), [state]))
    return sorted(events, key=lambda e: e[0])


def record_scripted_run(path: Path, policy: object, *, lockstep: bool, ticks: int = 40, seed: int = 0,
                        can_fd: bool = False) -> ScriptedRun:
    """Run robot :data:`ROBOT`'s runtime against a scripted firmware, recording its link into ``path``."""
    rng = np.random.default_rng(seed)
    clock = FakeClock(0.0)
    recorder = Recorder(path, can_fd=can_fd, clock=lambda: UNIX_EPOCH_S + clock())
    channel = f"memory:recorded-run-{uuid.uuid4().hex[:8]}"
    sent: list[WheelCommand] = []
    with open_link(channel, role="bridge") as firmware:
        link = RecordingLink(open_link(channel, robot_id=ROBOT, role="runtime"), recorder)
        runtime = RobotRuntime(RuntimeConfig(ROBOT, lockstep=lockstep, guard=None), policy, link, clock=clock)

        def timers_until(time_s: float) -> None:
            while runtime.next_deadline_s() <= time_s:
                clock.now_s = max(clock.now_s, runtime.next_deadline_s())
                runtime.poll(clock.now_s)

        try:
            runtime.poll(clock.now_s)  # the start-up heartbeat
            for time_s, records in _events(lockstep, ticks, rng):
                timers_until(time_s)
                clock.now_s = time_s
                firmware.send_many(records)
                for record in link.recv_all():
                    runtime.handle(record, clock.now_s)
            timers_until(clock.now_s + TAU)
        finally:
            runtime.close()
        sent = [r for r in firmware.recv_all() if isinstance(r, WheelCommand)]
    return ScriptedRun(tuple(sent))

"""Replaying a recording into a fresh runtime and comparing the commands (``swarm-replay``).

A recording of a robot's link (``--record`` on ``swarm-runtime`` or the bridge, or a tool's
log of the same traffic) holds what the runtime received -- its SensorFrames, the other
robots' NeighbourStates, the bridge's round markers -- and the WheelCommands it sent.
:func:`replay_robot` feeds the received records, in file order and at their recorded
times, into a new :class:`~runtime.loop.RobotRuntime` with the policy under test, steps it
by hand on a clock that follows the recording (no threads, no sockets: an in-process
``memory:`` link carries its commands out), and compares each recorded policy command
with the one the new runtime sends for the same frame ``seq``.

What is exact:

* **lockstep** recordings (``--lockstep``, detected from the round markers): the runtime
  acts on each marker with the states relayed before it and ages in whole ticks, so the
  same policy gives the same commands, bit for bit, whatever the recorded timing;
* **real-time** recordings: the runtime's timer runs on the recorded clock (ticks a quarter
  tau after each frame, the silence failsafe, neighbour ages from the recorded arrival
  times).  Exact for a runtime's own recording, except a record that arrived within the
  runtime's wake-up latency (well under a millisecond) of a tick; a bridge's recording
  stamps records when the bridge sent or received them, a little before or after the
  runtime did, so a state relayed within about a millisecond of a tick may fall on the other
  side of it.  Such a difference is reported like any other.

Compared are the *policy* commands (action >= 0, the first one for each frame ``seq``; a
real-time hold repeats it); stops (action -1: failsafe, exit) are not, and commands the new
runtime sends for frames the recording has none for (a recording cut short) are counted
apart.  The recorded run's safety-guard setting and lockstep timeout are not in the
recording: give the ones it ran with (the defaults are ``swarm-runtime``'s).
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, TextIO

from runtime.guard import GuardConfig
from runtime.loop import Policy, RobotRuntime, RuntimeConfig
from runtime.messages import Heartbeat, NeighbourState, Record, Role, SensorFrame, WheelCommand
from runtime.recording_reader import RecordedEntry, Recording

__all__ = ["ReplaySettings", "CommandDifference", "RobotReplay", "recorded_robots", "is_lockstep_recording",
           "replay_robot"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplaySettings:
    """How the new runtime runs: ``lockstep`` None = as the recording shows; the rest as ``swarm-runtime``'s options."""

    lockstep: bool | None = None
    lockstep_timeout_s: float = 1.0
    guard: GuardConfig | None = field(default_factory=GuardConfig)


@dataclass(frozen=True)
class CommandDifference:
    """The recorded and the replayed policy command for frame ``seq`` (None: that side sent none)."""

    seq: int
    recorded: WheelCommand | None
    replayed: WheelCommand | None


@dataclass(frozen=True)
class RobotReplay:
    """One robot's comparison: ``compared`` recorded commands, ``identical`` of them equal to the replayed ones."""

    robot_id: int
    lockstep: bool
    inputs: int  # records fed to the runtime
    compared: int
    identical: int
    differences: tuple[CommandDifference, ...]
    unmatched: int  # replayed commands for frames the recording has no command for

    @property
    def differing(self) -> int:
        return len(self.differences)


class _ReplayClock:
    """The runtime's monotonic clock during a replay: the recorded time of what happens now."""

    def __init__(self, start_s: float) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s


def recorded_robots(entries: Iterable[RecordedEntry]) -> list[int]:
    """Robots whose runtime's WheelCommands are in the recording (the ones that can be replayed)."""
    return sorted({e.record.robot_id for e in entries if isinstance(e.record, WheelCommand)})


def is_lockstep_recording(entries: Iterable[RecordedEntry], robot_id: int) -> bool:
    """Whether the bridge sent ``robot_id`` round markers: a BRIDGE Heartbeat carrying the seq of its latest frame."""
    latest: int | None = None
    for e in entries:
        r = e.record
        if isinstance(r, SensorFrame) and r.robot_id == robot_id:
            latest = r.seq
        elif isinstance(r, Heartbeat) and r.role is Role.BRIDGE and r.robot_id == robot_id and r.seq == latest:
            return True
    return False


def _is_input(record: Record, robot_id: int) -> bool:
    """What the robot's runtime received and acts on: its frames, others' states, its round markers.

    Its own sends are left out, and so are runtime Heartbeats: the recorded runtime's would
    look to the new one like another runtime speaking for its robot id.
    """
    if isinstance(record, SensorFrame):
        return record.robot_id == robot_id
    if isinstance(record, NeighbourState):
        return record.robot_id != robot_id
    if isinstance(record, Heartbeat):
        return record.role is Role.BRIDGE and record.robot_id == robot_id
    return False


def _policy_commands(commands: Iterable[WheelCommand]) -> dict[int, WheelCommand]:
    """The first policy command (action >= 0) for each frame seq."""
    out: dict[int, WheelCommand] = {}
    for cmd in commands:
        if cmd.action >= 0 and cmd.seq not in out:
            out[cmd.seq] = cmd
    return out


def replay_robot(recording: Recording, robot_id: int, policy: Policy, settings: ReplaySettings = ReplaySettings(),
                 *, tick_log: TextIO | None = None) -> RobotReplay:
    """Feed ``robot_id``'s received records into a fresh runtime with ``policy``; compare the commands."""
    from runtime.links import open_link

    entries = recording.entries
    lockstep = is_lockstep_recording(entries, robot_id) if settings.lockstep is None else settings.lockstep
    recorded = _policy_commands(e.record for e in entries
                                if isinstance(e.record, WheelCommand) and e.record.robot_id == robot_id)
    inputs = [e for e in entries if _is_input(e.record, robot_id)]
    clock = _ReplayClock(entries[0].time_s)
    channel = f"memory:replay-{uuid.uuid4().hex[:12]}"
    sent: list[WheelCommand] = []
    with open_link(channel, robot_id=robot_id, role="firmware") as firmware:
        config = RuntimeConfig(robot_id=robot_id, lockstep=lockstep, lockstep_timeout_s=settings.lockstep_timeout_s,
                               guard=settings.guard)
        runtime = RobotRuntime(config, policy, open_link(channel, robot_id=robot_id, role="runtime"),
                               tick_log=tick_log, clock=clock)

        def run_timers_until(time_s: float) -> None:
            while runtime.next_deadline_s() <= time_s:
                clock.now_s = max(clock.now_s, runtime.next_deadline_s())
                runtime.poll(clock.now_s)
                _collect(firmware, sent)

        try:
            for entry in inputs:
                run_timers_until(entry.time_s)
                clock.now_s = max(clock.now_s, entry.time_s)
                runtime.handle(entry.record, clock.now_s)
                _collect(firmware, sent)
            run_timers_until(entries[-1].time_s)  # the last frame's tick falls before the last recorded command
        finally:
            runtime.close()
        _collect(firmware, sent)
    replayed = _policy_commands(recording.quantise(cmd) for cmd in sent)
    differences = tuple(CommandDifference(seq, cmd, replayed.get(seq))
                        for seq, cmd in sorted(recorded.items()) if replayed.get(seq) != cmd)
    return RobotReplay(
        robot_id=robot_id, lockstep=lockstep, inputs=len(inputs), compared=len(recorded),
        identical=len(recorded) - len(differences), differences=differences,
        unmatched=sum(1 for seq in replayed if seq not in recorded),
    )


def _collect(firmware: Any, sent: list[WheelCommand]) -> None:
    for record in firmware.recv_all():
        if isinstance(record, WheelCommand):
            sent.append(record)

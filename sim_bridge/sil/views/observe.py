"""Watching a bridge run from outside its loop: one snapshot per tick, handed to observers.

The bridge calls :meth:`BridgeObservers.publish` once per tick (and once at tick 0, after
every robot joined) with what it already holds: the twin's :class:`~sim_bridge.world.env.TickSensing`,
every robot's firmware side, the tick's wheel commands and the D_T of the step.  Without an
observer that call returns at once.  With observers it builds one frozen :class:`TickSnapshot`
(references to the tick's read-only arrays, a tuple of commands, the per-robot events of the
tick) and hands it to each observer's ``observe``: an observer must return at once (the live
view swaps a reference, the MCAP recorder puts the snapshot on a queue); encoding, serving
and writing happen in the observer's own thread, so a slow browser or disk never holds the
bridge's pacing.

Per-robot events (:class:`RobotEvent`) are what changed in a robot's firmware side since the
previous tick, read from its public state (:class:`EventTracker`): a robot joined
(first heard, or heard again), went silent (lockstep: no answer within the answer timeout), was
stopped by the firmware watchdog (real time: no WheelCommand within the timeout) or drove again,
its runtime sent a failsafe stop (a command with action -1), the fault model failed it, its link
was cut, a second runtime spoke for its id.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.messages import RobotStatus, WheelCommand
from sim_bridge.sil.summary import EpisodeRecord

__all__ = ["BridgeObservers", "EventTracker", "RobotEvent", "TickObserver", "TickSnapshot", "EVENT_KINDS"]

log = logging.getLogger(__name__)

#: every kind of :class:`RobotEvent`, with what it means
EVENT_KINDS = {
    "joined": "the robot's runtime was heard (first time, or again after it went silent)",
    "silent": "lockstep: the runtime sent no answer within the answer timeout; the robot holds still",
    "watchdog_stop": "real time: no WheelCommand within the firmware timeout; the firmware stopped the wheels",
    "watchdog_clear": "real time: commands arrive again after a watchdog stop",
    "failsafe_stop": "the runtime sent a stop command (action -1): its failsafe or its exit",
    "failed": "the fault model failed the robot: it neither drives, sends nor hears",
    "link_cut": "the robot's firmware link was cut (fault injection): nothing passes either way",
    "duplicate_id": "a second runtime speaks for this robot id",
}


@dataclass(frozen=True)
class RobotEvent:
    """Something that happened to one robot at one tick (``kind``: a key of :data:`EVENT_KINDS`)."""

    tick: int
    robot_id: int
    kind: str
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"tick": self.tick, "robot_id": self.robot_id, "kind": self.kind, "detail": self.detail}


@dataclass(frozen=True, eq=False)
class TickSnapshot:
    """The world after one tick, as an observer sees it (arrays are read-only; robot ``k`` is id ``k + 1``).

    ``commands``: the WheelCommand that drove each robot this tick (None: none did, e.g. tick 0,
    a silent robot, a watchdog stop); ``link_up``: the robot's firmware runs and its link is
    intact; ``delivered`` [receiver, sender]: the radio's verdict for this tick's broadcasts.
    """

    tick: int
    time_s: float
    poses: np.ndarray
    alive: np.ndarray
    link_up: np.ndarray
    delivered: np.ndarray
    commands: tuple[WheelCommand | None, ...]
    statuses: tuple[str, ...]
    total_discrepancy: float
    collisions: int
    events: tuple[RobotEvent, ...]

    @property
    def n_robots(self) -> int:
        return int(self.poses.shape[0])

    @property
    def discrepancy_per_robot(self) -> float:
        return self.total_discrepancy / self.n_robots

    @property
    def answered(self) -> int:
        return sum(c is not None for c in self.commands)


class TickObserver(Protocol):
    """What :class:`BridgeObservers` hands snapshots to; ``observe`` must return at once."""

    def observe(self, snapshot: TickSnapshot) -> None: ...

    def finish(self, summary: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


@dataclass
class _RobotState:
    heard: bool = False
    ever_heard: bool = False
    timeouts: int = 0
    stopped_by_watchdog: bool = False
    alive: bool = True
    link_up: bool = True
    duplicates: int = 0
    stopping: bool = False


class EventTracker:
    """Per-robot events: what changed in each robot's firmware side (its public state) since the last tick."""

    def __init__(self, n_robots: int) -> None:
        self._state = [_RobotState() for _ in range(n_robots)]

    def update(self, tick: int, firmware: Sequence[Any], alive: np.ndarray, link_up: np.ndarray,
               commands: Sequence[WheelCommand | None]) -> tuple[RobotEvent, ...]:
        """The events of ``tick``; ``firmware``: each robot's :class:`~sim_bridge.sil.bridge.RobotSide`."""
        events: list[RobotEvent] = []
        for k, r in enumerate(firmware):
            s = self._state[k]
            rid = k + 1

            def emit(kind: str, detail: str = "") -> None:
                events.append(RobotEvent(tick, rid, kind, detail))

            went_silent = s.heard and not r.heard
            if r.heard and not s.heard:
                emit("joined", "heard again" if s.ever_heard else "first heard")
            elif went_silent:
                emit("silent", "no answer within the answer timeout")
            watchdog = r.status is RobotStatus.STOPPED_BY_TIMEOUT
            if r.timeouts > s.timeouts and not went_silent and watchdog:
                emit("watchdog_stop", "no WheelCommand within the firmware timeout")
            elif s.stopped_by_watchdog and not watchdog:
                emit("watchdog_clear", "commands again")
            if s.alive and not bool(alive[k]):
                emit("failed", "failed by the fault model")
            elif bool(alive[k]) and s.link_up and not bool(link_up[k]):
                emit("link_cut", "firmware link cut")
            duplicates = r.duplicates
            if duplicates > 0 and s.duplicates == 0:
                emit("duplicate_id", "two runtimes speak for this robot id")
            cmd = commands[k] if k < len(commands) else None
            stopping = cmd is not None and cmd.action == -1 and cmd.linear_mps == 0.0 and cmd.angular_radps == 0.0
            if stopping and not s.stopping:
                emit("failsafe_stop", "stop command from the runtime")
            s.ever_heard |= bool(r.heard)
            s.heard, s.timeouts, s.stopped_by_watchdog = bool(r.heard), int(r.timeouts), watchdog
            s.alive, s.link_up, s.duplicates = bool(alive[k]), bool(link_up[k]), duplicates
            if cmd is not None:
                s.stopping = stopping
        return tuple(events)


class BridgeObservers:
    """The observers of one bridge run (empty: :meth:`publish` costs one test)."""

    def __init__(self, contract: Contract = CONTRACT_V1) -> None:
        self.contract = contract
        self._observers: list[TickObserver] = []
        self._tracker: EventTracker | None = None

    def add(self, observer: TickObserver) -> TickObserver:
        self._observers.append(observer)
        return observer

    def __bool__(self) -> bool:
        return bool(self._observers)

    def publish(self, tick: int, sensing: Any, firmware: Sequence[Any], link_up: np.ndarray,
                commands: Sequence[WheelCommand | None], record: EpisodeRecord) -> None:
        """Hand every observer the snapshot of ``tick`` (see the module docstring).

        ``record``: the episode's :class:`~sim_bridge.sil.summary.EpisodeRecord` (D_T and
        collisions so far); ``commands``: what drove each robot in the step that ended ``tick``.
        """
        if not self._observers:
            return
        n = len(firmware)
        total = record.total_discrepancy[-1] if tick > 0 and record.total_discrepancy else (
            record.initial_discrepancy_per_robot * n)
        if self._tracker is None:
            self._tracker = EventTracker(n)
        link_up = np.array(link_up, dtype=bool)
        link_up.setflags(write=False)
        commands = tuple(commands) + (None,) * (n - len(commands))
        snapshot = TickSnapshot(
            tick=tick, time_s=tick * self.contract.tau_s, poses=sensing.poses, alive=sensing.alive, link_up=link_up,
            delivered=sensing.delivered, commands=commands, statuses=tuple(r.status.name for r in firmware),
            total_discrepancy=float(total), collisions=int(record.monitor.collisions),
            events=self._tracker.update(tick, firmware, sensing.alive, link_up, commands),
        )
        for observer in list(self._observers):
            try:
                observer.observe(snapshot)
            except Exception:  # an observer's defect must not stop the episode
                log.exception("observer %r failed; it gets no more ticks", observer)
                self._observers.remove(observer)

    def finish(self, summary: dict[str, Any]) -> None:
        """The run ended: tell every observer (the live view shows it; the MCAP file records it)."""
        for observer in self._observers:
            observer.finish(summary)

    def close(self, *, raise_errors: bool = True) -> None:
        """Close every observer (stop serving, flush and close files; idempotent).

        The first error is raised after all are closed (``raise_errors=False``: logged, for
        cleanup after another failure).
        """
        error: BaseException | None = None
        for observer in self._observers:
            try:
                observer.close()
            except Exception as exc:
                error = error or exc
                if not raise_errors:
                    log.error("closing %r failed: %s", observer, exc)
        self._observers = []
        if error is not None and raise_errors:
            raise error

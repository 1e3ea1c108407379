"""When a robot's runtime acts: the real-time timer or the lockstep round marker.

A :class:`~runtime.loop.RobotRuntime` holds one trigger, chosen at construction, and hands
it every accepted SensorFrame, every bridge heartbeat and every :meth:`poll`; the trigger
decides when to call back into the runtime (:class:`TickActions`) to act on a frame,
repeat the last command, or send stop.  Both triggers have the same interface
(:class:`Trigger`); ``docs/protocol.md`` sections 6 and 7 are the specification.

* :class:`RealtimeTrigger`: a monotonic timer every tau, its phase locked to the frames;
  a tick without a new frame repeats the last command; the silence failsafe (stop after
  2 tau without a frame, then every tau).  The NeighbourState goes out after the
  WheelCommand, so broadcasting never delays the wheels.
* :class:`LockstepTrigger`: NeighbourState(t) at once on SensorFrame(t), act on the
  bridge's round marker for t or after a timeout; no silence failsafe.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from runtime.messages import Heartbeat, SensorFrame
from runtime.neighbours import NeighbourTable

if TYPE_CHECKING:  # the loop imports this module; only the type is needed here
    from runtime.loop import RuntimeStats

__all__ = ["FrameArrival", "TickActions", "Trigger", "RealtimeTrigger", "LockstepTrigger", "forget_neighbours"]

#: Real time: a tick is placed this fraction of tau after the frame it is for.
PHASE_OFFSET_TAU = 0.25


@dataclass(frozen=True)
class FrameArrival:
    """A SensorFrame and the monotonic time (s) it was received."""

    frame: SensorFrame
    rx_s: float


@dataclass(frozen=True)
class TickActions:
    """What a trigger may make the runtime do (bound methods of the runtime).

    ``act(arrival, now_s, trigger=..., trigger_rx_s=...)``: one policy step on the frame,
    WheelCommand sent; ``trigger`` names the cause in the tick log and ``trigger_rx_s`` is
    when it fired (for ``response_ms``).  ``repeat_last_command(now_s, late_s)``: send the
    last WheelCommand again, if there is one.  ``send_stop(reason, now_s)``.
    ``broadcast_state(frame)``: send my NeighbourState for that frame.  ``restart_window()``:
    start a fresh observation window (the robot stood still; old steps are stale).
    """

    act: Callable[..., object]
    repeat_last_command: Callable[[float, float], None]
    send_stop: Callable[[str, float], object]
    broadcast_state: Callable[[SensorFrame], None]
    restart_window: Callable[[], None]


class Trigger(Protocol):
    """The interface both triggers share."""

    mode: str  # "realtime" or "lockstep", as in the tick log's start line

    @property
    def in_failsafe(self) -> bool: ...

    def next_deadline_s(self) -> float:
        """The next monotonic time at which :meth:`poll` has something to do (inf: none)."""

    def poll(self, now_s: float) -> None:
        """Fire what is due at ``now_s``."""

    def on_frame(self, arrival: FrameArrival) -> None:
        """A new SensorFrame was accepted (its seq is new)."""

    def on_bridge_heartbeat(self, heartbeat: Heartbeat, now_s: float, from_link: str) -> None:
        """A Heartbeat with role BRIDGE arrived on ``from_link`` (firmware/neighbour)."""

    def command_sent(self, frame: SensorFrame) -> None:
        """The WheelCommand answering ``frame`` is out."""

    def firmware_restarted(self) -> None:
        """The frame seq went back: nothing pending from before counts any more."""


class RealtimeTrigger:
    """Act every tau on the newest frame, phase-locked to the frames; stop when they fall silent.

    The timer locks its phase to the frames: the first tick after a frame (at start, after
    a failsafe) is a quarter tau after it, and after a frame that waited more than tau/2 for
    its tick the next tick is moved to a quarter tau after that frame's successor is due, so
    a frame is acted on within about tau/4.  A tick that ends after the next one was due, or
    one skipped because the loop stalled, is a deadline miss.  Before each step, neighbour
    states older than ``FORGET_AFTER_S`` (or more than a tick ahead) by the robot's clock are
    forgotten (:func:`forget_neighbours`).
    """

    mode = "realtime"

    def __init__(self, actions: TickActions, neighbours: NeighbourTable, stats: RuntimeStats,
                 log: logging.Logger, clock: Callable[[], float], *, tau_s: float,
                 failsafe_after_s: float, start_s: float) -> None:
        self._actions = actions
        self._neighbours = neighbours
        self._stats = stats
        self._log = log
        self._clock = clock
        self._tau = tau_s
        self._failsafe_after_s = failsafe_after_s
        self._unacted: FrameArrival | None = None  # the newest frame, until a tick acts on it
        self._silent_since_s = start_s  # the last frame's arrival (or start)
        self._next_tick_s = start_s + tau_s
        self._needs_phase = True  # align the timer to the next frame
        self._failsafe = False
        self._next_stop_s = math.inf

    @property
    def in_failsafe(self) -> bool:
        return self._failsafe

    def next_deadline_s(self) -> float:
        return min(self._next_tick_s, self._next_stop_s if self._failsafe else self._silence_deadline_s())

    def _silence_deadline_s(self) -> float:
        # the one expression for "2 tau after the last frame", so poll fires exactly at next_deadline_s
        return self._silent_since_s + self._failsafe_after_s

    def on_frame(self, arrival: FrameArrival) -> None:
        self._silent_since_s = arrival.rx_s
        if self._unacted is not None:
            self._stats.frames_skipped += 1
        self._unacted = arrival
        if self._failsafe:
            self._failsafe = False
            self._next_stop_s = math.inf
            self._log.info("SensorFrames are back (seq %d); leaving failsafe", arrival.frame.seq)
            self._actions.restart_window()
        if self._needs_phase:
            self._needs_phase = False
            self._next_tick_s = arrival.rx_s + PHASE_OFFSET_TAU * self._tau

    def on_bridge_heartbeat(self, heartbeat: Heartbeat, now_s: float, from_link: str) -> None:
        pass  # in real time a bridge heartbeat is only liveness

    def command_sent(self, frame: SensorFrame) -> None:
        self._actions.broadcast_state(frame)

    def firmware_restarted(self) -> None:
        pass  # the newest frame is the restarted firmware's: the next tick acts on it

    def poll(self, now_s: float) -> None:
        self._check_failsafe(now_s)
        if now_s >= self._next_tick_s:
            self._tick(now_s)

    def _tick(self, now: float) -> None:
        tau = self._tau
        scheduled = self._next_tick_s
        late_s = now - scheduled
        skipped = int(late_s // tau) if late_s >= tau else 0
        if skipped:
            self._stats.deadline_misses += skipped
            self._log.warning("loop stalled %.0f ms: %d tick(s) missed", late_s * 1000.0, skipped)
        slot = scheduled + skipped * tau
        self._next_tick_s = slot + tau
        arrival = self._unacted
        if arrival is not None:
            self._unacted = None
            forget_neighbours(self._neighbours, self._stats, arrival, now)
            self._actions.act(arrival, now, trigger="timer", trigger_rx_s=slot)
            if now - arrival.rx_s > 0.5 * tau:
                # lock the phase: act a quarter tau after the next frame is due, not up to tau later
                self._next_tick_s = min(self._next_tick_s, arrival.rx_s + tau + PHASE_OFFSET_TAU * tau)
                if self._next_tick_s <= now:
                    self._next_tick_s = now + tau
        elif not self._failsafe:
            self._actions.repeat_last_command(now, late_s)
        if self._clock() > slot + tau:
            self._stats.deadline_misses += 1

    def _check_failsafe(self, now: float) -> None:
        if not self._failsafe:
            if now >= self._silence_deadline_s():
                self._failsafe = True
                self._unacted = None
                self._needs_phase = True
                self._stats.failsafe_entries += 1
                self._log.warning("no SensorFrame for %.0f ms: failsafe stop", (now - self._silent_since_s) * 1000.0)
                self._actions.send_stop("failsafe", now)
                self._next_stop_s = now + self._tau
            return
        if now >= self._next_stop_s:
            self._actions.send_stop("failsafe", now)
            self._next_stop_s += self._tau
            if self._next_stop_s <= now:
                self._next_stop_s = now + self._tau


class LockstepTrigger:
    """Broadcast on SensorFrame(t); act on the bridge's round marker for t, or after ``timeout_s``.

    The marker is ``Heartbeat(role=BRIDGE, robot_id=me, seq=t)`` on the firmware link; any
    other bridge heartbeat is counted as unmatched.  A new frame before the marker abandons
    the pending tick.  No silence failsafe: the twin only moves when the bridge steps it, and
    a late stop carrying the current seq could overwrite the tick's command at the bridge.
    Before each step the ``neighbours`` table (when given) forgets as in real time, by the
    frame's own time (:func:`forget_neighbours`).
    """

    mode = "lockstep"

    def __init__(self, actions: TickActions, stats: RuntimeStats, log: logging.Logger, *,
                 robot_id: int, timeout_s: float, neighbours: NeighbourTable | None = None) -> None:
        self._actions = actions
        self._neighbours = neighbours
        self._stats = stats
        self._log = log
        self._robot_id = robot_id
        self._timeout_s = timeout_s
        self._pending: FrameArrival | None = None  # the frame waiting for its marker
        self._marker_deadline_s = math.inf

    @property
    def in_failsafe(self) -> bool:
        return False

    def next_deadline_s(self) -> float:
        return self._marker_deadline_s

    def on_frame(self, arrival: FrameArrival) -> None:
        if self._pending is not None:
            self._stats.lockstep_abandoned += 1
            self._log.warning("tick %d got no marker before tick %d began; skipped",
                              self._pending.frame.seq, arrival.frame.seq)
        self._pending = arrival
        self._marker_deadline_s = arrival.rx_s + self._timeout_s
        self._actions.broadcast_state(arrival.frame)  # the bridge's round waits for it

    def on_bridge_heartbeat(self, heartbeat: Heartbeat, now_s: float, from_link: str) -> None:
        pending = self._pending
        is_marker = (
            from_link == "firmware"
            and heartbeat.robot_id == self._robot_id
            and pending is not None
            and heartbeat.seq == pending.frame.seq
        )
        if not is_marker:
            self._stats.markers_unmatched += 1
            return
        self._stats.markers += 1
        self._act(now_s, trigger="marker", trigger_rx_s=now_s)

    def command_sent(self, frame: SensorFrame) -> None:
        pass  # the state went out when the frame arrived

    def firmware_restarted(self) -> None:
        self._pending = None
        self._marker_deadline_s = math.inf

    def poll(self, now_s: float) -> None:
        pending = self._pending
        if pending is not None and now_s >= self._marker_deadline_s:
            self._stats.lockstep_timeouts += 1
            self._log.warning("no round marker for tick %d within %.2f s; acting without it",
                              pending.frame.seq, self._timeout_s)
            self._act(now_s, trigger="timeout", trigger_rx_s=pending.rx_s + self._timeout_s)

    def _act(self, now_s: float, *, trigger: str, trigger_rx_s: float) -> None:
        pending = self._pending
        assert pending is not None
        self._pending = None
        self._marker_deadline_s = math.inf
        if self._neighbours is not None:
            forget_neighbours(self._neighbours, self._stats, pending, now_s)
        self._actions.act(pending, now_s, trigger=trigger, trigger_rx_s=trigger_rx_s)


def forget_neighbours(table: NeighbourTable, stats: RuntimeStats, arrival: FrameArrival, now_s: float) -> None:
    """Before acting on ``arrival`` at ``now_s``: forget what ``table`` holds too old or too far ahead, counted."""
    forgotten = table.forget_old(table.my_clock_s(arrival.frame.time_s, now_s - arrival.rx_s))
    stats.neighbour_states_expired += forgotten.expired
    stats.neighbour_states_future += forgotten.future

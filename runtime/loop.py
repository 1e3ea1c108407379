"""The per-robot control loop: SensorFrame in, policy, WheelCommand out (``swarm-runtime``).

One :class:`RobotRuntime` serves one robot.  It talks to the robot's firmware (in SIL: the
bridge) over the *firmware link* and to the other robots over the *neighbour link*; when no
neighbour link is given, NeighbourStates travel on the firmware link and the bridge relays
them (the SIL radio).  ``docs/protocol.md`` is the specification; in short:

Real-time mode (default).  A monotonic timer fires every tau (0.2 s).  At each tick the
runtime takes the latest SensorFrame; if it is new, it broadcasts its NeighbourState
(pose and readings of that frame, stamped with the frame's ``time_s``), builds the step
features with :func:`runtime.contract.build_step_features` from its own readings, its pose,
every neighbour state it holds with its age, and its previous action, pushes them into its
:class:`~runtime.contract.ObservationWindow`, acts with the ONNX policy and sends the
WheelCommand (``seq`` = the frame's seq).  A tick with no new frame repeats the last command
(so the firmware's 0.5 s watchdog is fed while data is merely late).  A tick that ends
after the next tick was due, or a tick skipped because the loop stalled, is a deadline miss.

Lockstep mode (``lockstep=True``, SIL only).  On SensorFrame(t) the runtime sends its
NeighbourState(t) at once; it acts when the bridge's round marker arrives (a
``Heartbeat(role=BRIDGE, robot_id=me, seq=t)`` on the firmware link), or after
``lockstep_timeout_s`` without one.  The WheelCommand carries seq t.

Neighbour states, both modes: the runtime keeps the newest state heard from each neighbour
(by ``time_s``, then ``seq``) and hands all of them, with their ages, to the contract's
feature function, which drops the stale ones (older than ``max_message_age_s``).  A lost
message therefore leaves the previous state in use, one tick older; the training
environment (:class:`sim_bridge.world.env.SwarmEnv`) applies the same rule, so lockstep SIL under
message loss equals the in-process run too.

Failsafes.  Real-time: no SensorFrame for more than 2 tau (also right after start) ->
a stop command (0 m/s, 0 rad/s, action -1) at once and every tau after it, until frames
return.  On exit (``request_stop``, SIGINT/SIGTERM through the CLI, ``max_ticks``) a stop is
sent before the links close.  A missing or stale neighbour is the contract's absent-
neighbour encoding.  Bad frames are counted by the links; records that make no sense here
(an old seq, a marker for another tick) are counted in :class:`RuntimeStats`; nothing a peer
sends can raise out of the loop.  A Heartbeat (role RUNTIME) goes out at 1 Hz on every link,
the first one at start, so a ``udpin`` peer learns where to reply.

Safety guard (on by default, ``RuntimeConfig.guard``; ``swarm-runtime --guard off``).  Between
the policy and the WheelCommand, :class:`runtime.guard.SafetyGuard` turns the action into stop
when no fresh neighbour has been within 1.5 m for 3 ticks, or when it would drive toward an
obstacle read closer than 2 cm; the same code runs in ``swarm-eval --guard on``.  Each override
is counted (``guard_isolated``, ``guard_obstacle``) and the tick log shows ``policy_action``
beside ``action``.  The window's "previous action" is the action sent.

Ages.  The age of a neighbour state is (my clock) - (its ``time_s``).  In lockstep, my clock
is the ``time_s`` of my SensorFrame(t) and the age is rounded to whole ticks
(``k * tau_s``), the twin's own arithmetic, so lockstep SIL builds bit-identical windows.
In real time, my clock is my latest frame's ``time_s`` plus the monotonic time elapsed since
it arrived (neighbours' frames arrive on their own phase; without the elapsed time a
neighbour heard after my frame would get a negative age and be dropped); ages in
``[-tau, 0)`` (clock jitter between robots) count as 0.

Departures from the protocol file's letter, deliberate: in lockstep the silence failsafe is
off (the twin only moves when the bridge steps it, and a late stop carrying the current
seq could overwrite the tick's command at the bridge); after a real-time failsafe the window
restarts with the contract's padding rule and previous action "stop" (the robot did stop,
and the old steps are stale); the real-time timer locks its phase to the frames (after a
frame that waited more than tau/2 for its tick, the next tick is moved to a quarter tau
after that frame's successor is due), so a frame is acted on within about tau/4.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TextIO

import numpy as np

from runtime.contract import CONTRACT_V1, Action, Contract, ObservationWindow, build_step_features, readings_from_distances
from runtime.errors import ConfigError, SwarmError
from runtime.guard import REASON_NAMES, REASON_NONE, GuardConfig, SafetyGuard
from runtime.links.base import Link, LinkClosedError, LinkError
from runtime.protocol import FAILSAFE_TAU, HEARTBEAT_PERIOD_S
from runtime.messages import (
    MAX_ROBOT_ID,
    Heartbeat,
    NeighbourState,
    Record,
    RobotStatus,
    Role,
    SensorFrame,
    WheelCommand,
)

__all__ = [
    "RuntimeConfig",
    "RobotRuntime",
    "RuntimeStats",
    "Policy",
]

#: How long a receive thread waits in one ``recv`` (bounds how late it notices a stop).
_RECV_SLICE_S = 0.25
#: Neighbour states older than this are forgotten (the contract drops them long before).
_FORGET_AFTER_S = 10.0


class Policy(Protocol):
    """What the loop needs from a policy (``runtime.policy.OnnxPolicy`` is one)."""

    def act(self, window: np.ndarray) -> int: ...


@dataclass(frozen=True)
class RuntimeConfig:
    """Settings of one robot's runtime.  Times in seconds; tau comes from the contract.

    ``lockstep_timeout_s``: in lockstep, act without the round marker this long after the
    SensorFrame (must exceed the bridge's own collection timeout, or robots act before
    their neighbours' states arrive).  ``max_ticks``: stop (sending stop) after this many
    policy steps; None = run until asked to stop.  ``guard``: the safety guard between the
    policy and the wheels (:mod:`runtime.guard`; on by default, None = off).
    """

    robot_id: int
    lockstep: bool = False
    lockstep_timeout_s: float = 1.0
    heartbeat_period_s: float = HEARTBEAT_PERIOD_S
    max_ticks: int | None = None
    contract: Contract = CONTRACT_V1
    guard: GuardConfig | None = field(default_factory=GuardConfig)

    def __post_init__(self) -> None:
        rid = self.robot_id
        if not isinstance(rid, int) or isinstance(rid, bool) or not 1 <= rid <= MAX_ROBOT_ID:
            raise ConfigError(f"robot id must be an integer in 1..{MAX_ROBOT_ID}; got {rid!r}")
        for name in ("lockstep_timeout_s", "heartbeat_period_s"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
                raise ConfigError(f"{name} must be a positive number of seconds; got {value!r}")
        if self.max_ticks is not None and (not isinstance(self.max_ticks, int) or self.max_ticks < 1):
            raise ConfigError(f"max_ticks must be a positive integer or None; got {self.max_ticks!r}")

    @property
    def tau_s(self) -> float:
        return self.contract.tau_s

    @property
    def failsafe_after_s(self) -> float:
        """Silence after which the real-time failsafe sends stop (2 tau = 0.4 s in contract v1)."""
        return FAILSAFE_TAU * self.contract.tau_s


@dataclass
class RuntimeStats:
    """Counters of one runtime; ``as_dict`` goes into every log line."""

    ticks: int = 0  # policy steps (WheelCommands from the policy)
    holds: int = 0  # real-time ticks without a new frame: last command repeated
    stops: int = 0  # stop commands sent (failsafe and exit)
    failsafe_entries: int = 0
    deadline_misses: int = 0
    frames: int = 0  # SensorFrames accepted
    frames_skipped: int = 0  # real time: a newer frame replaced one before it was used
    frames_old: int = 0  # duplicate seq (ignored)
    restarts: int = 0  # a frame seq went back: the firmware restarted; window reset
    neighbour_states: int = 0
    heartbeats: int = 0  # heartbeats heard (markers included)
    markers: int = 0  # lockstep round markers acted on
    markers_unmatched: int = 0  # bridge heartbeats that were no marker for the pending tick
    lockstep_timeouts: int = 0
    lockstep_abandoned: int = 0  # a new SensorFrame came before the marker of the previous one
    send_errors: int = 0
    receive_errors: int = 0
    guard_isolated: int = 0  # policy actions the safety guard turned into stop: no fresh neighbour
    guard_obstacle: int = 0  # ... a translation toward an obstacle closer than its distance
    latency_ms_max: float = 0.0
    latency_ms_sum: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["latency_ms_max"] = round(self.latency_ms_max, 4)
        out["latency_ms_sum"] = round(self.latency_ms_sum, 3)
        return out


@dataclass
class _Received:
    record: Record
    rx_s: float


@dataclass
class _Inputs:
    """What one policy step saw, for the tick log."""

    neighbours: list[dict[str, Any]] = field(default_factory=list)
    used: list[int] = field(default_factory=list)


class RobotRuntime:
    """The control loop of one robot (see the module docstring for the behaviour).

    Drive it with :meth:`run` (blocking; receive threads feed an inbox), or step it by hand
    without sockets: :meth:`handle` each received record, :meth:`poll` at the times
    :meth:`next_deadline_s` names.  ``clock`` is a monotonic clock in seconds; ``tick_log``
    a text stream that receives one JSON object per line (the CLI opens it line-buffered).
    """

    def __init__(
        self,
        config: RuntimeConfig,
        policy: Policy,
        firmware_link: Link,
        neighbour_link: Link | None = None,
        *,
        tick_log: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.contract = config.contract
        self.policy = policy
        self.firmware_link = firmware_link
        self.neighbour_link = neighbour_link
        self.tick_log = tick_log
        self.clock = clock
        self.stats = RuntimeStats()
        self.log = logging.getLogger(f"runtime.robot{config.robot_id}")
        self._tau = config.tau_s
        self._window = ObservationWindow(1, self.contract)
        self._guard = SafetyGuard(1, config.guard, self.contract) if config.guard is not None else None
        self._prev_action = Action.STOP
        self._latest: _Received | None = None
        self._unused = False  # real time: the latest frame has not been acted on
        self._pending: _Received | None = None  # lockstep: frame waiting for its marker
        self._marker_deadline_s = math.inf
        self._held: dict[int, _Received] = {}  # the newest state heard from each neighbour
        self._last_command: WheelCommand | None = None
        self._failsafe = False
        self._next_stop_s = math.inf
        self._needs_phase = True  # real time: align the timer to the next frame
        self._heartbeat_seq = 0
        now = clock()
        self._started_s = now
        self._silent_since_s = now  # last SensorFrame (or start)
        self._next_tick_s = now + self._tau
        self._next_heartbeat_s = now
        self._stopping = False
        self._closed = False
        self._inbox: queue.SimpleQueue[tuple[str, _Received] | None] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []

    # ---- public API ------------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self._stopping

    @property
    def in_failsafe(self) -> bool:
        return self._failsafe

    @property
    def previous_action(self) -> int:
        return self._prev_action

    @property
    def window(self) -> np.ndarray:
        """The current observation window ``[history_k, features]`` (a copy)."""
        return self._window.window[0]

    def request_stop(self) -> None:
        """Ask :meth:`run` to send stop, close the links and return.  Safe in a signal handler."""
        self._stopping = True
        self._inbox.put(None)  # SimpleQueue.put is reentrant: fine from a signal handler

    def handle(self, record: Record, now_s: float | None = None, *, from_link: str = "firmware") -> None:
        """Take one record received at monotonic time ``now_s`` from ``from_link`` (firmware/neighbour)."""
        now = self.clock() if now_s is None else now_s
        try:
            if isinstance(record, SensorFrame):
                self._on_frame(_Received(record, now))
            elif isinstance(record, NeighbourState):
                self._on_neighbour(_Received(record, now))
            elif isinstance(record, Heartbeat):
                self._on_heartbeat(record, now, from_link)
            # a WheelCommand heard back (e.g. on a shared bus) is not for us
        except (LinkClosedError, KeyboardInterrupt):
            raise
        except Exception:
            # nothing a peer sends may end the loop; this is a defect, so log it loudly
            self.stats.receive_errors += 1
            self.log.exception("error handling %s", type(record).__name__)

    def next_deadline_s(self) -> float:
        """The next monotonic time at which :meth:`poll` has something to do."""
        times = [self._next_heartbeat_s]
        if self.config.lockstep:
            times.append(self._marker_deadline_s)
        else:
            times.append(self._next_tick_s)
            times.append(self._next_stop_s if self._failsafe else self._silence_deadline_s())
        return min(times)

    def _silence_deadline_s(self) -> float:
        # the one expression for "2 tau after the last frame", so poll fires exactly at next_deadline_s
        return self._silent_since_s + self.config.failsafe_after_s

    def poll(self, now_s: float | None = None) -> None:
        """Fire every timer that is due at ``now_s``: heartbeat, tick, failsafe, lockstep timeout."""
        now = self.clock() if now_s is None else now_s
        if now >= self._next_heartbeat_s:
            self._send_heartbeat(now)
        if self.config.lockstep:
            if self._pending is not None and now >= self._marker_deadline_s:
                self.stats.lockstep_timeouts += 1
                self.log.warning("no round marker for tick %d within %.2f s; acting without it",
                                 self._pending.record.seq, self.config.lockstep_timeout_s)
                self._lockstep_step(now, trigger="timeout", trigger_rx_s=self._pending.rx_s + self.config.lockstep_timeout_s)
            return
        self._check_failsafe(now)
        if now >= self._next_tick_s:
            self._timer_tick(now)

    def step(self, frame: SensorFrame, neighbours: list[NeighbourState] | None = None, now_s: float | None = None) -> WheelCommand:
        """One policy step on ``frame`` with ``neighbours`` (default: the ones held), sending the command.

        The same function both modes use; exposed so a test or tool can step the runtime
        without sockets.  ``neighbours`` given here are taken as received at ``now_s``.
        """
        now = self.clock() if now_s is None else now_s
        received = _Received(frame, now)
        if neighbours is None:
            states = list(self._held.values())
        else:
            states = [_Received(s, now) for s in neighbours]
        return self._act(received, states, now, trigger="step", trigger_rx_s=now)

    def send_stop(self, reason: str, now_s: float | None = None) -> WheelCommand:
        """Send a stop command (action -1) carrying the latest frame's seq."""
        now = self.clock() if now_s is None else now_s
        seq = self._latest.record.seq if self._latest is not None else 0
        cmd = WheelCommand(self.config.robot_id, seq, 0.0, 0.0, -1)
        self._send(self.firmware_link, cmd)
        self.stats.stops += 1
        self._write_log({"event": "stop", "reason": reason, "frame_seq": seq}, now)
        return cmd

    def run(self) -> None:
        """Receive, act and keep time until :meth:`request_stop` or ``max_ticks``; then stop and close."""
        self._start_receivers()
        self._write_log(
            {
                "event": "start",
                "mode": "lockstep" if self.config.lockstep else "realtime",
                "tau_s": self._tau,
                "firmware_link": self.firmware_link.address,
                "neighbour_link": self.neighbour_link.address if self.neighbour_link is not None else None,
                "contract": self.contract.fingerprint(),
            },
            self.clock(),
        )
        try:
            while not self._stopping:
                self.poll(self.clock())
                if self._stopping:
                    break
                wait = max(0.0, self.next_deadline_s() - self.clock())
                try:
                    item = self._inbox.get(timeout=wait)
                except queue.Empty:
                    continue
                while item is not None:
                    name, received = item
                    self.handle(received.record, received.rx_s, from_link=name)
                    try:
                        item = self._inbox.get_nowait()
                    except queue.Empty:
                        break
        finally:
            self.close()

    def close(self) -> None:
        """Send stop (if a link is still open), write the exit line and close the links.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        now = self.clock()
        try:
            self.send_stop("exit", now)
        except Exception:  # the firmware's own 0.5 s watchdog covers a stop that could not go out
            self.log.warning("could not send the exit stop", exc_info=True)
        self._write_log({"event": "exit"}, self.clock())
        for link in (self.firmware_link, self.neighbour_link):
            if link is not None:
                link.close()
        for thread in self._threads:
            thread.join(timeout=2 * _RECV_SLICE_S + 1.0)
        self.log.info(
            "stopped after %d policy steps (%d holds, %d stops, %d deadline misses)",
            self.stats.ticks, self.stats.holds, self.stats.stops, self.stats.deadline_misses,
        )

    # ---- receiving -------------------------------------------------------------------------
    def _start_receivers(self) -> None:
        links = [("firmware", self.firmware_link)]
        if self.neighbour_link is not None:
            links.append(("neighbour", self.neighbour_link))
        for name, link in links:
            thread = threading.Thread(
                target=self._receive, args=(name, link), name=f"robot{self.config.robot_id}-{name}-rx", daemon=True
            )
            thread.start()
            self._threads.append(thread)

    def _receive(self, name: str, link: Link) -> None:
        reported = False
        while not self._stopping:
            try:
                record = link.recv(_RECV_SLICE_S)
            except LinkClosedError:
                return
            except LinkError as exc:
                self.stats.receive_errors += 1
                if not reported:
                    self.log.warning("%s link receive failed (retrying): %s", name, exc)
                    reported = True
                time.sleep(0.05)
                continue
            except Exception:
                self.stats.receive_errors += 1
                self.log.exception("%s link receive raised; continuing", name)
                time.sleep(0.05)
                continue
            if record is not None:
                reported = False
                self._inbox.put((name, _Received(record, self.clock())))

    def _on_frame(self, received: _Received) -> None:
        frame = received.record
        assert isinstance(frame, SensorFrame)
        if frame.robot_id != self.config.robot_id:
            return  # links deliver only our own robot's frames; a test link may not
        latest = self._latest
        if latest is not None:
            last_seq = latest.record.seq
            if frame.seq == last_seq:
                self.stats.frames_old += 1
                return
            if frame.seq < last_seq:
                self.stats.restarts += 1
                self.log.warning("frame seq went back from %d to %d: firmware restarted; window reset", last_seq, frame.seq)
                self._reset_episode(forget_neighbours=True)
        self.stats.frames += 1
        self._latest = received
        self._silent_since_s = received.rx_s
        if self.config.lockstep:
            if self._pending is not None:
                self.stats.lockstep_abandoned += 1
                self.log.warning("tick %d got no marker before tick %d began; skipped", self._pending.record.seq, frame.seq)
            self._pending = received
            self._marker_deadline_s = received.rx_s + self.config.lockstep_timeout_s
            self._broadcast_state(frame)
            return
        if self._unused:
            self.stats.frames_skipped += 1
        self._unused = True
        if self._failsafe:
            self._failsafe = False
            self._next_stop_s = math.inf
            self.log.info("SensorFrames are back (seq %d); leaving failsafe", frame.seq)
            self._reset_episode(forget_neighbours=False)
        if self._needs_phase:
            self._needs_phase = False
            self._next_tick_s = received.rx_s + self._phase_offset_s()

    def _on_neighbour(self, received: _Received) -> None:
        state = received.record
        assert isinstance(state, NeighbourState)
        if state.robot_id == self.config.robot_id:
            return  # our own state heard back
        self.stats.neighbour_states += 1
        old = self._held.get(state.robot_id)
        if old is None or (state.time_s, state.seq) >= (old.record.time_s, old.record.seq):
            self._held[state.robot_id] = received

    def _on_heartbeat(self, hb: Heartbeat, now: float, from_link: str) -> None:
        self.stats.heartbeats += 1
        if hb.role is not Role.BRIDGE or not self.config.lockstep:
            return  # in real time a bridge heartbeat is only liveness
        pending = self._pending
        is_marker = (
            from_link == "firmware"
            and hb.robot_id == self.config.robot_id
            and pending is not None
            and hb.seq == pending.record.seq
        )
        if not is_marker:
            self.stats.markers_unmatched += 1
            return
        self.stats.markers += 1
        self._lockstep_step(now, trigger="marker", trigger_rx_s=now)

    # ---- acting ----------------------------------------------------------------------------
    def _lockstep_step(self, now: float, *, trigger: str, trigger_rx_s: float) -> None:
        pending = self._pending
        assert pending is not None
        self._pending = None
        self._marker_deadline_s = math.inf
        states = list(self._held.values())
        self._act(pending, states, now, trigger=trigger, trigger_rx_s=trigger_rx_s)

    def _timer_tick(self, now: float) -> None:
        scheduled = self._next_tick_s
        late_s = now - scheduled
        skipped = int(late_s // self._tau) if late_s >= self._tau else 0
        if skipped:
            self.stats.deadline_misses += skipped
            self.log.warning("loop stalled %.0f ms: %d tick(s) missed", late_s * 1000.0, skipped)
        slot = scheduled + skipped * self._tau
        self._next_tick_s = slot + self._tau
        latest = self._latest
        if latest is not None and self._unused:
            self._unused = False
            self._forget_old(latest, now)
            self._act(latest, list(self._held.values()), now, trigger="timer", trigger_rx_s=slot)
            waited = now - latest.rx_s
            if waited > 0.5 * self._tau:
                # lock the phase: act a quarter tau after the next frame is due, not up to tau later
                self._next_tick_s = min(self._next_tick_s, latest.rx_s + self._tau + self._phase_offset_s())
                if self._next_tick_s <= now:
                    self._next_tick_s = now + self._tau
        elif not self._failsafe and self._last_command is not None:
            cmd = self._last_command
            self._send(self.firmware_link, cmd)
            self.stats.holds += 1
            self._write_log({"event": "hold", "frame_seq": cmd.seq, "action": cmd.action, "lateness_ms": _ms(late_s)}, now)
        if self.clock() > slot + self._tau:
            self.stats.deadline_misses += 1

    def _phase_offset_s(self) -> float:
        return 0.25 * self._tau

    def _check_failsafe(self, now: float) -> None:
        if not self._failsafe:
            if now >= self._silence_deadline_s():
                self._failsafe = True
                self._unused = False
                self._needs_phase = True
                self.stats.failsafe_entries += 1
                self.log.warning("no SensorFrame for %.0f ms: failsafe stop", (now - self._silent_since_s) * 1000.0)
                self.send_stop("failsafe", now)
                self._next_stop_s = now + self._tau
            return
        if now >= self._next_stop_s:
            self.send_stop("failsafe", now)
            self._next_stop_s += self._tau
            if self._next_stop_s <= now:
                self._next_stop_s = now + self._tau

    def _reset_episode(self, *, forget_neighbours: bool) -> None:
        """Start the window afresh (contract padding, previous action stop) and the guard's counter."""
        self._window.reset()
        if self._guard is not None:
            self._guard.reset()
        self._prev_action = Action.STOP
        self._last_command = None
        self._pending = None
        self._marker_deadline_s = math.inf
        if forget_neighbours:  # a restarted firmware may have a new time base
            self._held.clear()

    def _broadcast_state(self, frame: SensorFrame) -> None:
        if not frame.pose_valid:
            return  # a state without a pose would mislead the neighbours
        state = NeighbourState(self.config.robot_id, frame.seq, frame.time_s, frame.pose, frame.readings_m)
        self._send(self.neighbour_link or self.firmware_link, state)

    def _ages_s(self, frame: _Received, states: list[_Received], now: float) -> np.ndarray:
        times = np.array([s.record.time_s for s in states], dtype=np.float64)
        if self.config.lockstep:
            # whole ticks, computed as the twin does (latency_ticks * tau_s)
            return np.rint((frame.record.time_s - times) / self._tau) * self._tau
        my_clock = frame.record.time_s + (now - frame.rx_s)
        ages = my_clock - times
        return np.where((ages < 0.0) & (ages >= -self._tau), 0.0, ages)

    def _act(self, frame_rx: _Received, states: list[_Received], now: float, *, trigger: str, trigger_rx_s: float) -> WheelCommand:
        c = self.contract
        frame = frame_rx.record
        assert isinstance(frame, SensorFrame)
        t0 = time.perf_counter()
        if not self.config.lockstep:
            self._broadcast_state(frame)
        if not frame.pose_valid:
            states = []  # no pose: neighbour geometry is unknown, every neighbour is absent
        # message order = robot id order: the twin's order, so distance ties resolve alike
        states = sorted(states, key=lambda s: s.record.robot_id)
        m = len(states)
        # own and neighbour distances normalised in one call (the function is elementwise)
        readings = readings_from_distances(
            np.array([frame.readings_m, *(s.record.readings_m for s in states)], dtype=np.float64), c
        )
        own_pose = np.asarray(frame.pose, dtype=np.float64)[None]
        nb_pose = np.array([s.record.pose for s in states], dtype=np.float64).reshape(1, m, 3)
        ages = self._ages_s(frame_rx, states, now).reshape(1, m)
        step = build_step_features(
            readings[:1], own_pose, nb_pose, readings[1:].reshape(1, m, c.n_sensors), ages,
            np.array([self._prev_action], dtype=np.int64), c,
        )
        window = self._window.push(step)
        policy_action = int(self.policy.act(window[0]))
        if not 0 <= policy_action < c.n_actions:
            raise ConfigError(f"policy returned action {policy_action}; the contract has {c.n_actions} actions")
        action, reason = policy_action, REASON_NONE
        if self._guard is not None:
            guarded, reasons = self._guard.filter(step, np.array([policy_action], dtype=np.int64))
            action, reason = int(guarded[0]), int(reasons[0])
            if reason != REASON_NONE:
                self._count_guard(reason, policy_action)
        v, w = c.action_table[action]
        cmd = WheelCommand(self.config.robot_id, frame.seq, v, w, action)
        self._send(self.firmware_link, cmd)
        t1 = time.perf_counter()
        latency_ms = (t1 - t0) * 1000.0
        self._prev_action = action
        self._last_command = cmd
        st = self.stats
        st.ticks += 1
        st.latency_ms_sum += latency_ms
        st.latency_ms_max = max(st.latency_ms_max, latency_ms)
        if self.tick_log is not None:
            inputs = self._summarise(frame, states, ages[0])
            self._write_log(
                {
                    "event": "tick",
                    "tick": st.ticks - 1,
                    "trigger": trigger,
                    "frame_seq": frame.seq,
                    "frame_time_s": frame.time_s,
                    "frame_status": frame.status.name,
                    "pose_valid": frame.pose_valid,
                    "own_min_m": _finite_or_none(min(frame.readings_m)),
                    "neighbours": inputs.neighbours,
                    "neighbours_used": inputs.used,
                    "previous_action": int(np.argmax(step[0, -c.n_actions:])),
                    "action": action,
                    "policy_action": policy_action,
                    "guard": REASON_NAMES[reason],
                    "linear_mps": v,
                    "angular_radps": w,
                    "latency_ms": round(latency_ms, 4),
                    "response_ms": _ms(self.clock() - trigger_rx_s),
                },
                now,
            )
        if self.config.max_ticks is not None and st.ticks >= self.config.max_ticks:
            self.log.info("reached max_ticks=%d", self.config.max_ticks)
            self._stopping = True
        return cmd

    def _count_guard(self, reason: int, policy_action: int) -> None:
        name = REASON_NAMES[reason]
        total = self.stats.guard_isolated + self.stats.guard_obstacle
        if name == "isolated":
            self.stats.guard_isolated += 1
        else:
            self.stats.guard_obstacle += 1
        if total == 0 or (total + 1) % 100 == 0:
            self.log.warning("safety guard: %s, action %d replaced by stop (%d guard stops so far)", name, policy_action, total + 1)

    def _forget_old(self, frame_rx: _Received, now: float) -> None:
        my_clock = frame_rx.record.time_s + (now - frame_rx.rx_s)
        for rid in [r for r, s in self._held.items() if my_clock - s.record.time_s > _FORGET_AFTER_S]:
            del self._held[rid]

    def _summarise(self, frame: SensorFrame, states: list[_Received], ages: np.ndarray) -> _Inputs:
        """Which neighbours the contract used, for the log (its selection rule, read back)."""
        c = self.contract
        out = _Inputs()
        if not states:
            return out
        own = np.asarray(frame.pose, dtype=np.float32).astype(np.float64)
        poses = np.array([s.record.pose for s in states], dtype=np.float32).astype(np.float64)
        dist = np.hypot(poses[:, 0] - own[0], poses[:, 1] - own[1])
        with np.errstate(invalid="ignore"):
            fresh = np.isfinite(ages) & (ages >= 0.0) & (ages <= c.max_message_age_s)
        order = np.argsort(np.where(fresh, dist, np.inf), kind="stable")[: c.n_neighbours]
        out.used = [states[i].record.robot_id for i in order if fresh[i]]
        out.neighbours = [
            {"id": s.record.robot_id, "seq": s.record.seq, "age_s": round(float(a), 6), "fresh": bool(f), "distance_m": round(float(d), 4)}
            for s, a, f, d in zip(states, ages, fresh, dist)
        ]
        return out

    # ---- sending ---------------------------------------------------------------------------
    def _send(self, link: Link, record: Record) -> None:
        try:
            link.send(record)
        except LinkClosedError:
            if not self._closed:
                raise
        except SwarmError as exc:
            # e.g. a udpout peer not listening yet (ICMP port unreachable): keep going
            self.stats.send_errors += 1
            if self.stats.send_errors == 1 or self.stats.send_errors % 100 == 0:
                self.log.warning("send of %s on %s failed (%d so far): %s", type(record).__name__, link.address,
                                 self.stats.send_errors, exc)

    def _send_heartbeat(self, now: float) -> None:
        status = RobotStatus.STOPPED_BY_TIMEOUT if self._failsafe else RobotStatus.OK
        hb = Heartbeat(self.config.robot_id, self._heartbeat_seq, Role.RUNTIME, status)
        self._heartbeat_seq = (self._heartbeat_seq + 1) % (1 << 32)
        for link in (self.firmware_link, self.neighbour_link):
            if link is not None:
                self._send(link, hb)
        self._next_heartbeat_s += self.config.heartbeat_period_s
        if self._next_heartbeat_s <= now:
            self._next_heartbeat_s = now + self.config.heartbeat_period_s

    # ---- logging ---------------------------------------------------------------------------
    def _write_log(self, entry: dict[str, Any], now: float) -> None:
        if self.tick_log is None:
            return
        line = {"robot_id": self.config.robot_id, "t_s": round(now - self._started_s, 6), **entry}
        line["stats"] = self.stats.as_dict()
        line["links"] = {"firmware": self.firmware_link.stats.as_dict()}
        if self.neighbour_link is not None:
            line["links"]["neighbour"] = self.neighbour_link.stats.as_dict()
        try:
            # one write per line: a line-buffered file never holds half a record on SIGTERM
            self.tick_log.write(json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n")
        except (OSError, ValueError) as exc:
            self.log.error("tick log write failed (%s); logging to it stops", exc)
            self.tick_log = None


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)

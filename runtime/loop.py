"""The per-robot control loop: SensorFrame in, policy, WheelCommand out (``swarm-runtime``).

One :class:`RobotRuntime` serves one robot.  It talks to the robot's firmware (in SIL: the
bridge) over the *firmware link* and to the other robots over the *neighbour link*; without
a neighbour link, NeighbourStates travel on the firmware link and the bridge relays them.
``docs/protocol.md`` is the specification (modes, rates, failsafes, ages, the tick log); this
docstring only maps it onto the code.

Who does what:

* :class:`RobotRuntime` (here): receiving, frame bookkeeping (duplicates, firmware restarts),
  the policy step (:meth:`RobotRuntime._act`), heartbeats, stop, the tick log.
* a trigger (:mod:`runtime.triggers`), chosen at construction: *when* to act --
  :class:`~runtime.triggers.RealtimeTrigger` (timer, phase lock, hold, silence failsafe) or
  :class:`~runtime.triggers.LockstepTrigger` (round marker, timeout).
* :class:`~runtime.neighbours.NeighbourTable`: the newest state of each neighbour and its age.
* :func:`runtime.contract.build_robot_step`: the features, and which neighbours they use.
* :class:`runtime.guard.SafetyGuard`: may turn the policy's action into stop (or, with its
  fallback, into the task's rule's action while the guard's condition holds).

One tick in real time, SensorFrame bytes to WheelCommand bytes:

1. ``_Receivers._receive`` (a receive thread): the link decodes the bytes into a SensorFrame,
   queued with its arrival time; :meth:`RobotRuntime.run` takes it out and calls ``handle``.
2. ``RobotRuntime._on_frame``: a new seq is accepted and given to
   ``RealtimeTrigger.on_frame``, which keeps it as the frame to act on.
3. ``RealtimeTrigger._tick``, when :meth:`RobotRuntime.poll` finds the tick due.
4. ``RobotRuntime._act``: ``build_robot_step`` -> observation window -> policy -> guard ->
   WheelCommand;
5. ``RobotRuntime._send``: the link encodes the WheelCommand into bytes.  Only then does
   ``_act`` broadcast the NeighbourState (the trigger's ``command_sent``) and write the
   tick log line.

One tick in lockstep:

1. ``_Receivers._receive``, as above.
2. ``RobotRuntime._on_frame``: accepted, given to ``LockstepTrigger.on_frame``, which sends
   the NeighbourState at once (the bridge's round waits for it) and waits for the marker.
3. ``LockstepTrigger.on_bridge_heartbeat``: the round marker (received as in 1, handed on
   by ``handle``); or ``LockstepTrigger.poll`` after the timeout.
4. ``RobotRuntime._act``, 5. ``RobotRuntime._send``, as above (no broadcast after it).

Nothing a peer sends can raise out of :meth:`RobotRuntime.handle` (defects are logged and
counted in :class:`RuntimeStats`).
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

from runtime.contract import CONTRACT_V1, Action, Contract, ObservationWindow, RobotStep, build_robot_step, readings_from_distances
from runtime.errors import ConfigError, SwarmError
from runtime.guard import REASON_NAMES, REASON_NONE, GuardConfig, SafetyGuard
from runtime.identity import is_other_instance, new_instance
from runtime.links.base import Link, LinkClosedError, LinkError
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
from runtime.neighbours import Hearing, NeighbourTable
from runtime.protocol import FAILSAFE_TAU, HEARTBEAT_PERIOD_S
from runtime.triggers import FrameArrival, LockstepTrigger, RealtimeTrigger, TickActions, Trigger

__all__ = [
    "RuntimeConfig",
    "RobotRuntime",
    "RuntimeStats",
    "Policy",
]

#: How long a receive thread waits in one ``recv`` (bounds how late it notices a stop).
_RECV_SLICE_S = 0.25
#: Records a receive thread hands over at most per wake-up (a lockstep round of 100 robots is ~100).
_DRAIN_RECORDS = 128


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
    policy and the wheels (:mod:`runtime.guard`; on by default, None = off).  ``instance``:
    the nonce this runtime's Heartbeats carry (:mod:`runtime.identity`); None draws a fresh
    one, as every process start should.
    """

    robot_id: int
    lockstep: bool = False
    lockstep_timeout_s: float = 1.0
    heartbeat_period_s: float = HEARTBEAT_PERIOD_S
    max_ticks: int | None = None
    contract: Contract = CONTRACT_V1
    guard: GuardConfig | None = field(default_factory=GuardConfig)
    instance: int | None = None

    def __post_init__(self) -> None:
        rid = self.robot_id
        if not isinstance(rid, int) or isinstance(rid, bool) or not 1 <= rid <= MAX_ROBOT_ID:
            raise ConfigError(f"robot id must be an integer in 1..{MAX_ROBOT_ID}; got {rid!r}")
        inst = self.instance
        if inst is not None and (not isinstance(inst, int) or isinstance(inst, bool) or not 0 < inst < 1 << 32):
            raise ConfigError(f"instance must be None or an integer in 1..{(1 << 32) - 1}; got {inst!r}")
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
    neighbour_states_future: int = 0  # stamped more than a tick ahead of my clock: refused or forgotten
    neighbour_states_expired: int = 0  # held states forgotten for their age
    heartbeats: int = 0  # heartbeats heard (markers included)
    markers: int = 0  # lockstep round markers acted on
    markers_unmatched: int = 0  # bridge heartbeats that were no marker for the pending tick
    lockstep_timeouts: int = 0
    lockstep_abandoned: int = 0  # a new SensorFrame came before the marker of the previous one
    send_errors: int = 0
    receive_errors: int = 0
    guard_isolated: int = 0  # policy actions the safety guard turned into stop: no fresh neighbour
    guard_obstacle: int = 0  # ... a translation toward an obstacle closer than its distance
    guard_fallback: int = 0  # --guard fallback: ticks the task's rule drove instead of the policy
    latency_ms_max: float = 0.0
    latency_ms_sum: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["latency_ms_max"] = round(self.latency_ms_max, 4)
        out["latency_ms_sum"] = round(self.latency_ms_sum, 3)
        return out


class _TickLog:
    """The ``--log`` stream: one JSON object per line, each with the robot id, time, stats and link counters."""

    def __init__(self, stream: TextIO | None, robot_id: int, started_s: float, stats: RuntimeStats,
                 links: dict[str, Link], log: logging.Logger) -> None:
        self.stream = stream
        self._robot_id = robot_id
        self._started_s = started_s
        self._stats = stats
        self._links = links
        self._log = log

    def write_start(self, mode: str, tau_s: float, contract: Contract, now_s: float) -> None:
        """The first line: mode, tau, both links' addresses, the contract's fingerprint."""
        neighbour = self._links.get("neighbour")
        self.write({
            "event": "start", "mode": mode, "tau_s": tau_s, "firmware_link": self._links["firmware"].address,
            "neighbour_link": neighbour.address if neighbour is not None else None, "contract": contract.fingerprint(),
        }, now_s)

    def write(self, entry: dict[str, Any], now_s: float) -> None:
        if self.stream is None:
            return
        line = {"robot_id": self._robot_id, "t_s": round(now_s - self._started_s, 6), **entry}
        line["stats"] = self._stats.as_dict()
        line["links"] = {name: link.stats.as_dict() for name, link in self._links.items()}
        try:
            # one write per line: a line-buffered file never holds half a record on SIGTERM
            self.stream.write(json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n")
        except (OSError, ValueError) as exc:
            # a full disk must not stop the robot's loop (nor its stop): one warning, no more lines
            self._log.warning("tick log write failed (%s); the control loop goes on without it", exc)
            self.stream = None


class _Receivers:
    """One thread per link: receive records and queue them, with their arrival time, for :meth:`RobotRuntime.run`.

    The inbox holds ``(link name, records, rx_s)``: everything one wake-up of the thread found
    waiting (a datagram may hold many records: the bridge relays a round's states in few),
    in arrival order; ``None`` wakes the loop (a stop request).  One item per wake-up, not
    per record: each hand-over wakes the loop's thread, and on a machine running many
    runtimes every wake-up is a context switch.
    """

    def __init__(self, links: dict[str, Link], stats: RuntimeStats, log: logging.Logger,
                 clock: Callable[[], float], stopping: Callable[[], bool], robot_id: int) -> None:
        self.inbox: queue.SimpleQueue[tuple[str, list[Record], float] | None] = queue.SimpleQueue()
        self._links = links
        self._stats = stats
        self._log = log
        self._clock = clock
        self._stopping = stopping
        self._robot_id = robot_id
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        for name, link in self._links.items():
            thread = threading.Thread(target=self._receive, args=(name, link), name=f"robot{self._robot_id}-{name}-rx",
                                      daemon=True)
            thread.start()
            self._threads.append(thread)

    def join(self) -> None:
        """Wait for the threads to end (they do once the runtime is stopping or the links are closed)."""
        for thread in self._threads:
            thread.join(timeout=2 * _RECV_SLICE_S + 1.0)

    def _receive(self, name: str, link: Link) -> None:
        reported = False
        while not self._stopping():
            try:
                record = link.recv(_RECV_SLICE_S)
            except LinkClosedError:
                return
            except LinkError as exc:
                self._stats.receive_errors += 1
                if not reported:
                    self._log.warning("%s link receive failed (retrying): %s", name, exc)
                    reported = True
                time.sleep(0.05)
                continue
            except Exception:
                self._stats.receive_errors += 1
                self._log.exception("%s link receive raised; continuing", name)
                time.sleep(0.05)
                continue
            if record is not None:
                reported = False
                self.inbox.put((name, self._drain(link, record), self._clock()))

    @staticmethod
    def _drain(link: Link, first: Record) -> list[Record]:
        """``first`` and the records already waiting behind it (at most :data:`_DRAIN_RECORDS`: a flood must not starve the loop)."""
        records = [first]
        while len(records) < _DRAIN_RECORDS:
            try:
                record = link.recv(0.0)
            except Exception:  # noqa: BLE001 -- the next blocking recv meets it again and reports it
                break
            if record is None:
                break
            records.append(record)
        return records


class RobotRuntime:
    """The control loop of one robot (see the module docstring for the map, docs/protocol.md for the rules).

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
        self.clock = clock
        self.stats = RuntimeStats()
        self.log = logging.getLogger(f"runtime.robot{config.robot_id}")
        self._window = ObservationWindow(1, self.contract)
        self._guard = (SafetyGuard(1, config.guard, self.contract, task=getattr(policy, "task", None) or None)
                       if config.guard is not None else None)
        self._prev_action = Action.STOP
        self._latest: FrameArrival | None = None
        self._last_command: WheelCommand | None = None
        self._heartbeat_seq = 0
        self.instance = config.instance if config.instance is not None else new_instance()
        self.duplicate_of: int | None = None  # another runtime's instance heard with our robot id
        self.firmware_shut_down = False  # the firmware said SHUTDOWN: the loop ended for that reason
        now = clock()
        links = {"firmware": firmware_link, **({"neighbour": neighbour_link} if neighbour_link is not None else {})}
        self._tick_log = _TickLog(tick_log, config.robot_id, now, self.stats, links, self.log)
        self._next_heartbeat_s = now
        self._neighbours = NeighbourTable(config.robot_id, config.tau_s, whole_tick_ages=config.lockstep)
        actions = TickActions(self._act, self._repeat_last_command, self.send_stop, self._broadcast_state,
                              self._restart_window)
        self._trigger = _make_trigger(config, actions, self._neighbours, self.stats, self.log, clock, now)
        self._stopping = False
        self._closed = False
        self._receivers = _Receivers(links, self.stats, self.log, clock, lambda: self._stopping, config.robot_id)

    # ---- public API ------------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self._stopping

    @property
    def in_failsafe(self) -> bool:
        return self._trigger.in_failsafe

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
        self._receivers.inbox.put(None)  # SimpleQueue.put is reentrant: fine from a signal handler

    def handle(self, record: Record, now_s: float | None = None, *, from_link: str = "firmware") -> None:
        """Take one record received at monotonic time ``now_s`` from ``from_link`` (firmware/neighbour)."""
        now = self.clock() if now_s is None else now_s
        try:
            if isinstance(record, SensorFrame):
                self._on_frame(FrameArrival(record, now))
            elif isinstance(record, NeighbourState):
                _hear_neighbour(self._neighbours, self.stats, self.log, record, self._latest, now)
            elif isinstance(record, Heartbeat):
                self.stats.heartbeats += 1
                if record.role is Role.BRIDGE:
                    self._trigger.on_bridge_heartbeat(record, now, from_link)
                elif from_link == "firmware" and is_firmware_shutdown(record, self.config.robot_id):
                    self._on_firmware_shutdown(now)
                elif is_other_instance(record, self.config.robot_id, self.instance):
                    self._on_duplicate(record, now)
            # a WheelCommand heard back (e.g. on a shared bus) is not for us
        except (LinkClosedError, KeyboardInterrupt):
            raise
        except Exception:
            # nothing a peer sends may end the loop; this is a defect, so log it loudly
            self.stats.receive_errors += 1
            self.log.exception("error handling %s", type(record).__name__)

    def next_deadline_s(self) -> float:
        """The next monotonic time at which :meth:`poll` has something to do."""
        return min(self._next_heartbeat_s, self._trigger.next_deadline_s())

    def poll(self, now_s: float | None = None) -> None:
        """Fire every timer that is due at ``now_s``: heartbeat, then the trigger's (tick, failsafe, timeout)."""
        now = self.clock() if now_s is None else now_s
        if now >= self._next_heartbeat_s:
            self._send_heartbeat(now)
        self._trigger.poll(now)

    def step(self, frame: SensorFrame, neighbours: list[NeighbourState] | None = None, now_s: float | None = None) -> WheelCommand:
        """One policy step on ``frame`` with ``neighbours`` (default: the ones held), sending the command.

        The same function both modes use; exposed so a test or tool can step the runtime
        without sockets.  ``neighbours`` given here are taken as received at ``now_s``.
        """
        now = self.clock() if now_s is None else now_s
        return self._act(FrameArrival(frame, now), now, trigger="step", trigger_rx_s=now, neighbours=neighbours)

    def send_stop(self, reason: str, now_s: float | None = None) -> WheelCommand:
        """Send a stop command (action -1) carrying the latest frame's seq."""
        now = self.clock() if now_s is None else now_s
        seq = self._latest.frame.seq if self._latest is not None else 0
        cmd = WheelCommand(self.config.robot_id, seq, 0.0, 0.0, -1)
        self._send(self.firmware_link, cmd)
        self.stats.stops += 1
        self._tick_log.write({"event": "stop", "reason": reason, "frame_seq": seq}, now)
        return cmd

    def run(self) -> None:
        """Receive, act and keep time until :meth:`request_stop` or ``max_ticks``; then stop and close."""
        self._receivers.start()
        self._tick_log.write_start(self._trigger.mode, self.config.tau_s, self.contract, self.clock())
        try:
            while not self._stopping:
                self.poll(self.clock())
                if self._stopping:
                    break
                wait = max(0.0, self.next_deadline_s() - self.clock())
                try:
                    item = self._receivers.inbox.get(timeout=wait)
                except queue.Empty:
                    continue
                while item is not None:
                    name, records, rx_s = item
                    for record in records:
                        self.handle(record, rx_s, from_link=name)
                    try:
                        item = self._receivers.inbox.get_nowait()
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
        self._tick_log.write({"event": "exit"}, self.clock())
        for link in (self.firmware_link, self.neighbour_link):
            if link is not None:
                link.close()
        self._receivers.join()
        self.log.info(
            "stopped after %d policy steps (%d holds, %d stops, %d deadline misses)",
            self.stats.ticks, self.stats.holds, self.stats.stops, self.stats.deadline_misses,
        )

    # ---- receiving -------------------------------------------------------------------------
    def _on_frame(self, arrival: FrameArrival) -> None:
        frame = arrival.frame
        if frame.robot_id != self.config.robot_id:
            return  # links deliver only our own robot's frames; a test link may not
        if self._latest is not None:
            last_seq = self._latest.frame.seq
            if frame.seq == last_seq:
                self.stats.frames_old += 1
                return
            if frame.seq < last_seq:
                self.stats.restarts += 1
                self.log.warning("frame seq went back from %d to %d: firmware restarted; window reset", last_seq, frame.seq)
                self._restart_window()
                self._neighbours.clear()  # a restarted firmware may have a new time base
                self._trigger.firmware_restarted()
        self.stats.frames += 1
        self._latest = arrival
        self._trigger.on_frame(arrival)

    def _on_firmware_shutdown(self, now: float) -> None:
        """My firmware goes away (SIL: the episode is over): end the loop as a clean stop does (the CLI exits 0)."""
        if not self.firmware_shut_down:
            self.firmware_shut_down = True
            self.log.info("robot %d: the firmware shuts down (SIL: the episode is over); stopping", self.config.robot_id)
            self._tick_log.write({"event": "firmware_shutdown"}, now)
            self.request_stop()

    def _on_duplicate(self, heartbeat: Heartbeat, now: float) -> None:
        """Another runtime speaks for our robot id: stop the robot and end the loop (the CLI exits with code 3)."""
        if self.duplicate_of is not None:
            return
        self.duplicate_of = heartbeat.instance
        self.log.error("robot id %d is also used by another runtime (instance %08x; this one is %08x): "
                       "stopping the robot and exiting", self.config.robot_id, heartbeat.instance, self.instance)
        self.send_stop("duplicate_id", now)
        self.request_stop()

    # ---- acting ----------------------------------------------------------------------------
    def _restart_window(self) -> None:
        """Start the window afresh (contract padding, previous action stop) and the guard's counter."""
        self._window.reset()
        if self._guard is not None:
            self._guard.reset()
        self._prev_action = Action.STOP
        self._last_command = None

    def _act(self, arrival: FrameArrival, now: float, *, trigger: str, trigger_rx_s: float,
             neighbours: list[NeighbourState] | None = None) -> WheelCommand:
        """One policy step on ``arrival``'s frame: features, window, policy, guard, WheelCommand, then ``command_sent``."""
        c = self.contract
        frame = arrival.frame
        t0 = time.perf_counter()
        if not frame.pose_valid:
            states: list[NeighbourState] = []  # no pose: neighbour geometry is unknown, every neighbour is absent
        elif neighbours is None:
            states = self._neighbours.held()
        else:
            states = sorted(neighbours, key=lambda s: s.robot_id)  # robot id order, as held() gives them
        ages = self._neighbours.ages_s(states, frame.time_s, now - arrival.rx_s)
        # own and neighbour distances normalised in one call (the function is elementwise)
        readings = readings_from_distances(np.array([frame.readings_m, *(s.readings_m for s in states)], dtype=np.float64), c)
        nb_poses = np.array([s.pose for s in states], dtype=np.float64).reshape(len(states), 3)
        step = build_robot_step(readings[0], frame.pose, nb_poses, readings[1:], ages, self._prev_action, c)
        features = step.features[None]
        window = self._window.push(features)
        policy_action = int(self.policy.act(window[0]))
        if not 0 <= policy_action < c.n_actions:
            raise ConfigError(f"policy returned action {policy_action}; the contract has {c.n_actions} actions")
        action, reason = policy_action, REASON_NONE
        if self._guard is not None:
            guarded, reasons = self._guard.filter(features, np.array([policy_action], dtype=np.int64), window)
            action, reason = int(guarded[0]), int(reasons[0])
            if reason != REASON_NONE:
                _count_guard(self.stats, self.log, reason, policy_action, action, fallback=self._guard.fallback)
        v, w = c.action_table[action]
        cmd = WheelCommand(self.config.robot_id, frame.seq, v, w, action)
        self._send(self.firmware_link, cmd)
        sent_s = self.clock()
        latency_ms = (time.perf_counter() - t0) * 1000.0
        self._trigger.command_sent(frame)
        self._prev_action = action
        self._last_command = cmd
        st = self.stats
        st.ticks += 1
        st.latency_ms_sum += latency_ms
        st.latency_ms_max = max(st.latency_ms_max, latency_ms)
        if self._tick_log.stream is not None:
            seen = _tick_inputs(frame, states, ages, step, c)
            self._tick_log.write({
                "event": "tick", "tick": st.ticks - 1, "trigger": trigger, **seen, "action": action,
                "policy_action": policy_action, "guard": REASON_NAMES[reason], "linear_mps": v, "angular_radps": w,
                "latency_ms": round(latency_ms, 4), "response_ms": _ms(sent_s - trigger_rx_s),
            }, now)
        if self.config.max_ticks is not None and st.ticks >= self.config.max_ticks:
            self.log.info("reached max_ticks=%d", self.config.max_ticks)
            self._stopping = True
        return cmd

    # ---- sending ---------------------------------------------------------------------------
    def _repeat_last_command(self, now: float, late_s: float) -> None:
        """A tick without a new frame: the last WheelCommand again, so the firmware watchdog stays fed."""
        cmd = self._last_command
        if cmd is None:
            return
        self._send(self.firmware_link, cmd)
        self.stats.holds += 1
        self._tick_log.write({"event": "hold", "frame_seq": cmd.seq, "action": cmd.action, "lateness_ms": _ms(late_s)}, now)

    def _broadcast_state(self, frame: SensorFrame) -> None:
        if not frame.pose_valid:
            return  # a state without a pose would mislead the neighbours
        state = NeighbourState(self.config.robot_id, frame.seq, frame.time_s, frame.pose, frame.readings_m)
        self._send(self.neighbour_link or self.firmware_link, state)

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
        status = RobotStatus.STOPPED_BY_TIMEOUT if self._trigger.in_failsafe else RobotStatus.OK
        hb = Heartbeat(self.config.robot_id, self._heartbeat_seq, Role.RUNTIME, status, self.instance)
        self._heartbeat_seq = (self._heartbeat_seq + 1) % (1 << 32)
        for link in (self.firmware_link, self.neighbour_link):
            if link is not None:
                self._send(link, hb)
        self._next_heartbeat_s += self.config.heartbeat_period_s
        if self._next_heartbeat_s <= now:
            self._next_heartbeat_s = now + self.config.heartbeat_period_s


def is_firmware_shutdown(heartbeat: Heartbeat, robot_id: int) -> bool:
    """Whether ``heartbeat`` is robot ``robot_id``'s firmware saying it goes away for good (docs/protocol.md 6)."""
    return heartbeat.role is Role.FIRMWARE and heartbeat.status is RobotStatus.SHUTDOWN and heartbeat.robot_id == robot_id


def _make_trigger(config: RuntimeConfig, actions: TickActions, neighbours: NeighbourTable, stats: RuntimeStats,
                  log: logging.Logger, clock: Callable[[], float], start_s: float) -> Trigger:
    """The mode's trigger.  With the neighbour table's age rule, the only place the loop reads ``config.lockstep``."""
    if config.lockstep:
        return LockstepTrigger(actions, stats, log, robot_id=config.robot_id, timeout_s=config.lockstep_timeout_s,
                               neighbours=neighbours)
    return RealtimeTrigger(actions, neighbours, stats, log, clock, tau_s=config.tau_s,
                           failsafe_after_s=config.failsafe_after_s, start_s=start_s)


def _hear_neighbour(table: NeighbourTable, stats: RuntimeStats, log: logging.Logger, state: NeighbourState,
                    latest: FrameArrival | None, now_s: float) -> None:
    """Give ``state`` to the table, judged by my clock from my ``latest`` frame (none yet: not judged); count it."""
    clock = None if latest is None else table.my_clock_s(latest.frame.time_s, now_s - latest.rx_s)
    heard = table.hear(state, clock)
    if heard is Hearing.HEARD:
        stats.neighbour_states += 1
    elif heard is Hearing.FUTURE:
        stats.neighbour_states_future += 1
        if stats.neighbour_states_future == 1 or stats.neighbour_states_future % 100 == 0:
            assert clock is not None
            log.warning("NeighbourState of robot %d stamped %.3f s ahead of my clock refused (%d so far)",
                        state.robot_id, state.time_s - clock, stats.neighbour_states_future)


def _tick_inputs(frame: SensorFrame, states: list[NeighbourState], ages_s: np.ndarray, step: RobotStep,
                 contract: Contract) -> dict[str, Any]:
    """The tick log's account of what one policy step saw: the frame, every candidate neighbour, the ones used."""
    return {
        "frame_seq": frame.seq,
        "frame_time_s": frame.time_s,
        "frame_status": frame.status.name,
        "pose_valid": frame.pose_valid,
        "own_min_m": _finite_or_none(min(frame.readings_m)),
        "neighbours": [
            {"id": s.robot_id, "seq": s.seq, "age_s": round(float(a), 6), "fresh": f, "distance_m": round(d, 4)}
            for s, a, f, d in zip(states, ages_s, step.fresh, step.distances_m)
        ],
        "neighbours_used": [states[i].robot_id for i in step.chosen],
        "previous_action": int(np.argmax(step.features[-contract.n_actions:])),
    }


def _count_guard(stats: RuntimeStats, log: logging.Logger, reason: int, policy_action: int, action: int, *,
                 fallback: bool = False) -> None:
    """Count a guard override (or a tick the fallback's rule drove); warn on the first and every 100th."""
    name = REASON_NAMES[reason]
    if fallback:
        stats.guard_fallback += 1
        if stats.guard_fallback == 1 or stats.guard_fallback % 100 == 0:
            log.warning("safety guard: %s, the task's rule drives (action %d instead of %d; %d fallback ticks so far)",
                        name, action, policy_action, stats.guard_fallback)
        return
    total = stats.guard_isolated + stats.guard_obstacle
    if name == "isolated":
        stats.guard_isolated += 1
    else:
        stats.guard_obstacle += 1
    if total == 0 or (total + 1) % 100 == 0:
        log.warning("safety guard: %s, action %d replaced by stop (%d guard stops so far)", name, policy_action, total + 1)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)

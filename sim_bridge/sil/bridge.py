"""The SIL bridge: the twin, the clock and the radio, with every robot's firmware side as a strategy.

The bridge owns a :class:`~sim_bridge.world.env.SwarmEnv` (the same world code path training
uses, so sensing, faults, discrepancy and collisions agree) and paces one episode; how it
reaches robot ``k``'s firmware (twin robot ``k - 1``) is its :class:`FirmwareSide`, chosen once:

* :class:`~sim_bridge.sil.emulated.EmulatedSide` -- the bridge plays every robot's firmware
  (:class:`~sim_bridge.sil.firmware.FirmwareEmulator`) on the robot's own link;
* :class:`~sim_bridge.sil.fitl.side.PhysicsPortSide` -- firmware in the loop: firmware
  processes (the reference C firmware) get their robots' physics, and on MAVLink the radio,
  over the physics port and talk to the runtimes themselves.

What every side shares is here: the join, the lockstep rounds and the real-time clock, the
step (:class:`~sim_bridge.sil.firmware.CommandSnap` turns a command into the action-table row
it encodes), cut links, the :class:`~sim_bridge.sil.radio.Radio` (the fault model's loss, range
and latency), the :class:`~sim_bridge.sil.summary.EpisodeRecord` (shared with ``swarm-eval``),
the observers (:mod:`sim_bridge.sil.views`) and the summary.

Lockstep (deterministic, faster than real time), tick ``t``: SensorFrame(t) to every live
robot; wait for every expected robot's NeighbourState(t); relay the deliveries of tick ``t``
and, last in each robot's batch, the round marker ``Heartbeat(seq=t, role=BRIDGE)``; wait for
every expected WheelCommand(t); step.  A robot that misses ``answer_timeout_s`` holds still and
is not waited for until heard again (a killed runtime costs one timeout; a restarted one
rejoins).  Under the ``none`` fault profile the run equals the in-process
:func:`training.evaluate.run_test` tick for tick.  Real time: the twin steps every tau of the
monotonic clock with each robot's latest command; the firmware's watchdog stops a robot at the
exact moment inside the tick; overrunning ticks are counted.  ``docs/protocol.md`` (sections 6
and 7) is the specification of both modes.

A robot is *live* at a tick when the fault model lets it work and its link is not cut: only
live robots send, hear and count as offered a neighbour's state, whatever the side.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.messages import NeighbourState, Record, RobotStatus, WheelCommand
from sim_bridge.sil.config import BridgeConfig, LinkPlan, link_plan
from sim_bridge.sil.firmware import CommandSnap
from sim_bridge.sil.layout_claim import LayoutClaim
from sim_bridge.sil.radio import Radio
from sim_bridge.sil.summary import EpisodeRecord, TickReport, write_summary
from sim_bridge.sil.views.observe import BridgeObservers
from sim_bridge.world.env import SwarmEnv
from sim_bridge.world.faults import FaultProfile

__all__ = ["Bridge", "BridgeConfig", "FirmwareSide", "LinkPlan", "RobotSide", "TickReport", "link_plan",
           "write_summary"]

log = logging.getLogger(__name__)

OnTick = Callable[[TickReport], None] | None
#: one robot's wheels for a tick: the command they followed (None: none) and for what fraction of it
WheelInput = tuple[WheelCommand | None, float]


class RobotSide(Protocol):
    """One robot's firmware as the bridge and its observers see it (robot ``robot_id``)."""

    robot_id: int
    timeouts: int  # watchdog stops (real time) / silences (lockstep)

    @property
    def heard(self) -> bool: ...  # its runtime was heard (joined)

    @property
    def status(self) -> RobotStatus: ...

    @property
    def duplicates(self) -> int: ...  # heartbeats of a second runtime speaking for its id


class FirmwareSide(Protocol):
    """How the bridge reaches every robot's firmware (see the module docstring).

    ``open`` gets the bridge once its twin is reset; from then on the side hands what it hears
    to its robots and to :meth:`Bridge.route` (the radio).  Lockstep (``lockstep`` True) needs
    robots with the round's state: ``begin_round``, ``expected``, ``state_seq``, ``command``,
    ``give_up``, ``missed``, ``marker`` (:class:`~sim_bridge.sil.firmware.FirmwareEmulator`).
    """

    name: str  # the summary's "firmware"
    lockstep: bool

    @property
    def robots(self) -> Sequence[Any]: ...  # RobotSide, robot k + 1 at index k

    def open(self, bridge: "Bridge") -> None: ...

    def pump(self, timeout_s: float) -> None: ...  # wait up to timeout_s for traffic; handle it

    def send_frames(self, tick: int, sensing: Any, live: np.ndarray, cut: np.ndarray) -> None: ...

    def send_heartbeats(self, seq: int, live: np.ndarray) -> None: ...

    def send_relays(self, k: int, records: Sequence[Record]) -> bool: ...  # the radio's deliveries to robot k

    def wheel_inputs(self, tick_start_s: float, tau_s: float) -> list[WheelInput]: ...  # real time

    def close(self, started: bool, cut: np.ndarray) -> None: ...  # started: tell every firmware it is over

    def summary(self) -> dict[str, Any]: ...  # the side's figures, "robots" included


class Bridge:
    """The bridge for one episode; use as a context manager, then :meth:`run`.

    ``side`` defaults to the emulated firmware.  ``open()`` (called by ``__enter__``) builds
    the environment, resets it with the episode seed and opens the side: a port in use or an
    interface the machine lacks raises :class:`~runtime.links.LinkError` there, before
    anything runs.
    """

    def __init__(self, config: BridgeConfig, contract: Contract = CONTRACT_V1,
                 side: FirmwareSide | None = None) -> None:
        if side is None:
            from sim_bridge.sil.emulated import EmulatedSide

            side = EmulatedSide()
        if config.lockstep and not side.lockstep:
            raise ConfigError(f"--firmware {side.name} runs in real time: the firmware keeps its own clock "
                              "(drop --lockstep)")
        self.config = config
        self.contract = contract
        self.side = side
        self.plan = config.plan
        self.env: SwarmEnv | None = None
        self.radio = Radio(config.n_robots, config.faults.max_latency_ticks, side.send_relays)
        self.observers = BridgeObservers(contract)  # live view, MCAP recording, ground stations
        self.started = False  # tick 0 began (every robot joined or the join timed out)
        self._snap = CommandSnap(contract)
        self._record = EpisodeRecord(contract, config.settle_ticks, config.settle_distance_m)
        self._stop = threading.Event()
        self._cut_at = {robot_id - 1: tick for robot_id, tick in config.cut_links}
        self._tick = 0
        self._overruns = 0
        self._wall_s = self._join_s = 0.0
        self._end_reason: str | None = None
        self._heartbeat_seq = 0
        self._claim: LayoutClaim | None = None  # the layout's ports, held while open (sim_bridge.sil.layout_claim)

    # ---- lifetime ------------------------------------------------------------------------------
    def open(self) -> "Bridge":
        cfg = self.config
        self._claim = LayoutClaim(self.plan, cfg.n_robots)  # no other run on these ports, or a one-line refusal
        try:
            self.env = SwarmEnv(cfg.env_config(), self.contract)
            self.env.reset(seed=cfg.env_seed)
            self.side.open(self)
        except BaseException:
            self.close()
            raise
        log.info("bridge open: %s, %d robots, %s firmware, %s, faults %s", cfg.task, cfg.n_robots, self.side.name,
                 self.plan.describe(), cfg.faults.name)
        return self

    def close(self) -> None:
        """Close the observers (errors logged: :meth:`BridgeObservers.close` raises them first), the side, the twin."""
        self.observers.close(raise_errors=False)
        if self.env is not None:  # the episode is over: each firmware (and runtime) stops (docs/protocol.md 6)
            self.side.close(self.started, self.cut(self._tick))
            with contextlib.suppress(Exception):
                self.env.close()
            self.env = None
        if self._claim is not None:
            self._claim.close()
            self._claim = None

    def __enter__(self) -> "Bridge":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop(self) -> None:
        """Ask a running :meth:`run` to end after the current tick (thread- and signal-safe)."""
        self._stop.set()

    @property
    def tick(self) -> int:
        return self._tick

    @property
    def fault_profile(self) -> FaultProfile:
        return self.config.faults

    @property
    def sensing(self) -> Any:
        assert self.env is not None
        return self.env.sensing

    def cut(self, tick: int) -> np.ndarray:
        """[n] whether each robot's firmware link is cut at ``tick`` (fault injection)."""
        cut = np.zeros(self.config.n_robots, dtype=bool)
        for k, at in self._cut_at.items():
            cut[k] = tick >= at
        return cut

    def live(self, tick: int) -> np.ndarray:
        """Robots whose firmware runs and whose link is intact at ``tick`` (they send and hear)."""
        return np.asarray(self.sensing.alive, dtype=bool) & ~self.cut(tick)

    def is_live(self, k: int) -> bool:
        """:meth:`live` of robot ``k`` now (per record heard: no arrays)."""
        return bool(self.sensing.alive[k]) and not (k in self._cut_at and self._tick >= self._cut_at[k])

    def route(self, k: int, state: NeighbourState, now_s: float) -> None:
        """Real time: robot ``k``'s runtime broadcast ``state``; the radio relays it (a live sender only)."""
        if self.config.relay:
            self.radio.route(k, state, self._tick, self.live(self._tick), self.sensing, now_s)

    # ---- running -------------------------------------------------------------------------------
    def run(self, on_tick: OnTick = None) -> dict[str, Any]:
        """Run the episode; returns the summary (:meth:`summary`)."""
        if self.env is None:
            raise ConfigError("open the bridge (use it as a context manager) before run()")
        env = self.env
        start = env.sensing.poses
        self._record.start(start, float(env.task.discrepancy(start[:, :2]).sum()) / env.n_robots)
        joining = time.monotonic()
        self._join()
        self.started = True
        self._publish(())
        started = time.monotonic()
        self._join_s = started - joining
        try:
            if self.config.lockstep:
                self._run_lockstep(on_tick, started)
            else:
                self._run_realtime(on_tick, started)
        finally:
            self._wall_s = time.monotonic() - started
        if self._stop.is_set() and self._end_reason is None:
            self._end_reason = "stopped"
        return self.summary()

    def _join(self) -> None:
        """Before tick 0: wait until every robot's runtime was heard (each says hello)."""
        robots = self.side.robots
        deadline = time.monotonic() + self.config.join_timeout_s
        while not self._stop.is_set():
            if all(r.heard for r in robots):
                log.info("all %d robots joined", len(robots))
                return
            now = time.monotonic()
            if now >= deadline:
                break
            self._pump(min(0.05, deadline - now))
        missing = [r.robot_id for r in robots if not r.heard]
        if missing and self.config.join_timeout_s > 0:
            log.warning("starting without robots %s (not heard within %.1f s)", missing, self.config.join_timeout_s)

    def _run_lockstep(self, on_tick: OnTick, started: float) -> None:
        """Rounds: frames, every state, relays + markers, every command, step (module docstring)."""
        robots = self.side.robots
        while not self._stop.is_set():
            t = self._tick
            sensing = self.sensing
            live = self.live(t)
            live_robots = [robots[k] for k in np.flatnonzero(live).tolist()]
            for r in robots:
                r.begin_round()
            self.radio.begin_round(t)
            self.side.send_frames(t, sensing, live, self.cut(t))
            self._await(live_robots, lambda r: r.state_seq == t, "NeighbourState", t)
            self.radio.relay_round(t, live, sensing, closing=lambda k: robots[k].marker(t))
            self._await(live_robots, lambda r: r.command is not None, "WheelCommand", t)
            commands = [r.command if live[k] else None for k, r in enumerate(robots)]
            for r in live_robots:
                if r.command is None:
                    r.missed += 1
            if self._step(commands, np.ones(len(commands)), on_tick, started):
                return

    def _await(self, robots: list[Any], done: Callable[[Any], bool], what: str, tick: int) -> None:
        """Pump until every expected robot among ``robots`` is ``done``, or the answer timeout."""
        timeout_s = self.config.answer_timeout_s
        deadline = time.monotonic() + timeout_s
        while not self._stop.is_set():
            waiting = [r for r in robots if r.expected(tick) and not done(r)]
            if not waiting:
                return
            now = time.monotonic()
            if now >= deadline:
                for r in waiting:
                    r.give_up(what, tick, timeout_s)
                return
            self._pump(deadline - now)

    def _run_realtime(self, on_tick: OnTick, started: float) -> None:
        """The twin steps every tau of the monotonic clock with each robot's latest wheels."""
        cfg = self.config
        tau = self.contract.tau_s
        tick_start = time.monotonic()
        next_heartbeat = tick_start
        self._send_frames()
        while not self._stop.is_set():
            boundary = tick_start + tau
            while True:
                now = time.monotonic()
                if now >= next_heartbeat:
                    self.side.send_heartbeats(self._heartbeat_seq, self.live(self._tick))
                    self._heartbeat_seq += 1
                    next_heartbeat = now + cfg.heartbeat_period_s
                if now >= boundary or self._stop.is_set():
                    break
                self._pump(min(boundary, next_heartbeat) - now)
            if self._stop.is_set():
                return
            now = time.monotonic()
            if now - boundary > tau / 2:
                self._overruns += 1
            self.radio.flush()  # every state heard this tick is relayed before the next tick's frames
            inputs = self.side.wheel_inputs(tick_start, tau)
            if self._step([c for c, _ in inputs], np.array([f for _, f in inputs]), on_tick, started):
                return
            # the next tick starts at the boundary, not when we got here: the twin keeps wall time
            tick_start = boundary if now - boundary < tau else now
            self.radio.release(self._tick, self.live(self._tick))
            self._send_frames()

    def _send_frames(self) -> None:
        t = self._tick
        sensing = self.sensing
        live = self.live(t)
        self.side.send_frames(t, sensing, live, self.cut(t))
        if self.config.relay:
            self.radio.count_offered(live, sensing.delivered & live[:, None] & live[None, :])

    def _step(self, commands: list[WheelCommand | None], fraction: np.ndarray, on_tick: OnTick,
              started: float) -> bool:
        """Step the twin with the commands (each for ``fraction`` of the tick); True when the episode is over."""
        env = self.env
        assert env is not None
        v, w, actions, logged = self._snap.wheel_inputs(commands, fraction)
        _, _, truncated, info = env.step_velocities(v, w, actions)
        self._tick += 1
        answered = sum(c is not None for c in commands)
        settled = self._record.add(self._tick, info, logged, answered)
        self._publish(commands)
        if on_tick is not None:
            on_tick(TickReport(
                tick=self._tick, total_discrepancy=info["total_discrepancy"],
                discrepancy_per_robot=info["discrepancy_per_robot"], answered=answered,
                live=int(self.live(self._tick - 1).sum()), collisions=self._record.monitor.collisions,
                wall_s=time.monotonic() - started,
            ))
        if settled and self.config.stop_when_settled:
            self._end_reason = "settled"
            return True
        if truncated:
            self._end_reason = "step_limit"
            return True
        return False

    def _publish(self, commands: Sequence[WheelCommand | None]) -> None:
        if self.observers:
            self.observers.publish(self._tick, self.sensing, self.side.robots, self.live(self._tick), commands,
                                   self._record)

    def _pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for traffic (less while relays are held); the side handles what arrived."""
        due = self.radio.flush_due_s
        if due is not None:
            timeout_s = min(timeout_s, due - time.monotonic())  # held relays go out within RELAY_HOLD_S
        self.side.pump(max(0.0, timeout_s))
        self.radio.flush_if_due(time.monotonic())

    # ---- results -------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Everything the run measured, JSON-ready (per tick arrays included)."""
        return {
            "kind": "swarm-sim summary",
            **self.config.describe(),
            "firmware": self.side.name,
            "steps": self._tick,
            "end_reason": self._end_reason,
            "join_s": self._join_s,
            "wall_s": self._wall_s,
            "ticks_per_s": self._tick / self._wall_s if self._wall_s > 0 else 0.0,
            "overruns": self._overruns,
            "radio": self.radio.stats.as_dict(),
            **self.side.summary(),
            **self._record.as_dict(self._tick),
        }

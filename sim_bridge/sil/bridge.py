"""The SIL bridge: every twin robot's firmware, the radio between them, and the clock.

The bridge owns a :class:`~sim_bridge.world.env.SwarmEnv` (the same world code path training
uses, so sensing, faults, discrepancy and collisions agree) and, for robot id ``k`` (twin robot
``k - 1``), plays the firmware side of that robot's link.  The pieces:

* :class:`~sim_bridge.sil.firmware.FirmwareEmulator` -- one robot's firmware: SensorFrames out,
  WheelCommands in, the wheel watchdog; :class:`~sim_bridge.sil.firmware.CommandSnap` turns a
  command into exactly the action-table row it encodes (links quantise);
* :class:`~sim_bridge.sil.radio.Radio` -- relays NeighbourStates with the fault model's loss,
  range and latency (``relay=False``: the runtimes have a radio of their own);
* :class:`~sim_bridge.sil.summary.EpisodeRecord` -- the per-tick figures and the evaluation
  protocol's episode end, shared with ``swarm-eval``;
* :class:`Bridge` (here) -- the pacing: lockstep rounds or the real-time clock.

Lockstep (deterministic, faster than real time), tick ``t``: SensorFrame(t) to every live
robot; wait for every expected robot's NeighbourState(t); relay the deliveries of tick ``t``
and, last in each robot's batch, the round marker ``Heartbeat(seq=t, role=BRIDGE)``; wait for every expected
WheelCommand(t); step.  A robot that misses ``answer_timeout_s`` holds still and is not waited
for until heard again (a killed runtime costs one timeout; a restarted one rejoins).  Under the
``none`` fault profile the run equals the in-process :func:`training.evaluate.run_test` tick for
tick.  Real time: the twin steps every tau of the monotonic clock with each robot's latest
command; the watchdog stops a robot at the exact moment inside the tick; overrunning ticks are
counted.  ``docs/protocol.md`` (sections 6 and 7) is the specification of both modes.

On CAN each robot has its own bus; the bridge hears its own multicast relays back and drops them
by sender.  Without a key a process on a robot's bus can command it; with one (authenticated
CAN, ``docs/protocol_can.md``) only holders of the swarm key can.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.links import Link
from runtime.messages import Heartbeat, NeighbourState, Record, RobotStatus, Role, WheelCommand
from sim_bridge.sil.config import BridgeConfig, LinkPlan, link_plan
from sim_bridge.sil.firmware import CommandSnap, FirmwareEmulator, FirmwareSet
from sim_bridge.sil.observe import BridgeObservers
from sim_bridge.sil.radio import Radio
from sim_bridge.sil.summary import EpisodeRecord, TickReport, write_summary
from sim_bridge.world.env import SwarmEnv
from sim_bridge.world.faults import FaultProfile, load_fault_profile

__all__ = ["Bridge", "BridgeConfig", "LinkPlan", "TickReport", "link_plan", "write_summary"]

log = logging.getLogger(__name__)

OnTick = Callable[[TickReport], None] | None


class Bridge:
    """The bridge for one episode; use as a context manager, then :meth:`run`.

    ``open()`` (called by ``__enter__``) builds the environment, resets it with the
    episode seed and opens every robot's link: a port in use or an interface the machine
    lacks raises :class:`~runtime.links.LinkError` there, before anything runs.
    """

    def __init__(self, config: BridgeConfig, contract: Contract = CONTRACT_V1) -> None:
        self.config = config
        self.contract = contract
        self.plan = config.plan
        self.env: SwarmEnv | None = None
        self._profile = config.faults if isinstance(config.faults, FaultProfile) else load_fault_profile(config.faults)
        self._robots = FirmwareSet(0, self._open_robot_link)  # every robot's firmware, once open
        self._radio = Radio(config.n_robots, self._profile.max_latency_ticks,
                            lambda k, records: self._robots[k].send_many(records))
        self._snap = CommandSnap(contract)
        self._record = EpisodeRecord(contract, config.settle_ticks, config.settle_distance_m)
        self._stop = threading.Event()
        self._cut_at = {robot_id - 1: tick for robot_id, tick in config.cut_links}
        self._tick = 0
        self._overruns = 0
        self._wall_s = 0.0
        self._join_s = 0.0
        self._end_reason: str | None = None
        self._heartbeat_seq = 0
        self._started = False
        self.observers = BridgeObservers(contract)  # live view, MCAP recording (sim_bridge.sil.observe)

    # ---- lifetime ------------------------------------------------------------------------------
    def open(self) -> "Bridge":
        cfg = self.config
        self.env = SwarmEnv(cfg.env_config(), self.contract)
        try:
            self.env.reset(seed=cfg.env_seed)
            # answer duplicates only where a heartbeat is proven genuine (signed) and not heard back
            # (CAN hears itself): unsigned, a forged heartbeat would make the genuine runtime exit
            self._robots = FirmwareSet(cfg.n_robots, self._open_robot_link,
                                       answer_duplicates=self.plan.scheme == "mavlink" and cfg.signing_key is not None)
        except BaseException:
            self.close()
            raise
        log.info("bridge open: %s, %d robots, %s, faults %s", cfg.task, cfg.n_robots, self.plan.describe(),
                 self._profile.name)
        return self

    def _open_robot_link(self, robot_id: int) -> Link:
        return self.plan.open_bridge_link(robot_id, signing_key=self.config.signing_key, record=self.config.record)

    def close(self) -> None:
        if self._started:  # the episode is over: each runtime stops and exits (docs/protocol.md section 6)
            self._robots.announce_shutdown(cut={k for k, at in self._cut_at.items() if self._tick >= at})
        self._robots.close()
        if self.env is not None:
            with contextlib.suppress(Exception):
                self.env.close()
            self.env = None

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
        return self._profile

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
        self._started = True
        if self.observers:
            self.observers.publish(0, env.sensing, self._robots, self._live(0), (), self._record)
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
        """Before tick 0: wait until every robot was heard (each runtime says hello)."""
        deadline = time.monotonic() + self.config.join_timeout_s
        while not self._stop.is_set():
            if all(r.heard for r in self._robots):
                log.info("all %d robots joined", len(self._robots))
                return
            now = time.monotonic()
            if now >= deadline:
                break
            self._pump(min(0.05, deadline - now))
        missing = [r.robot_id for r in self._robots if not r.heard]
        if missing and self.config.join_timeout_s > 0:
            log.warning("starting without robots %s (not heard within %.1f s)", missing, self.config.join_timeout_s)

    def _live(self, tick: int) -> np.ndarray:
        """Robots whose firmware runs and whose link is intact at ``tick`` (they send and hear)."""
        assert self.env is not None
        live = np.array(self.env.sensing.alive, copy=True)
        for k, at in self._cut_at.items():
            if tick >= at:
                live[k] = False
        return live

    def _run_lockstep(self, on_tick: OnTick, started: float) -> None:
        """Rounds: frames, every state, relays + markers, every command, step (module docstring)."""
        env = self.env
        assert env is not None
        while not self._stop.is_set():
            t = self._tick
            sensing = env.sensing
            live = self._live(t)
            live_robots = [self._robots[k] for k in np.flatnonzero(live).tolist()]
            for r in self._robots:
                r.begin_round()
            self._radio.begin_round(t)
            time_s = t * self.contract.tau_s
            for r in live_robots:
                r.send_frame(t, time_s, sensing, RobotStatus.OK)
            self._await(live_robots, lambda r: r.state_seq == t, "NeighbourState", t)
            self._radio.relay_round(t, live, sensing, closing=lambda k: self._robots[k].marker(t))
            self._await(live_robots, lambda r: r.command is not None, "WheelCommand", t)
            commands = [r.command if live[k] else None for k, r in enumerate(self._robots)]
            for r in live_robots:
                if r.command is None:
                    r.missed += 1
            if self._step(commands, np.ones(len(commands)), on_tick, started):
                return

    def _await(self, robots: list[FirmwareEmulator], done: Callable[[FirmwareEmulator], bool], what: str,
               tick: int) -> None:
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
        """The twin steps every tau of the monotonic clock with each robot's latest command."""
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
                    self._send_heartbeats()
                    next_heartbeat = now + cfg.heartbeat_period_s
                if now >= boundary or self._stop.is_set():
                    break
                self._pump(min(boundary, next_heartbeat) - now)
            if self._stop.is_set():
                return
            now = time.monotonic()
            if now - boundary > tau / 2:
                self._overruns += 1
            self._radio.flush()  # every state heard this tick is relayed before the next tick's frames
            inputs = [r.wheel_input(tick_start, tau, cfg.firmware_timeout_s) for r in self._robots]
            commands = [cmd for cmd, _ in inputs]
            if self._step(commands, np.array([f for _, f in inputs]), on_tick, started):
                return
            # the next tick starts at the boundary, not when we got here: the twin keeps wall time
            tick_start = boundary if now - boundary < tau else now
            self._radio.release(self._tick, self._live(self._tick))
            self._send_frames()

    def _send_frames(self) -> None:
        env = self.env
        assert env is not None
        t = self._tick
        sensing = env.sensing
        live = self._live(t)
        time_s = t * self.contract.tau_s
        for k in np.flatnonzero(live).tolist():
            r = self._robots[k]
            r.send_frame(t, time_s, sensing, r.status)
        if self.config.relay:
            self._radio.count_offered(live, sensing.delivered & live[:, None] & live[None, :])

    def _send_heartbeats(self) -> None:
        for k in np.flatnonzero(self._live(self._tick)).tolist():
            self._robots[k].send_heartbeat(self._heartbeat_seq)
        self._heartbeat_seq += 1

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
        if self.observers:
            self.observers.publish(self._tick, env.sensing, self._robots, self._live(self._tick), commands, self._record)
        if on_tick is not None:
            on_tick(TickReport(
                tick=self._tick, total_discrepancy=info["total_discrepancy"],
                discrepancy_per_robot=info["discrepancy_per_robot"], answered=answered,
                live=int(self._live(self._tick - 1).sum()), collisions=self._record.monitor.collisions,
                wall_s=time.monotonic() - started,
            ))
        if settled and self.config.stop_when_settled:
            self._end_reason = "settled"
            return True
        if truncated:
            self._end_reason = "step_limit"
            return True
        return False

    # ---- links ---------------------------------------------------------------------------------
    def _pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for traffic on any link (less while relays are held); handle what arrived."""
        due = self._radio.flush_due_s
        if due is not None:
            timeout_s = min(timeout_s, due - time.monotonic())
        self._robots.pump(timeout_s, self._on_record)
        self._radio.flush_if_due(time.monotonic())

    def _on_record(self, k: int, record: Record) -> None:
        r = self._robots[k]
        if k in self._cut_at and self._tick >= self._cut_at[k]:
            return  # the cable is cut: nothing arrives
        if self.env is not None and not self.env.sensing.alive[k]:
            return  # a failed robot's firmware hears nothing
        now = time.monotonic()
        r.hear(now, self._tick, self._started)
        lockstep = self.config.lockstep
        if isinstance(record, WheelCommand):
            r.take_command(record, now, self._tick, lockstep)
        elif isinstance(record, Heartbeat) and record.role is Role.RUNTIME:
            r.take_heartbeat(record, now)
        elif isinstance(record, NeighbourState):
            if lockstep:
                self._radio.store(k, record)
                r.take_state_seq(record.seq, self._tick)
            elif self.config.relay:
                assert self.env is not None
                self._radio.route(k, record, self._tick, self._live(self._tick), self.env.sensing, now)

    # ---- results -------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Everything the run measured, JSON-ready (per tick arrays included)."""
        return {
            "kind": "swarm-sim summary",
            **self.config.describe(self._profile.name),
            "steps": self._tick,
            "end_reason": self._end_reason,
            "join_s": self._join_s,
            "wall_s": self._wall_s,
            "ticks_per_s": self._tick / self._wall_s if self._wall_s > 0 else 0.0,
            "overruns": self._overruns,
            "radio": self._radio.stats.as_dict(),
            "robots": [r.summary(self.plan.bridge_address(r.robot_id)) for r in self._robots],
            **self._record.as_dict(self._tick),
        }

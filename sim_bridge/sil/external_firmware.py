"""The bridge with external firmware: the twin keeps the physics, firmware processes do the rest.

``swarm-sim --firmware external`` (:class:`ExternalFirmwareBridge`) plays no robot's firmware.
Each robot's firmware is a process of its own -- the reference C firmware's stand-in robot
(``firmware/linux/``, ``swarm-fw-standin --physics``), or any firmware on a PC -- that its
runtime talks to directly over its own link, as to a real robot (firmware in the loop, as
PX4 and ArduPilot SITL run their firmware on the host).  The bridge and the firmware meet at
the physics port (:mod:`sim_bridge.sil.physics_port`):

* before tick 0 the bridge waits until every firmware heard its runtime (or the join timeout);
* after each twin step the bridge sends every firmware its robot's SENSE (tick, the twin's
  clock, pose, distances; the robot's failure and a cut link as flags); the firmware sends its
  SensorFrame at once, as the bridge's own emulation does;
* the firmware reports every wheel setting (WHEELS); at the next tick boundary the twin drives
  each robot with the speeds its firmware set during the tick (snapped to the contract's action
  table within the links' rounding, :class:`~sim_bridge.sil.firmware.CommandSnap`, so a run
  reproduces the emulated one).  When the firmware's own watchdog stopped the wheels inside
  the tick, the speeds before the stop drive the fraction of the tick before it, as the
  emulation's watchdog does.

* the radio: on MAVLink the twin stays the radio (:class:`RadioOverPhysicsPort`).  A runtime
  without a neighbour link broadcasts its NeighbourState on its firmware link, as in every SIL
  run; its firmware hands what it cannot use to the bridge (RADIO), the bridge's
  :class:`~sim_bridge.sil.radio.Radio` applies the fault profile's loss, range and latency, and
  the firmware sends each relay on to its runtime unchanged -- so a run differs from the
  emulated one only by its firmware.  On CAN (or with ``--no-relay``) the runtimes use a
  neighbour link of their own and the bridge relays nothing.

Real time only: the firmware runs on its own clock (lockstep rounds would need the firmware to
take part in the round handshake).
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.messages import NeighbourState, Record, RobotStatus, WheelCommand
from sim_bridge.sil.config import BridgeConfig
from sim_bridge.sil.firmware import CommandSnap
from sim_bridge.sil.observe import BridgeObservers
from sim_bridge.sil.radio import Radio
from sim_bridge.sil.physics_port import (
    DEFAULT_PHYSICS_PORT,
    HELLO,
    RADIO,
    SENSE_ALIVE,
    SENSE_EPISODE_OVER,
    SENSE_LINK_CUT,
    SENSE_POSE_VALID,
    SENSE_RADIO,
    PhysicsPort,
    WHEELS_RUNTIME_HEARD,
    Sense,
    Wheels,
    check_physics_port,
)
from sim_bridge.sil.summary import EpisodeRecord, TickReport
from sim_bridge.world.env import SwarmEnv
from sim_bridge.world.faults import load_fault_profile

__all__ = ["ExternalFirmwareConfig", "ExternalFirmware", "RadioOverPhysicsPort", "ExternalFirmwareBridge",
           "external_bridge"]

log = logging.getLogger(__name__)

OnTick = Callable[[TickReport], None] | None
#: the statuses in which a firmware holds its wheels still (its watchdog, or shutting down)
_STOPPED = (int(RobotStatus.STOPPED_BY_TIMEOUT), int(RobotStatus.SHUTDOWN))


@dataclass(frozen=True)
class ExternalFirmwareConfig:
    """A bridge run whose firmware is external: the episode (``bridge``) and where the physics port listens."""

    bridge: BridgeConfig
    physics_port: int = DEFAULT_PHYSICS_PORT

    def __post_init__(self) -> None:
        check_physics_port(self.physics_port)
        if self.bridge.lockstep:
            raise ConfigError("--firmware external runs in real time: the firmware keeps its own clock "
                              "(drop --lockstep)")
        if self.bridge.relay and self.bridge.plan.scheme != "mavlink":
            raise ConfigError("with --firmware external on CAN the twin's radio cannot ride the physics port: the "
                              "runtimes need a neighbour link of their own (--no-relay / --neighbour-link)")


@dataclass
class ExternalFirmware:
    """One robot's firmware as the bridge sees it through the physics port."""

    robot_id: int
    axle_m: float
    heard: bool = False
    latest: Wheels | None = None
    latest_at_s: float = -math.inf
    before_stop: Wheels | None = None  # the wheels the watchdog stopped
    reports: int = 0
    sent: int = 0
    missed: int = 0
    timeouts: int = 0
    _stopped: bool = field(default=False, repr=False)

    def take(self, wheels: Wheels, now_s: float) -> None:
        stopping = wheels.status in _STOPPED and (self.latest is None or self.latest.status not in _STOPPED)
        if stopping:
            self.before_stop = self.latest
        self.latest, self.latest_at_s = wheels, now_s
        self.reports += 1

    def _command(self, w: Wheels) -> WheelCommand:
        v = (w.left_mps + w.right_mps) / 2.0
        omega = (w.right_mps - w.left_mps) / self.axle_m
        return WheelCommand(self.robot_id, w.command_seq, v, omega, w.action if -1 <= w.action <= 127 else -1)

    def wheel_input(self, tick_start_s: float, tau_s: float) -> tuple[WheelCommand | None, float]:
        """The command the wheels followed this tick and for what fraction of it (see the module docstring)."""
        latest = self.latest
        if latest is None or latest.commands == 0:
            self.missed += 1  # no command applied yet: the robot stands as it booted
            return None, 0.0
        if latest.status in _STOPPED:
            if not self._stopped:
                self._stopped = True
                self.timeouts += latest.status == int(RobotStatus.STOPPED_BY_TIMEOUT)
            f = (self.latest_at_s - tick_start_s) / tau_s
            if f <= 0.0 or self.before_stop is None:
                self.missed += 1
                return None, 0.0
            return self._command(self.before_stop), min(1.0, f)
        self._stopped = False
        return self._command(latest), 1.0

    @property
    def runtime_heard(self) -> bool:
        return self.latest is not None and bool(self.latest.flags & WHEELS_RUNTIME_HEARD)

    def summary(self, address: str) -> dict[str, Any]:
        latest = self.latest
        return {
            "robot_id": self.robot_id,
            "address": address,
            "commands": latest.commands if latest is not None else 0,
            "missed_ticks": self.missed,
            "timeouts": self.timeouts,
            "stale": 0,
            "send_errors": 0,
            "duplicate_heartbeats": 0,
            "duplicate_instances": [],
            "final_status": RobotStatus(latest.status).name if latest is not None and latest.status <= 4 else "UNKNOWN",
            "link": {},  # the robot's link is the firmware's, not the bridge's
            "physics": {"sense_sent": self.sent, "wheels_received": self.reports},
        }


class RadioOverPhysicsPort:
    """The twin's radio for external firmware on MAVLink (see the module docstring).

    One bridge-side :class:`~runtime.links.mavlink_codec.MavlinkCodec` per robot (signed with the
    swarm key when there is one, all sharing one replay guard) decodes what a firmware handed
    over and encodes the relays each firmware sends on to its runtime.
    """

    def __init__(self, n_robots: int, max_latency_ticks: int, port: PhysicsPort, signing_key: bytes | None,
                 contract: Contract) -> None:
        from runtime.links.mavlink_codec import MavlinkCodec
        from runtime.links.mavlink_signing import ReplayGuard, SigningConfig

        guard = ReplayGuard()
        signing = SigningConfig(signing_key) if signing_key is not None else None
        self._codecs = [MavlinkCodec("bridge", k + 1, signing=signing, contract=contract, replay_guard=guard)
                        for k in range(n_robots)]
        self._port = port
        self.radio = Radio(n_robots, max_latency_ticks, self._send)
        self.refused = 0  # handed-over frames that did not decode or verify

    def _send(self, k: int, records: list[Record]) -> bool:
        ok = True
        for record in records:
            ok = self._port.send_radio(k + 1, self._codecs[k].encode(record)) and ok
        return ok

    def take(self, k: int, payload: bytes, tick: int, live: np.ndarray, sensing: Any, now_s: float) -> None:
        """What robot ``k``'s firmware handed over: its runtime's NeighbourStates go on the radio."""
        for item in self._codecs[k].feed(payload):
            if isinstance(item, NeighbourState) and item.robot_id == k + 1:
                self.radio.route(k, item, tick, live, sensing, now_s)
            elif isinstance(item, Exception):
                self.refused += 1


class ExternalFirmwareBridge:
    """One real-time episode with external firmware; a context manager, then :meth:`run`."""

    def __init__(self, config: ExternalFirmwareConfig, contract: Contract = CONTRACT_V1) -> None:
        self.config = config
        self.bridge = config.bridge
        self.contract = contract
        self.env: SwarmEnv | None = None
        self._profile = load_fault_profile(self.bridge.faults) if isinstance(self.bridge.faults, str) else self.bridge.faults
        self._port: PhysicsPort | None = None
        self._robots = [ExternalFirmware(k + 1, contract.axle_length_m) for k in range(self.bridge.n_robots)]
        self._snap = CommandSnap(contract)
        self._record = EpisodeRecord(contract, self.bridge.settle_ticks, self.bridge.settle_distance_m)
        self._cut_at = {robot_id - 1: tick for robot_id, tick in self.bridge.cut_links}
        self._stop = threading.Event()
        self._tick = 0
        self._overruns = 0
        self._wall_s = self._join_s = 0.0
        self._end_reason: str | None = None
        self.observers = BridgeObservers(contract)  # none attached: the CLI finishes and closes them alike
        self._radio: RadioOverPhysicsPort | None = None

    # ---- lifetime ------------------------------------------------------------------------------
    def open(self) -> "ExternalFirmwareBridge":
        self.env = SwarmEnv(self.bridge.env_config(), self.contract)
        try:
            self.env.reset(seed=self.bridge.env_seed)
            self._port = PhysicsPort(self.config.physics_port)
            if self.bridge.relay:
                self._radio = RadioOverPhysicsPort(self.bridge.n_robots, self._profile.max_latency_ticks, self._port,
                                                   self.bridge.signing_key, self.contract)
        except BaseException:
            self.close()
            raise
        log.info("bridge open: %s, %d robots, external firmware on physics port %d", self.bridge.task,
                 self.bridge.n_robots, self.config.physics_port)
        return self

    def close(self) -> None:
        if self._port is not None:
            with contextlib.suppress(Exception):
                self._send_senses(over=True)  # the episode is over: every firmware shuts down
            self._port.close()
            self._port = None
        if self.env is not None:
            with contextlib.suppress(Exception):
                self.env.close()
            self.env = None

    def __enter__(self) -> "ExternalFirmwareBridge":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop(self) -> None:
        self._stop.set()

    @property
    def fault_profile(self):
        return self._profile

    # ---- running -------------------------------------------------------------------------------
    def run(self, on_tick: OnTick = None) -> dict[str, Any]:
        if self.env is None or self._port is None:
            raise ConfigError("open the bridge (use it as a context manager) before run()")
        env = self.env
        start = env.sensing.poses
        self._record.start(start, float(env.task.discrepancy(start[:, :2]).sum()) / env.n_robots)
        joining = time.monotonic()
        self._join()
        started = time.monotonic()
        self._join_s = started - joining
        try:
            self._run_realtime(on_tick, started)
        finally:
            self._wall_s = time.monotonic() - started
        if self._stop.is_set() and self._end_reason is None:
            self._end_reason = "stopped"
        return self.summary()

    def _join(self) -> None:
        """Before tick 0: wait until every robot's firmware heard its runtime (or the join timeout).

        As the emulating bridge waits for each runtime's hello: the firmware says it in its
        WHEELS (:data:`~sim_bridge.sil.physics_port.WHEELS_RUNTIME_HEARD`).  The twin sends no
        SENSE meanwhile, so each runtime's first frame is tick 0's, as in the emulated run.
        """
        deadline = time.monotonic() + self.bridge.join_timeout_s
        while not self._stop.is_set():
            if all(r.runtime_heard for r in self._robots):
                log.info("all %d robots joined", len(self._robots))
                return
            now = time.monotonic()
            if now >= deadline:
                missing = [r.robot_id for r in self._robots if not r.runtime_heard]
                if self.bridge.join_timeout_s > 0:
                    log.warning("starting without robots %s (no runtime heard within %.1f s)", missing,
                                self.bridge.join_timeout_s)
                return
            self._pump(min(0.05, deadline - now))

    def _live(self, tick: int) -> np.ndarray:
        assert self.env is not None
        return np.array(self.env.sensing.alive, copy=True)

    def _pump(self, timeout_s: float) -> None:
        assert self._port is not None and self.env is not None
        radio = self._radio.radio if self._radio is not None else None
        due = radio.flush_due_s if radio is not None else None
        if due is not None:
            timeout_s = min(timeout_s, due - time.monotonic())  # held relays go out within RELAY_HOLD_S
        with selectors.DefaultSelector() as sel:
            sel.register(self._port.fileno(), selectors.EVENT_READ)
            sel.select(max(0.0, timeout_s))
        now = time.monotonic()
        for kind, robot_id, msg in self._port.receive_all():
            if not 1 <= robot_id <= len(self._robots):
                continue
            robot = self._robots[robot_id - 1]
            robot.heard = True
            if kind == RADIO and isinstance(msg, bytes) and self._radio is not None:
                if self.env.sensing.alive[robot_id - 1]:
                    self._radio.take(robot_id - 1, msg, self._tick, self._live(self._tick), self.env.sensing, now)
            elif kind != HELLO and isinstance(msg, Wheels):
                robot.take(msg, now)
        if radio is not None:
            radio.flush_if_due(time.monotonic())

    def _run_realtime(self, on_tick: OnTick, started: float) -> None:
        tau = self.contract.tau_s
        tick_start = time.monotonic()
        self._send_senses()
        while not self._stop.is_set():
            boundary = tick_start + tau
            while (now := time.monotonic()) < boundary and not self._stop.is_set():
                self._pump(boundary - now)
            if self._stop.is_set():
                return
            now = time.monotonic()
            if now - boundary > tau / 2:
                self._overruns += 1
            if self._radio is not None:
                self._radio.radio.flush()  # every state heard this tick is relayed before the next tick's frames
            inputs = [r.wheel_input(tick_start, tau) for r in self._robots]
            if self._step([c for c, _ in inputs], np.array([f for _, f in inputs]), on_tick, started):
                return
            tick_start = boundary if now - boundary < tau else now  # the twin keeps wall time
            if self._radio is not None:
                self._radio.radio.release(self._tick, self._live(self._tick))
            self._send_senses()

    def _send_senses(self, over: bool = False) -> None:
        assert self._port is not None and self.env is not None
        sensing = self.env.sensing
        t = self._tick
        live = self._live(t)
        time_ms = int(round(t * self.contract.tau_s * 1000.0))
        if self._radio is not None and not over:
            self._radio.radio.count_offered(live, sensing.delivered & live[:, None] & live[None, :])
        for k, robot in enumerate(self._robots):
            flags = SENSE_POSE_VALID | (SENSE_RADIO if self._radio is not None else 0)
            if live[k]:
                flags |= SENSE_ALIVE
            if k in self._cut_at and t >= self._cut_at[k]:
                flags |= SENSE_LINK_CUT
            if over:
                flags |= SENSE_EPISODE_OVER
            pose = sensing.poses[k]
            sense = Sense(robot.robot_id, t, time_ms, (float(pose[0]), float(pose[1]), float(pose[2])), flags,
                          tuple(float(d) for d in sensing.distances_m[k]))
            robot.sent += self._port.send_sense(sense)

    def _step(self, commands: list[WheelCommand | None], fraction: np.ndarray, on_tick: OnTick,
              started: float) -> bool:
        env = self.env
        assert env is not None
        v, w, actions, logged = self._snap.wheel_inputs(commands, fraction)
        _, _, truncated, info = env.step_velocities(v, w, actions)
        self._tick += 1
        answered = sum(c is not None for c in commands)
        settled = self._record.add(self._tick, info, logged, answered)
        if on_tick is not None:
            on_tick(TickReport(
                tick=self._tick, total_discrepancy=info["total_discrepancy"],
                discrepancy_per_robot=info["discrepancy_per_robot"], answered=answered,
                live=int(self._live(self._tick - 1).sum()), collisions=self._record.monitor.collisions,
                wall_s=time.monotonic() - started,
            ))
        if settled and self.bridge.stop_when_settled:
            self._end_reason = "settled"
            return True
        if truncated:
            self._end_reason = "step_limit"
            return True
        return False

    # ---- results -------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        describe = self.bridge.describe(self._profile.name)
        address = f"physics port 127.0.0.1:{self.config.physics_port}"
        return {
            "kind": "swarm-sim summary",
            **describe,
            "firmware": "external",
            "steps": self._tick,
            "end_reason": self._end_reason,
            "join_s": self._join_s,
            "wall_s": self._wall_s,
            "ticks_per_s": self._tick / self._wall_s if self._wall_s > 0 else 0.0,
            "overruns": self._overruns,
            "physics_malformed": self._port.malformed if self._port is not None else 0,
            "radio": self._radio.radio.stats.as_dict() if self._radio is not None else {},
            "radio_refused": self._radio.refused if self._radio is not None else 0,
            "robots": [r.summary(address) for r in self._robots],
            **self._record.as_dict(self._tick),
        }


def external_bridge(config: BridgeConfig, physics_port: int, *, record: object = None, live_view: object = None,
                    mcap: object = None, ground_stations: object = ()) -> ExternalFirmwareBridge:
    """``swarm-sim --firmware external``: the bridge for ``config``, refusing what it cannot do (one-line ConfigError).

    The views, recordings and ground-station feed of the emulating bridge watch the links it
    plays; with external firmware it plays none.
    """
    refused = [name for name, value in (("--record", record), ("--live-view", live_view), ("--mcap", mcap),
                                        ("--gcs", ground_stations)) if value]
    if refused:
        raise ConfigError(f"{', '.join(refused)} cannot be used with --firmware external: the bridge is on no "
                          "robot's link (record or watch the firmware's and the runtimes' own links instead)")
    return ExternalFirmwareBridge(ExternalFirmwareConfig(config, physics_port))

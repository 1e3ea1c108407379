"""The physics-port firmware side: firmware processes in the loop, the twin keeps the physics.

With :class:`PhysicsPortSide` (``swarm-sim --firmware external``) the bridge plays no robot's
firmware.  Each robot's firmware is a process of its own -- the reference C firmware's stand-in
robot (``firmware/linux/``, ``swarm-fw-standin --physics``), or any firmware on a PC -- that its
runtime talks to directly over its own link, as to a real robot (firmware in the loop, as PX4
and ArduPilot SITL run their firmware on the host).  The bridge and the firmware meet at the
physics port (:mod:`sim_bridge.sil.fitl.physics_port`):

* before tick 0 the bridge waits until every firmware heard its runtime (WHEELS flag
  :data:`~sim_bridge.sil.fitl.physics_port.WHEELS_RUNTIME_HEARD`, or the join timeout);
* every tick the bridge sends every firmware its robot's SENSE (tick, the twin's clock, pose,
  distances; the robot's failure and a cut link as flags); the firmware sends its SensorFrame
  at once, as the emulation does;
* the firmware reports every wheel setting (WHEELS); at the next tick boundary the twin drives
  each robot with the speeds its firmware set during the tick (snapped to the action table as
  every side's commands are).  When the firmware's own watchdog stopped the wheels inside the
  tick, the speeds before the stop drive the fraction of the tick before it, as the
  emulation's watchdog does;
* the radio: on MAVLink the twin stays the radio.  A runtime broadcasts its NeighbourState on
  its firmware link, as in every SIL run; its firmware hands what it cannot use to the bridge
  (RADIO), one bridge-side :class:`~runtime.links.mavlink_codec.MavlinkCodec` per robot (signed
  with the swarm key when there is one) decodes it for the bridge's radio, and encodes the
  relays the firmware sends on to its runtime unchanged -- so a run differs from the emulated
  one only by its firmware.  On CAN (or with ``--no-relay``) the runtimes use a neighbour link
  of their own and the bridge relays nothing.

Real time only: the firmware runs on its own clock (lockstep rounds would need the firmware to
take part in the round handshake).  The bridge is on no robot's link, so ``--record`` belongs to
the runtimes (``swarm-sil --firmware c`` hands it to them).
"""

from __future__ import annotations

import contextlib
import math
import selectors
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.errors import ConfigError
from runtime.messages import NeighbourState, Record, RobotStatus, WheelCommand
from runtime.protocol import SIL_HOST
from sim_bridge.sil.fitl.physics_port import (
    DEFAULT_PHYSICS_PORT,
    RADIO,
    SENSE_ALIVE,
    SENSE_EPISODE_OVER,
    SENSE_LINK_CUT,
    SENSE_POSE_VALID,
    SENSE_RADIO,
    WHEELS_RUNTIME_HEARD,
    PhysicsPort,
    Sense,
    Wheels,
    check_physics_port,
)

if TYPE_CHECKING:
    from sim_bridge.sil.bridge import Bridge, WheelInput

__all__ = ["ExternalFirmware", "PhysicsPortSide"]

#: the statuses in which a firmware holds its wheels still (its watchdog, or shutting down)
_STOPPED = (int(RobotStatus.STOPPED_BY_TIMEOUT), int(RobotStatus.SHUTDOWN))


@dataclass
class ExternalFirmware:
    """One robot's firmware as the bridge sees it through the physics port."""

    robot_id: int
    axle_m: float
    latest: Wheels | None = None
    latest_at_s: float = -math.inf
    before_stop: Wheels | None = None  # the wheels the watchdog stopped
    reports: int = 0
    sent: int = 0
    missed: int = 0
    timeouts: int = 0
    duplicates: int = 0  # the firmware watches its own link; the bridge hears no heartbeat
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

    def wheel_input(self, tick_start_s: float, tau_s: float) -> WheelInput:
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
    def heard(self) -> bool:
        """The firmware heard its robot's runtime (a verified frame of it arrived)."""
        return self.latest is not None and bool(self.latest.flags & WHEELS_RUNTIME_HEARD)

    @property
    def status(self) -> RobotStatus:
        latest = self.latest
        return RobotStatus(latest.status) if latest is not None and latest.status <= 4 else RobotStatus.BOOTING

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
            "final_status": self.status.name if latest is not None and latest.status <= 4 else "UNKNOWN",
            "link": {},  # the robot's link is the firmware's, not the bridge's
            "physics": {"sense_sent": self.sent, "wheels_received": self.reports},
        }


class PhysicsPortSide:
    """Every robot's firmware on the physics port on 127.0.0.1 (see the module docstring)."""

    name = "external"
    lockstep = False

    def __init__(self, physics_port: int = DEFAULT_PHYSICS_PORT) -> None:
        self.physics_port = check_physics_port(physics_port)
        self.robots: list[ExternalFirmware] = []
        self.refused = 0  # handed-over frames that did not decode or verify
        self._port: PhysicsPort | None = None
        self._codecs: list[Any] = []  # MAVLink: robot k's codec for the radio it hands over
        self._bridge: Bridge | None = None

    def open(self, bridge: "Bridge") -> None:
        cfg = bridge.config
        if cfg.relay and bridge.plan.scheme != "mavlink":
            raise ConfigError("with --firmware external on CAN the twin's radio cannot ride the physics port: the "
                              "runtimes need a neighbour link of their own (--no-relay / --neighbour-link)")
        if cfg.record is not None:
            raise ConfigError("--record with --firmware external: the bridge is on no robot's link; record at the "
                              "runtimes (swarm-runtime --record; swarm-sil --firmware c --record does)")
        self._bridge = bridge
        self.robots = [ExternalFirmware(k + 1, bridge.contract.axle_length_m) for k in range(cfg.n_robots)]
        if cfg.relay:
            from runtime.links.mavlink_codec import MavlinkCodec
            from runtime.links.mavlink_signing import ReplayGuard, SigningConfig

            guard = ReplayGuard()
            signing = SigningConfig(cfg.signing_key) if cfg.signing_key is not None else None
            self._codecs = [MavlinkCodec("bridge", k + 1, signing=signing, contract=bridge.contract,
                                         replay_guard=guard) for k in range(cfg.n_robots)]
        self._port = PhysicsPort(self.physics_port)

    def pump(self, timeout_s: float) -> None:
        assert self._port is not None and self._bridge is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._port.fileno(), selectors.EVENT_READ)
            sel.select(timeout_s)
        now = time.monotonic()
        for kind, robot_id, msg in self._port.receive_all():
            if not 1 <= robot_id <= len(self.robots):
                continue
            k = robot_id - 1
            if kind == RADIO and isinstance(msg, bytes) and self._codecs:
                for item in self._codecs[k].feed(msg):  # its runtime's broadcast: onto the twin's radio
                    if isinstance(item, NeighbourState) and item.robot_id == robot_id:
                        self._bridge.route(k, item, now)
                    elif isinstance(item, Exception):
                        self.refused += 1
            elif isinstance(msg, Wheels):
                self.robots[k].take(msg, now)

    def send_frames(self, tick: int, sensing: Any, live: np.ndarray, cut: np.ndarray, *, over: bool = False) -> None:
        """Every robot's SENSE, a failed or cut-off one's included: the flags say so to its firmware."""
        assert self._port is not None and self._bridge is not None
        time_ms = int(round(tick * self._bridge.contract.tau_s * 1000.0))
        common = SENSE_POSE_VALID | (SENSE_RADIO if self._codecs else 0) | (SENSE_EPISODE_OVER if over else 0)
        for k, robot in enumerate(self.robots):
            flags = common | (SENSE_ALIVE if sensing.alive[k] else 0) | (SENSE_LINK_CUT if cut[k] else 0)
            pose = sensing.poses[k]
            sense = Sense(robot.robot_id, tick, time_ms, (float(pose[0]), float(pose[1]), float(pose[2])), flags,
                          tuple(float(d) for d in sensing.distances_m[k]))
            robot.sent += self._port.send_sense(sense)

    def send_heartbeats(self, seq: int, live: np.ndarray) -> None:
        """Nothing: each firmware sends its own heartbeats to its runtime."""

    def send_relays(self, k: int, records: Sequence[Record]) -> bool:
        assert self._port is not None
        ok = True
        for record in records:
            ok = self._port.send_radio(k + 1, self._codecs[k].encode(record)) and ok
        return ok

    def wheel_inputs(self, tick_start_s: float, tau_s: float) -> list[WheelInput]:
        return [r.wheel_input(tick_start_s, tau_s) for r in self.robots]

    def close(self, started: bool, cut: np.ndarray) -> None:
        """Every firmware shuts down (SENSE_EPISODE_OVER), whether or not the episode started."""
        if self._port is None:
            return
        if self._bridge is not None and self._bridge.env is not None:
            bridge = self._bridge
            with contextlib.suppress(Exception):
                self.send_frames(bridge.tick, bridge.sensing, bridge.live(bridge.tick), cut, over=True)
        self._port.close()
        self._port = None

    def summary(self) -> dict[str, Any]:
        address = f"physics port {SIL_HOST}:{self.physics_port}"
        return {
            "physics_malformed": self._port.malformed if self._port is not None else 0,
            "radio_refused": self.refused,
            "robots": [r.summary(address) for r in self.robots],
        }

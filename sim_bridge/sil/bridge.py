"""The SIL bridge: the firmware of every twin robot, and the radio between them.

The bridge owns a :class:`~sim_bridge.world.env.SwarmEnv` (twin + task + fault profile +
contract) and, for each robot id ``k`` (twin robot ``k - 1``), speaks the firmware side of
that robot's link: it sends a :class:`~runtime.messages.SensorFrame` every tick with the
readings and pose the environment observed (:attr:`SwarmEnv.sensing`: faulted, on the
contract's 1 cm grid) and receives :class:`~runtime.messages.WheelCommand`\\ s, which
step the twin through :meth:`SwarmEnv.step_velocities`.  Sensing, faults, discrepancy and
collisions therefore come from the one world code path the training environment uses.

The bridge is also the radio: runtimes send their :class:`~runtime.messages.NeighbourState`
on their firmware link, and the bridge relays each one to the robots the fault model's
``deliveries()`` says receive it (loss, range, failed robots), ``latency`` ticks late
(the state is held; its ``time_s`` is the sender's, so the receiver sees its true age).
The relayed record keeps the sender's ``robot_id``.  With ``relay=False`` the runtimes share a
neighbour link of their own (hardware style: ``mavlink:mcast:...``) and the bridge relays
nothing (real time only; no message faults can apply then).

Two modes (the protocol in ``docs`` / the lead's SIL protocol):

*Lockstep* (deterministic, faster than real time).  Tick ``t``: SensorFrame(seq=t) to every
live robot; wait for every expected robot's NeighbourState(t); relay the deliveries of tick
``t`` (the state stored from tick ``t - latency``); send each robot the round marker
``Heartbeat(seq=t, role=BRIDGE)``; wait for every expected robot's WheelCommand(t); step.
A robot that misses a deadline (``answer_timeout_s``) holds still that tick and is no
longer waited for until it is heard again, so a killed runtime costs one timeout and a
restarted one rejoins by itself.  With the ``none`` fault profile the run equals the
in-process :func:`training.evaluate.run_test` of the same policy and seed tick for tick.

*Real time*.  The twin steps every ``tau_s`` of the monotonic clock with each robot's latest
command.  Firmware timeout: a robot whose last WheelCommand is older than
``firmware_timeout_s`` stops (SensorFrame status ``STOPPED_BY_TIMEOUT``), at the exact
moment inside the tick (the twin's unicycle arc over a fraction ``f`` of a tick is the arc
of the command scaled by ``f``).  Neighbour states are relayed as they arrive with the
deliveries of the current tick; late ones are held ``latency`` ticks.  Ticks whose work
overran the period are counted (``overruns``).

Episode end and figures follow the evaluation protocol (``training/evaluate.py``):
``max_steps`` ticks, or *settled* (no robot centre moved more than ``settle_distance_m``
over ``settle_ticks`` ticks; ``steps_to_end`` is the last tick with motion), collisions
are contact onsets.  :class:`sim_bridge.world.episode.EpisodeMonitor` is that one definition, shared with ``swarm-eval``.

Departures and choices:

* A WheelCommand whose velocities equal a row of the contract's action table within the
  link's quantisation (MAVLink carries float32, CAN 0.1 mm/s) drives the twin with that
  row exactly, so a float32 link does not make SIL drift from the in-process run; any
  other command is used as sent.
* On CAN each robot has its own bus (like a robot's own CAN bus); the bridge hears its
  own multicast relays back and drops them by sender (``stats.filtered``).  CAN has no
  signing: a process on a robot's bus can command it.
* The runtime and the in-process environment both keep the newest state delivered from
  each neighbour until the contract calls it stale, so lockstep SIL equals in-process under
  ``none``, under latency and under message loss (hil_tests/test_faults.py).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import selectors
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.files import atomic_write_text
from runtime.links import Link, LinkError, open_link
from runtime.protocol import CAN_UDP_GROUP, FIRMWARE_TIMEOUT_S, HEARTBEAT_PERIOD_S, SIL_HOST, SIL_PORT_BASE, check_port_base, sil_firmware_address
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
from sim_bridge.world.env import EnvConfig, SwarmEnv, evaluation_seed
from sim_bridge.world.episode import SETTLE_DISTANCE_M, SETTLE_TICKS, EpisodeMonitor, evaluation_env_config
from sim_bridge.world.faults import FaultProfile, load_fault_profile
from sim_bridge.world.tasks import get_task
from sim_bridge.world.twin import MAX_ROBOTS, MIN_ROBOTS

__all__ = [
    "Bridge",
    "BridgeConfig",
    "EpisodeMonitor",
    "LinkPlan",
    "TickReport",
    "link_plan",
]

log = logging.getLogger(__name__)

#: how close (relative) a commanded velocity must be to an action-table row to be that row:
#: above float32 rounding (6e-8) and CAN's 0.1 mm/s on 40 mm/s (2.5e-3 would be too loose
#: for small rows, so the absolute part covers CAN's quantum)
_SNAP_REL = 1e-6
_SNAP_ABS_MPS = 0.6e-4
_SNAP_ABS_RADPS = 0.6e-3


# ---- addresses --------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkPlan:
    """Where each robot's firmware link lives, for the runtime's side and the bridge's.

    ``kind`` is ``mavlink`` (UDP on 127.0.0.1, the runtime sends to ``port_base + id``,
    the bridge listens there), ``can`` (each robot its own ``udp_multicast`` bus
    ``group:port_base + id``; both sides join it) or ``template``: a CAN address with
    ``{id}`` in it, the same for both sides (e.g. ``can:socketcan:vcan{id}``).
    """

    kind: str
    port_base: int | None = None
    group: str = CAN_UDP_GROUP
    template: str | None = None

    @property
    def scheme(self) -> str:
        return "mavlink" if self.kind == "mavlink" else "can"

    def runtime_address(self, robot_id: int) -> str:
        return self._address(robot_id, "runtime")

    def bridge_address(self, robot_id: int) -> str:
        return self._address(robot_id, "bridge")

    def _address(self, robot_id: int, side: str) -> str:
        if self.kind == "template":
            assert self.template is not None
            return self.template.format(id=robot_id)
        return sil_firmware_address(self.kind, robot_id, side, port_base=self.port_base, group=self.group)

    def ports(self, n_robots: int) -> list[int]:
        """The UDP ports robots 1..n use (empty for a template)."""
        if self.port_base is None:
            return []
        return [self.port_base + k for k in range(1, n_robots + 1)]

    def describe(self) -> str:
        if self.kind == "template":
            return f"{self.template} (one bus per robot)"
        if self.kind == "can":
            return f"can:udp_multicast:{self.group}:{self.port_base + 1}.. (one bus per robot)"
        return f"mavlink udp {SIL_HOST}:{self.port_base + 1}.."


def link_plan(link: str, port_base: int | None = None, n_robots: int = 1) -> LinkPlan:
    """The :class:`LinkPlan` of a ``--link`` value: ``mavlink``, ``can`` or a CAN template with ``{id}``."""
    text = link.strip()
    if text in ("mavlink", "can"):
        base = SIL_PORT_BASE[text] if port_base is None else port_base
        return LinkPlan(text, check_port_base(base, n_robots))
    if text.startswith("can:") and "{id}" in text:
        try:
            text.format(id=1)
        except (KeyError, IndexError, ValueError):
            raise ConfigError(f"link template {text!r} may only contain the placeholder {{id}}") from None
        return LinkPlan("template", None, template=text)
    raise ConfigError(
        f"unknown link {link!r}; valid: mavlink, can, or a CAN address template with {{id}} "
        "(e.g. can:socketcan:vcan{id}: one bus per robot)"
    )


# ---- configuration ------------------------------------------------------------------------------
@dataclass(frozen=True)
class BridgeConfig:
    """One bridge run.  ``seed`` is the *run* seed: the episode uses ``evaluation_seed(seed, n, 0)``.

    ``answer_timeout_s``: lockstep, how long to wait for each robot's NeighbourState and
    WheelCommand of a tick.  ``join_timeout_s``: how long to wait before tick 0 for every
    robot to be heard (0: start at once; robots that join later are served from then on).
    ``cut_links``: fault injection, ``(robot_id, tick)``: from that tick the robot's firmware
    link carries nothing either way (a cut cable).  ``stop_when_settled``: end the episode when
    the swarm settles (the evaluation protocol) instead of always running ``max_steps``.
    ``relay``: the bridge is the radio (default).  False: runtimes share a neighbour link of
    their own (hardware style), the bridge relays nothing; real time only, and the fault
    profile's message faults cannot apply.
    """

    task: str
    n_robots: int
    link: str = "mavlink"
    port_base: int | None = None
    lockstep: bool = False
    faults: str | FaultProfile = "none"
    seed: int = 0
    max_steps: int = 200
    stop_when_settled: bool = True
    settle_ticks: int = SETTLE_TICKS
    settle_distance_m: float = SETTLE_DISTANCE_M
    firmware_timeout_s: float = FIRMWARE_TIMEOUT_S  # the protocol's watchdog (docs/protocol.md)
    answer_timeout_s: float = 2.0
    join_timeout_s: float = 60.0
    signing_key: bytes | None = None
    cut_links: tuple[tuple[int, int], ...] = ()
    heartbeat_period_s: float = HEARTBEAT_PERIOD_S
    relay: bool = True

    def __post_init__(self) -> None:
        top = min(MAX_ROBOTS, MAX_ROBOT_ID)
        if isinstance(self.n_robots, bool) or not isinstance(self.n_robots, int) or not MIN_ROBOTS <= self.n_robots <= top:
            raise ConfigError(f"the twin runs {MIN_ROBOTS}..{top} robots; got {self.n_robots!r}")
        get_task(self.task).validate_robot_count(self.n_robots)
        link_plan(self.link, self.port_base, self.n_robots)
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ConfigError(f"max_steps must be an integer >= 1; got {self.max_steps!r}")
        for name in ("firmware_timeout_s", "answer_timeout_s"):
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) > 0):
                raise ConfigError(f"{name} must be > 0 seconds; got {getattr(self, name)!r}")
        if not (isinstance(self.join_timeout_s, (int, float)) and self.join_timeout_s >= 0):
            raise ConfigError(f"join_timeout_s must be >= 0 seconds; got {self.join_timeout_s!r}")
        if self.signing_key is not None and link_plan(self.link, self.port_base, self.n_robots).scheme != "mavlink":
            raise ConfigError("message signing exists on MAVLink only; use --link mavlink or drop the signing key")
        if not self.relay:
            profile = self.faults if isinstance(self.faults, FaultProfile) else load_fault_profile(self.faults)
            if self.lockstep:
                raise ConfigError("lockstep needs the bridge as the radio (its rounds include the neighbour states); "
                                  "drop the neighbour link or use real time")
            if profile.has_message_faults:
                raise ConfigError(f"fault profile {profile.name!r} has message faults, which only the bridge's radio "
                                  "applies; drop the neighbour link or use a profile without message faults")
        for robot_id, tick in self.cut_links:
            if not (isinstance(robot_id, int) and 1 <= robot_id <= self.n_robots and isinstance(tick, int) and tick >= 0):
                raise ConfigError(
                    f"a cut link is (robot id 1..{self.n_robots}, tick >= 0); got ({robot_id!r}, {tick!r})"
                )

    @property
    def plan(self) -> LinkPlan:
        return link_plan(self.link, self.port_base, self.n_robots)

    @property
    def env_seed(self) -> int:
        return evaluation_seed(self.seed, self.n_robots, 0)

    def env_config(self) -> EnvConfig:
        """The evaluation protocol's episode: never ends on collision, completion or divergence."""
        return evaluation_env_config(self.task, self.n_robots, self.max_steps, self.faults)


@dataclass(frozen=True)
class TickReport:
    """What one tick did (the bridge prints one line per tick from it)."""

    tick: int  # ticks completed (1 = after the first step)
    dt_total: float
    dt_per_robot: float
    answered: int  # robots whose WheelCommand drove this step
    live: int
    collisions: int  # contact onsets so far
    wall_s: float


@dataclass
class _Robot:
    """The bridge's state for one robot's firmware."""

    robot_id: int
    link: Link
    heard: bool = False  # any record heard since the start (or since it went silent)
    wait_from: int = 0  # lockstep: the first tick whose answers are waited for (heard before its frame)
    last_heard_s: float = -math.inf
    # lockstep: this tick's answers
    state_seq: int = -1
    command: WheelCommand | None = None
    # real time: the latest command and when it arrived
    latest: WheelCommand | None = None
    latest_at_s: float = -math.inf
    status: RobotStatus = RobotStatus.OK
    commands: int = 0
    missed: int = 0  # ticks its wheels did not follow a command (silent, or stopped by the firmware timeout)
    stale: int = 0  # answers for a tick already past
    send_errors: int = 0
    timeouts: int = 0  # firmware-timeout stops (real time) / silences (lockstep)


@dataclass
class _Radio:
    offered: int = 0  # (message, receiver) pairs among live robots
    delivered: int = 0
    lost: int = 0  # loss, range or a failed robot (the fault model's verdict)
    relayed: int = 0  # records actually sent by the bridge
    held: int = 0  # delivered with latency > 0
    missing: int = 0  # delivered by the model but the sender's state of that tick never came
    ages_ticks: dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "ages_ticks"}
        out["loss_fraction"] = self.lost / self.offered if self.offered else 0.0
        out["ages_ticks"] = {str(k): v for k, v in sorted(self.ages_ticks.items())}
        return out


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
        self._robots: list[_Robot] = []
        self._selector: selectors.BaseSelector | None = None
        self._unselectable: list[int] = []
        self._radio = _Radio()
        self._stop = threading.Event()
        self._monitor = EpisodeMonitor(contract, config.settle_ticks, config.settle_distance_m)
        self._cut_at = {robot_id - 1: tick for robot_id, tick in config.cut_links}
        self._tick = 0
        # per tick records for the summary
        self._dt_total: list[float] = []
        self._trajectory: list[list[list[float]]] = []
        self._actions: list[list[int]] = []
        self._answered: list[int] = []
        self._overruns = 0
        self._wall_s = 0.0
        self._join_s = 0.0
        self._end_reason: str | None = None
        self._initial_dt_per_robot = math.nan
        self._final_dt_per_robot = math.nan
        self._heartbeat_seq = 0
        self._started = False
        self._snap_v = np.array([row[0] for row in contract.action_table], dtype=np.float64)
        self._snap_w = np.array([row[1] for row in contract.action_table], dtype=np.float64)
        # lockstep relay history: tick -> [n] states the robots sent at that tick
        self._history: dict[int, list[NeighbourState | None]] = {}
        # real time: tick due -> [(receiver index, state)]; relays of the current receive round
        self._held: dict[int, list[tuple[int, NeighbourState]]] = {}
        self._outbox: dict[int, list[NeighbourState]] = {}

    # ---- lifetime ------------------------------------------------------------------------------
    def open(self) -> "Bridge":
        cfg = self.config
        n = cfg.n_robots
        profile = self._profile
        self.env = SwarmEnv(cfg.env_config(), self.contract)
        try:
            self.env.reset(seed=cfg.env_seed)
            self._selector = selectors.DefaultSelector()
            for k in range(n):
                robot_id = k + 1
                link = self._open_robot_link(robot_id)
                self._robots.append(_Robot(robot_id, link))
                fd = _fileno(link)
                if fd is None:
                    self._unselectable.append(k)
                else:
                    self._selector.register(fd, selectors.EVENT_READ, k)
        except BaseException:
            self.close()
            raise
        log.info("bridge open: %s, %d robots, %s, faults %s", cfg.task, n, self.plan.describe(), profile.name)
        return self

    def _open_robot_link(self, robot_id: int) -> Link:
        address = self.plan.bridge_address(robot_id)
        accept = _from_robot(robot_id)
        if self.plan.scheme == "mavlink":
            return open_link(address, role="bridge", signing_key=self.config.signing_key, accept=accept)
        return open_link(address, role="bridge", accept=accept)

    def close(self) -> None:
        for robot in self._robots:
            with contextlib.suppress(Exception):
                robot.link.close()
        self._robots = []
        if self._selector is not None:
            with contextlib.suppress(Exception):
                self._selector.close()
            self._selector = None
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

    def link_of(self, robot_id: int) -> Link:
        """The bridge's end of robot ``robot_id``'s firmware link (tests, diagnostics)."""
        return self._robots[robot_id - 1].link

    # ---- running -------------------------------------------------------------------------------
    def run(self, on_tick: Callable[[TickReport], None] | None = None) -> dict[str, Any]:
        """Run the episode; returns the summary (:meth:`summary`)."""
        if self.env is None:
            raise ConfigError("open the bridge (use it as a context manager) before run()")
        env = self.env
        start = env.sensing.poses
        self._initial_dt_per_robot = float(env.task.discrepancy(start[:, :2]).sum()) / env.n_robots
        self._final_dt_per_robot = self._initial_dt_per_robot
        self._monitor.start(env.sensing.poses)
        self._trajectory = [env.sensing.poses.tolist()]
        joining = time.monotonic()
        self._join()
        self._started = True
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

    # lockstep ---------------------------------------------------------------------------------
    def _run_lockstep(self, on_tick: Callable[[TickReport], None] | None, started: float) -> None:
        cfg = self.config
        env = self.env
        assert env is not None
        n = cfg.n_robots
        keep = self._profile.max_latency_ticks + 1
        while not self._stop.is_set():
            t = self._tick
            sensing = env.sensing
            live = self._live(t)
            for r in self._robots:
                r.state_seq, r.command = -1, None
            self._history[t] = [None] * n
            self._history.pop(t - keep, None)
            # 1. sensor frames
            time_s = t * self.contract.tau_s
            for k in np.flatnonzero(live).tolist():
                self._send(k, self._sensor_frame(k, t, time_s, sensing, RobotStatus.OK))
            # 2. every expected robot's state of tick t
            self._await(live, lambda r: r.state_seq == t, "NeighbourState", t)
            # 3. relay the deliveries of tick t, then the round marker
            self._relay_lockstep(t, live, sensing)
            for k in np.flatnonzero(live).tolist():
                self._send(k, Heartbeat(robot_id=k + 1, seq=t, role=Role.BRIDGE, status=RobotStatus.OK))
            # 4. every expected robot's command of tick t
            self._await(live, lambda r: r.command is not None, "WheelCommand", t)
            commands = [r.command if live[k] else None for k, r in enumerate(self._robots)]
            for k, r in enumerate(self._robots):
                if live[k] and r.command is None:
                    r.missed += 1
            # 5. step
            if self._step(commands, np.ones(n), on_tick, started):
                return

    def _await(self, live: np.ndarray, done: Callable[[_Robot], bool], what: str, tick: int) -> None:
        """Pump until every live robot that is heard has ``done``, or the answer timeout."""
        deadline = time.monotonic() + self.config.answer_timeout_s
        while not self._stop.is_set():
            waiting = [
                r for k, r in enumerate(self._robots) if live[k] and r.heard and r.wait_from <= tick and not done(r)
            ]
            if not waiting:
                return
            now = time.monotonic()
            if now >= deadline:
                for r in waiting:
                    # not waited for again until it is heard: a dead runtime costs one timeout
                    r.heard = False
                    r.timeouts += 1
                    log.warning("robot %d sent no %s for tick %d within %.1f s; it holds still until heard again",
                                r.robot_id, what, tick, self.config.answer_timeout_s)
                return
            self._pump(deadline - now)

    def _relay_lockstep(self, t: int, live: np.ndarray, sensing: Any) -> None:
        delivered = sensing.delivered & live[:, None] & live[None, :]
        self._count_offered(live, delivered)
        receivers, senders = np.nonzero(delivered)
        for i, j in zip(receivers.tolist(), senders.tolist()):
            lag = int(sensing.latency_ticks[i, j])
            states = self._history.get(t - lag)
            state = states[j] if states is not None else None
            if state is None:
                self._radio.missing += 1
                continue
            if lag:
                self._radio.held += 1
            self._radio.ages_ticks[lag] = self._radio.ages_ticks.get(lag, 0) + 1
            if self._send(i, state):
                self._radio.relayed += 1

    def _count_offered(self, live: np.ndarray, delivered: np.ndarray) -> None:
        m = int(live.sum())
        offered = m * (m - 1)
        got = int(delivered.sum())
        self._radio.offered += offered
        self._radio.delivered += got
        self._radio.lost += offered - got

    # real time ---------------------------------------------------------------------------------
    def _run_realtime(self, on_tick: Callable[[TickReport], None] | None, started: float) -> None:
        cfg = self.config
        env = self.env
        assert env is not None
        tau = self.contract.tau_s
        n = cfg.n_robots
        tick_start = time.monotonic()
        next_heartbeat = tick_start
        self._send_frames(tick_start)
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
            commands: list[WheelCommand | None] = []
            fraction = np.zeros(n)
            for k, r in enumerate(self._robots):
                # a cut link stops commands arriving, not the wheels: the firmware timeout does that
                if r.latest is None:
                    commands.append(None)
                    r.missed += 1
                    continue
                f = (r.latest_at_s + cfg.firmware_timeout_s - tick_start) / tau
                fraction[k] = min(1.0, max(0.0, f))
                if f < 1.0:
                    if r.status is not RobotStatus.STOPPED_BY_TIMEOUT:
                        r.timeouts += 1
                        log.info("robot %d: no WheelCommand for %.2f s, wheels stopped", r.robot_id, cfg.firmware_timeout_s)
                    r.status = RobotStatus.STOPPED_BY_TIMEOUT
                    if f <= 0.0:
                        r.missed += 1
                else:
                    r.status = RobotStatus.OK
                commands.append(r.latest if f > 0.0 else None)
            if self._step(commands, fraction, on_tick, started):
                return
            # the next tick starts at the boundary, not when we got here: the twin keeps wall time
            tick_start = boundary if now - boundary < tau else now
            for i, state in self._held.pop(self._tick, []):
                if self._live(self._tick)[i] and self._send(i, state):
                    self._radio.relayed += 1
            self._send_frames(tick_start)

    def _send_frames(self, tick_start: float) -> None:
        env = self.env
        assert env is not None
        t = self._tick
        sensing = env.sensing
        live = self._live(t)
        time_s = t * self.contract.tau_s
        for k in np.flatnonzero(live).tolist():
            self._send(k, self._sensor_frame(k, t, time_s, sensing, self._robots[k].status))
        if self.config.relay:
            self._count_offered(live, sensing.delivered & live[:, None] & live[None, :])

    def _send_heartbeats(self) -> None:
        live = self._live(self._tick)
        for k in np.flatnonzero(live).tolist():
            r = self._robots[k]
            self._send(k, Heartbeat(robot_id=r.robot_id, seq=self._heartbeat_seq, role=Role.FIRMWARE, status=r.status))
        self._heartbeat_seq += 1

    def _relay_realtime(self, j: int, state: NeighbourState) -> None:
        env = self.env
        assert env is not None
        sensing = env.sensing
        live = self._live(self._tick)
        if not live[j]:
            return
        receivers = np.flatnonzero(sensing.delivered[:, j] & live)
        for i in receivers.tolist():
            lag = int(sensing.latency_ticks[i, j])
            self._radio.ages_ticks[lag] = self._radio.ages_ticks.get(lag, 0) + 1
            if lag:
                self._radio.held += 1
                self._held.setdefault(self._tick + lag, []).append((i, state))
            else:
                self._outbox.setdefault(i, []).append(state)

    def _flush_outbox(self) -> None:
        """Send the relays gathered in one receive round, receiver by receiver.

        Back to back per receiver: its process wakes once for the batch instead of once per
        state (on a machine running every runtime, each wake-up can preempt the bridge).
        """
        outbox, self._outbox = self._outbox, {}
        for i, states in outbox.items():
            for state in states:
                if self._send(i, state):
                    self._radio.relayed += 1

    # shared ---------------------------------------------------------------------------------------
    def _step(
        self,
        commands: list[WheelCommand | None],
        fraction: np.ndarray,
        on_tick: Callable[[TickReport], None] | None,
        started: float,
    ) -> bool:
        """Step the twin with the commands; True when the episode is over."""
        env = self.env
        assert env is not None
        n = len(commands)
        v = np.zeros(n)
        w = np.zeros(n)
        actions = np.full(n, -1, dtype=np.int64)
        logged = [-1] * n
        for k, cmd in enumerate(commands):
            if cmd is None:
                continue
            v[k], w[k] = self._snap(cmd)
            if 0 <= cmd.action < self.contract.n_actions:
                actions[k] = cmd.action
            logged[k] = cmd.action
        v *= fraction
        w *= fraction
        _, _, truncated, info = env.step_velocities(v, w, actions)
        self._tick += 1
        poses = info["poses"]
        settled = self._monitor.update(self._tick, poses)
        self._final_dt_per_robot = info["discrepancy_per_robot"]
        self._dt_total.append(info["total_discrepancy"])
        self._trajectory.append(poses.tolist())
        self._actions.append(logged)
        answered = sum(c is not None for c in commands)
        self._answered.append(answered)
        if on_tick is not None:
            on_tick(TickReport(
                tick=self._tick, dt_total=info["total_discrepancy"], dt_per_robot=info["discrepancy_per_robot"],
                answered=answered, live=int(self._live(self._tick - 1).sum()), collisions=self._monitor.collisions,
                wall_s=time.monotonic() - started,
            ))
        if settled and self.config.stop_when_settled:
            self._end_reason = "settled"
            return True
        if truncated:
            self._end_reason = "step_limit"
            return True
        return False

    def _snap(self, cmd: WheelCommand) -> tuple[float, float]:
        """An action-table row the command equals within link quantisation, else the command."""
        dv = np.abs(self._snap_v - cmd.linear_mps)
        dw = np.abs(self._snap_w - cmd.angular_radps)
        ok = (dv <= _SNAP_ABS_MPS + _SNAP_REL * np.abs(self._snap_v)) & (
            dw <= _SNAP_ABS_RADPS + _SNAP_REL * np.abs(self._snap_w)
        )
        if 0 <= cmd.action < len(ok) and ok[cmd.action]:
            return float(self._snap_v[cmd.action]), float(self._snap_w[cmd.action])
        if ok.any():
            row = int(np.flatnonzero(ok)[0])
            return float(self._snap_v[row]), float(self._snap_w[row])
        return float(cmd.linear_mps), float(cmd.angular_radps)

    def _sensor_frame(self, k: int, t: int, time_s: float, sensing: Any, status: RobotStatus) -> SensorFrame:
        pose = sensing.poses[k]
        return SensorFrame(
            robot_id=k + 1,
            seq=t,
            time_s=time_s,
            readings_m=tuple(sensing.distances_m[k].tolist()),
            pose=(float(pose[0]), float(pose[1]), float(pose[2])),
            pose_valid=True,
            status=status,
        )

    def _send(self, k: int, record: Record) -> bool:
        r = self._robots[k]
        try:
            r.link.send(record)
            return True
        except LinkError as exc:
            r.send_errors += 1
            if r.send_errors == 1 or r.send_errors % 100 == 0:
                log.warning("robot %d: send failed (%d so far): %s", r.robot_id, r.send_errors, exc)
            return False

    def _pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for traffic on any link; handle everything that arrived."""
        timeout_s = max(0.0, timeout_s)
        ready: Iterable[int]
        if self._selector is not None and not self._unselectable:
            events = self._selector.select(timeout_s)
            ready = [key.data for key, _ in events]
        else:
            ready = range(len(self._robots))
            if timeout_s:
                time.sleep(min(timeout_s, 0.001))
        for k in ready:
            r = self._robots[k]
            try:
                records = r.link.recv_all()
            except LinkError as exc:
                r.send_errors += 1
                log.warning("robot %d: receive failed: %s", r.robot_id, exc)
                continue
            for record in records:
                self._on_record(k, record)
        if self._outbox:
            self._flush_outbox()

    def _on_record(self, k: int, record: Record) -> None:
        r = self._robots[k]
        now = time.monotonic()
        if k in self._cut_at and self._tick >= self._cut_at[k]:
            return  # the cable is cut: nothing arrives
        if self.env is not None and not self.env.sensing.alive[k]:
            return  # a failed robot's firmware hears nothing
        if not r.heard:
            if self._tick > 0:
                log.info("robot %d heard (again) at tick %d", r.robot_id, self._tick)
            r.heard = True
            # it cannot have this tick's frame: wait for its answers from the next tick on
            r.wait_from = self._tick + 1 if self._tick > 0 or self._started else 0
        r.last_heard_s = now
        if isinstance(record, WheelCommand):
            r.commands += 1
            if self.config.lockstep:
                if record.seq == self._tick:
                    r.command = record
                else:
                    r.stale += 1
            else:
                r.latest, r.latest_at_s = record, now
        elif isinstance(record, NeighbourState):
            if self.config.lockstep:
                states = self._history.get(record.seq)
                if states is not None:
                    states[k] = record
                if record.seq == self._tick:
                    r.state_seq = record.seq
                elif record.seq < self._tick:
                    r.stale += 1
            elif self.config.relay:
                self._relay_realtime(k, record)

    # ---- results -------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Everything the run measured, JSON-ready (per tick arrays included)."""
        cfg = self.config
        robots = []
        for r in self._robots:
            robots.append({
                "robot_id": r.robot_id,
                "address": self.plan.bridge_address(r.robot_id),
                "commands": r.commands,
                "missed_ticks": r.missed,
                "timeouts": r.timeouts,
                "stale": r.stale,
                "send_errors": r.send_errors,
                "final_status": r.status.name,
                "link": r.link.stats.as_dict(),
            })
        return {
            "kind": "swarm-sim summary",
            "task": cfg.task,
            "n_robots": cfg.n_robots,
            "mode": "lockstep" if cfg.lockstep else "realtime",
            "link": cfg.link,
            "link_plan": self.plan.describe(),
            "faults": self._profile.name,
            "seed": cfg.seed,
            "env_seed": cfg.env_seed,
            "signing": cfg.signing_key is not None,
            "radio_by": "bridge" if cfg.relay else "the runtimes' own neighbour link",
            "max_steps": cfg.max_steps,
            "steps": self._tick,
            "end_reason": self._end_reason,
            "settled": self._monitor.settled,
            "steps_to_end": self._monitor.steps_to_end if self._monitor.settled else self._tick,
            "initial_dt_per_robot": self._initial_dt_per_robot,
            "final_dt_per_robot": self._final_dt_per_robot,
            "collisions": self._monitor.collisions,
            "join_s": self._join_s,
            "wall_s": self._wall_s,
            "ticks_per_s": self._tick / self._wall_s if self._wall_s > 0 else 0.0,
            "overruns": self._overruns,
            "cut_links": [list(c) for c in cfg.cut_links],
            "radio": self._radio.as_dict(),
            "robots": robots,
            "dt_total": self._dt_total,
            "answered": self._answered,
            "actions": self._actions,
            "trajectory": self._trajectory,
        }


def write_summary(path: str | Path, summary: dict[str, Any]) -> None:
    """The summary as JSON, atomically (``inf``/``nan`` written as strings)."""
    atomic_write_text(path, json.dumps(_jsonable(summary), indent=1))


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _from_robot(robot_id: int) -> Callable[[Record], bool]:
    """Accept only what robot ``robot_id``'s runtime sends (drops our own CAN relays heard back)."""

    def accept(record: Record) -> bool:
        return record.robot_id == robot_id

    return accept


def _fileno(link: Link) -> int | None:
    """A file descriptor that is readable when ``link`` has traffic, or None (then the bridge polls)."""
    fd = link.fileno()
    return fd if fd >= 0 else None

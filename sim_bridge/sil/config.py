"""Configuration of a bridge run and where each robot's firmware link lives (:class:`LinkPlan`).

The local SIL layout itself (ports ``base + robot id``, the CAN group, the host) is defined once
in :mod:`runtime.protocol`; a :class:`LinkPlan` applies it, or a user's CAN address template,
to both sides of every robot's link.
"""

from __future__ import annotations

import errno
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError
from runtime.messages import MAX_ROBOT_ID
from runtime.protocol import CAN_UDP_GROUP, FIRMWARE_TIMEOUT_S, HEARTBEAT_PERIOD_S, SIL_HOST, SIL_PORT_BASE, bracket_host, check_port_base, sil_firmware_address
from sim_bridge.world.env import EnvConfig, evaluation_seed
from sim_bridge.world.episode import SETTLE_DISTANCE_M, SETTLE_TICKS, evaluation_env_config
from sim_bridge.world.faults import FaultProfile, load_fault_profile
from sim_bridge.world.tasks import get_task
from sim_bridge.world.twin import MAX_ROBOTS, MIN_ROBOTS

if TYPE_CHECKING:
    from runtime.links import Link

__all__ = ["BridgeConfig", "LinkPlan", "SilConfig", "link_plan", "check_listen_host", "free_port_base",
           "WILDCARD_HOSTS"]

#: A robot id placeholder in a CAN link template: ``{id}``, or with a format spec (``{id:02d}``).
_ID_FIELD = re.compile(r"\{id(?::[^{}]*)?\}")
#: Listen addresses meaning "every interface of this machine" (a runtime here reaches them on loopback).
WILDCARD_HOSTS = {"0.0.0.0": SIL_HOST, "::": "::1"}


def check_listen_host(host: str) -> str:
    """``host`` if this machine can listen on it (one of its own addresses, or a wildcard); else a one-line ConfigError."""
    try:
        family, _, _, _, sockaddr = socket.getaddrinfo(host, 0, type=socket.SOCK_DGRAM)[0]
    except (socket.gaierror, UnicodeError):
        raise ConfigError(f"--listen {host!r}: no such host; give an address of this machine "
                          "(or 0.0.0.0 for all of them)") from None
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(sockaddr)  # port 0: only asks whether the address is ours
        except OSError as exc:
            if exc.errno == errno.EADDRNOTAVAIL:
                raise ConfigError(f"--listen {host}: this machine has no such address; give one of its own "
                                  "(ip addr shows them) or 0.0.0.0 for all of them") from None
            raise ConfigError(f"--listen {host}: cannot listen there: {exc.strerror or exc}") from None
    return host


# ---- addresses --------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkPlan:
    """Where each robot's firmware link lives, for the runtime's side and the bridge's.

    ``kind`` is ``mavlink`` (UDP: the bridge listens on ``listen_host:port_base + id``,
    127.0.0.1 unless ``swarm-sim --listen`` says otherwise; a runtime on this machine sends
    there, or to loopback when the bridge listens on every interface), ``can`` (each robot
    its own ``udp_multicast`` bus ``group:port_base + id``; both sides join it) or
    ``template``: a CAN address with ``{id}`` in it, the same for both sides (e.g.
    ``can:socketcan:vcan{id}``).
    """

    kind: str
    port_base: int | None = None
    group: str = CAN_UDP_GROUP
    template: str | None = None
    listen_host: str = SIL_HOST

    @property
    def connect_host(self) -> str:
        """Where a runtime on this machine sends: the listen address (loopback for a wildcard)."""
        return WILDCARD_HOSTS.get(self.listen_host, self.listen_host)

    @property
    def scheme(self) -> str:
        return "mavlink" if self.kind == "mavlink" else "can"

    def runtime_address(self, robot_id: int) -> str:
        return self._address(robot_id, "runtime")

    def bridge_address(self, robot_id: int) -> str:
        return self._address(robot_id, "bridge")

    def open_bridge_link(self, robot_id: int, *, signing_key: Any = None, record: str | Path | None = None) -> "Link":
        """The bridge's end of robot ``robot_id``'s firmware link (with ``record``: writing its own file)."""
        from runtime.links import open_link
        from runtime.recording import record_link

        def from_robot(record_: Any) -> bool:  # drops our own CAN relays heard back
            return record_.robot_id == robot_id

        address = self.bridge_address(robot_id)
        if self.scheme == "mavlink":
            # robot_id: this link answers (and pins its reply address to) only that robot's runtime
            link = open_link(address, role="bridge", robot_id=robot_id, signing_key=signing_key, accept=from_robot)
        else:  # the swarm key signs MAVLink and authenticates CAN alike
            link = open_link(address, role="bridge", signing_key=signing_key, accept=from_robot)
        # with --record, each robot's link writes its own file (record_link leaves it as is without)
        return record_link(link, record, robot_id=robot_id)

    def _address(self, robot_id: int, side: str) -> str:
        if self.kind == "template":
            assert self.template is not None
            return self.template.format(id=robot_id)
        host = self.listen_host if side == "bridge" else self.connect_host
        return sil_firmware_address(self.kind, robot_id, side, port_base=self.port_base, group=self.group, host=host)

    def ports(self, n_robots: int) -> list[int]:
        """The UDP ports robots 1..n use (empty for a template)."""
        if self.port_base is None:
            return []
        return [self.port_base + k for k in range(1, n_robots + 1)]

    def describe(self) -> str:
        if self.kind == "template":
            return f"{self.template} (one bus per robot)"
        if self.kind == "can":
            return f"can:udp_multicast:{bracket_host(self.group)}:{self.port_base + 1}.. (one bus per robot)"
        return f"mavlink udp {self.listen_host}:{self.port_base + 1}.."


def link_plan(link: str, port_base: int | None = None, n_robots: int = 1, listen_host: str = SIL_HOST) -> LinkPlan:
    """The :class:`LinkPlan` of a ``--link`` value: ``mavlink``, ``can`` or a CAN template with ``{id}``.

    ``listen_host`` (``--listen``): where a MAVLink bridge listens; checked to be this machine's.
    """
    text = link.strip()
    if listen_host != SIL_HOST and text != "mavlink":
        raise ConfigError(f"--listen applies to --link mavlink; a CAN bus ({text}) is a multicast group or an "
                          "interface that every machine on it shares, nothing to listen on")
    if text in ("mavlink", "can"):
        base = SIL_PORT_BASE[text] if port_base is None else port_base
        if text == "mavlink" and listen_host != SIL_HOST:
            return LinkPlan(text, check_port_base(base, n_robots), listen_host=check_listen_host(listen_host))
        return LinkPlan(text, check_port_base(base, n_robots))
    if text.startswith("can:") and _ID_FIELD.search(text):
        try:
            text.format(id=1)
        except (KeyError, IndexError, ValueError):
            raise ConfigError(f"link template {text!r} may only contain the placeholder {{id}} "
                              "(with a format, e.g. {id:02d})") from None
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
    profile's message faults cannot apply.  ``record``: record every robot's link, one file
    per robot (:func:`runtime.recording.robot_recording_path`: ``sil.tlog`` ->
    ``sil.robot1.tlog``, ...), for ``swarm-replay``.  ``listen_host``: where a MAVLink bridge's
    robot links listen (``swarm-sim --listen``; default 127.0.0.1, this machine only).
    ``faults``: the fault profile; a preset name or a ``.toml`` path is loaded here, once.
    """

    task: str
    n_robots: int
    link: str = "mavlink"
    port_base: int | None = None
    lockstep: bool = False
    faults: FaultProfile = field(default_factory=lambda: load_fault_profile("none"))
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
    record: Path | None = None
    listen_host: str = SIL_HOST

    def __post_init__(self) -> None:
        if not isinstance(self.faults, FaultProfile):  # every later use reads the resolved profile
            object.__setattr__(self, "faults", load_fault_profile(self.faults))
        top = min(MAX_ROBOTS, MAX_ROBOT_ID)
        if isinstance(self.n_robots, bool) or not isinstance(self.n_robots, int) or not MIN_ROBOTS <= self.n_robots <= top:
            raise ConfigError(f"the twin runs {MIN_ROBOTS}..{top} robots; got {self.n_robots!r}")
        get_task(self.task).validate_robot_count(self.n_robots)
        link_plan(self.link, self.port_base, self.n_robots, self.listen_host)
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ConfigError(f"max_steps must be an integer >= 1; got {self.max_steps!r}")
        for name in ("firmware_timeout_s", "answer_timeout_s"):
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) > 0):
                raise ConfigError(f"{name} must be > 0 seconds; got {getattr(self, name)!r}")
        if not (isinstance(self.join_timeout_s, (int, float)) and self.join_timeout_s >= 0):
            raise ConfigError(f"join_timeout_s must be >= 0 seconds; got {self.join_timeout_s!r}")
        if self.signing_key is not None and (not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32):
            raise ConfigError("the signing key (the swarm key: MAVLink signing, CAN authentication) must be 32 bytes")
        if not self.relay:
            if self.lockstep:
                raise ConfigError("lockstep needs the bridge as the radio (its rounds include the neighbour states); "
                                  "drop the neighbour link or use real time")
            if self.faults.has_message_faults:
                raise ConfigError(f"fault profile {self.faults.name!r} has message faults, which only the bridge's radio "
                                  "applies; drop the neighbour link or use a profile without message faults")
        for robot_id, tick in self.cut_links:
            if not (isinstance(robot_id, int) and 1 <= robot_id <= self.n_robots and isinstance(tick, int) and tick >= 0):
                raise ConfigError(
                    f"a cut link is (robot id 1..{self.n_robots}, tick >= 0); got ({robot_id!r}, {tick!r})"
                )

    @property
    def plan(self) -> LinkPlan:
        return link_plan(self.link, self.port_base, self.n_robots, self.listen_host)

    @property
    def env_seed(self) -> int:
        return evaluation_seed(self.seed, self.n_robots, 0)

    def env_config(self) -> EnvConfig:
        """The evaluation protocol's episode: never ends on collision, completion or divergence."""
        return evaluation_env_config(self.task, self.n_robots, self.max_steps, self.faults)

    def describe(self) -> dict[str, Any]:
        """The run's settings as they open its summary (JSON-ready; the signing key itself is left out)."""
        return {
            "task": self.task,
            "n_robots": self.n_robots,
            "mode": "lockstep" if self.lockstep else "realtime",
            "link": self.link,
            "link_plan": self.plan.describe(),
            "faults": self.faults.name,
            "seed": self.seed,
            "env_seed": self.env_seed,
            "signing": self.signing_key is not None,
            "radio_by": "bridge" if self.relay else "the runtimes' own neighbour link",
            "max_steps": self.max_steps,
            "cut_links": [list(c) for c in self.cut_links],
        }


@dataclass(frozen=True)
class SilConfig:
    """One SIL episode.  ``seed`` is the run seed (the episode is test 0 of ``swarm-eval --seed``).

    ``kill`` / ``restart`` / ``cut_links``: ``(robot_id, tick)`` pairs (see
    :mod:`sim_bridge.sil.launcher`).  ``timeout_s``: wall-clock limit of the whole run (None: a limit from the
    step count).  ``work_dir``: where logs go (None: a temporary folder, removed unless
    ``keep_logs``).  ``answer_timeout_s``: lockstep, the bridge's wait for each robot's
    answers; runtimes get a lockstep timeout above twice it.  ``neighbour_link``: runtimes
    broadcast their NeighbourStates on this shared link (e.g. ``mavlink:mcast:[ff11::239:0:0:0]:14550``)
    instead of through the bridge's radio (real time, no message faults).  ``runtime_log``:
    runtimes write their per-tick JSONL (the latency figures come from it).
    """

    task: str = "dispersion"
    n_robots: int = 7
    link: str = "mavlink"
    faults: str = "none"
    steps: int = 200
    seed: int = 0
    lockstep: bool = False
    model: Path | str | None = None  # an ONNX file, a C export folder, a rule: name, or None (the shipped policy)
    port_base: int | None = None
    signing_key_file: Path | None = None
    kill: tuple[tuple[int, int], ...] = ()
    restart: tuple[tuple[int, int], ...] = ()
    cut_links: tuple[tuple[int, int], ...] = ()
    stop_when_settled: bool = True
    answer_timeout_s: float = 2.0
    join_timeout_s: float = 120.0
    timeout_s: float | None = None
    work_dir: Path | None = None
    keep_logs: bool = False
    neighbour_link: str | None = None
    runtime_log: bool = True
    guard: bool | str = True  # the runtimes' safety guard: True/"on", False/"off" or "fallback" (swarm-runtime --guard)
    record: Path | None = None  # the bridge records each robot's link (runtime.recording; one file per robot)
    live_view: str | None = None  # the bridge serves its live top view at HOST:PORT (sim_bridge.sil.views.live_view)
    mcap: Path | None = None  # the bridge records the run as MCAP (sim_bridge.sil.views.mcap_log)
    listen_host: str = SIL_HOST  # where the bridge's MAVLink robot links listen (swarm-sim --listen)
    gcs: tuple[str, ...] = ()  # the bridge's ground-station feeds (sim_bridge.sil.views.ground_station)
    origin: str | None = None  # LAT,LON of the world origin on the ground station's map (with gcs)
    firmware: str = "emulated"  # "c": the reference C firmware in the loop (sim_bridge.sil.fitl.c_firmware)

    @property
    def plan(self) -> LinkPlan:
        return link_plan(self.link, self.port_base, self.n_robots, self.listen_host)

    def bridge_config(self, faults: FaultProfile, signing_key: bytes | None = None) -> BridgeConfig:
        """The bridge's part, with the fault profile ``faults`` (resolved once, by the preflight)."""
        return BridgeConfig(
            task=self.task, n_robots=self.n_robots, link=self.link, port_base=self.port_base,
            lockstep=self.lockstep, faults=faults, seed=self.seed, max_steps=self.steps,
            stop_when_settled=self.stop_when_settled, answer_timeout_s=self.answer_timeout_s,
            join_timeout_s=self.join_timeout_s, signing_key=signing_key, cut_links=self.cut_links,
            relay=self.neighbour_link is None, listen_host=self.listen_host,
        )

    @property
    def wall_limit_s(self) -> float:
        if self.timeout_s is not None:
            return self.timeout_s
        per_tick = 1.0 if self.lockstep else CONTRACT_V1.tau_s * 1.5
        return self.join_timeout_s + 60.0 + self.steps * per_tick




def free_port_base(n_robots: int, *, low: int = 20000, high: int = 60000, attempts: int = 200, step: int = 1,
                   first: int = 1) -> int:
    """A port base (a multiple of ``step``) whose ports base+first..base+n are free on the SIL host now (tests)."""
    rng = np.random.default_rng()
    for _ in range(attempts):
        base = int(rng.integers(-(-low // step), (high - n_robots - 1) // step)) * step
        socks: list[socket.socket] = []
        try:
            for port in range(base + first, base + n_robots + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((SIL_HOST, port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    from runtime.links import LinkError

    raise LinkError(f"no free block of {n_robots} UDP ports found in {low}..{high}")

"""Configuration of a bridge run and where each robot's firmware link lives (:class:`LinkPlan`).

The local SIL layout itself (ports ``base + robot id``, the CAN group, the host) is defined once
in :mod:`runtime.protocol`; a :class:`LinkPlan` applies it, or a user's CAN address template,
to both sides of every robot's link.
"""

from __future__ import annotations

import errno
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.errors import ConfigError
from runtime.messages import MAX_ROBOT_ID
from runtime.protocol import CAN_UDP_GROUP, FIRMWARE_TIMEOUT_S, HEARTBEAT_PERIOD_S, SIL_HOST, SIL_PORT_BASE, check_port_base, sil_firmware_address
from sim_bridge.world.env import EnvConfig, evaluation_seed
from sim_bridge.world.episode import SETTLE_DISTANCE_M, SETTLE_TICKS, evaluation_env_config
from sim_bridge.world.faults import FaultProfile, load_fault_profile
from sim_bridge.world.tasks import get_task
from sim_bridge.world.twin import MAX_ROBOTS, MIN_ROBOTS

if TYPE_CHECKING:
    from runtime.links import Link

__all__ = ["BridgeConfig", "LinkPlan", "link_plan", "check_listen_host", "WILDCARD_HOSTS"]

#: Listen addresses meaning "every interface of this machine" (a runtime here reaches them on loopback).
WILDCARD_HOSTS = {"0.0.0.0": "127.0.0.1", "::": "::1"}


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
            return f"can:udp_multicast:{self.group}:{self.port_base + 1}.. (one bus per robot)"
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
    profile's message faults cannot apply.  ``record``: record every robot's link, one file
    per robot (:func:`runtime.recording.robot_recording_path`: ``sil.tlog`` ->
    ``sil.robot1.tlog``, ...), for ``swarm-replay``.  ``listen_host``: where a MAVLink bridge's
    robot links listen (``swarm-sim --listen``; default 127.0.0.1, this machine only).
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
    record: Path | None = None
    listen_host: str = SIL_HOST

    def __post_init__(self) -> None:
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
        return link_plan(self.link, self.port_base, self.n_robots, self.listen_host)

    @property
    def env_seed(self) -> int:
        return evaluation_seed(self.seed, self.n_robots, 0)

    def env_config(self) -> EnvConfig:
        """The evaluation protocol's episode: never ends on collision, completion or divergence."""
        return evaluation_env_config(self.task, self.n_robots, self.max_steps, self.faults)

    def describe(self, faults_name: str) -> dict[str, Any]:
        """The run's settings as they open its summary (JSON-ready; the signing key itself is left out)."""
        return {
            "task": self.task,
            "n_robots": self.n_robots,
            "mode": "lockstep" if self.lockstep else "realtime",
            "link": self.link,
            "link_plan": self.plan.describe(),
            "faults": faults_name,
            "seed": self.seed,
            "env_seed": self.env_seed,
            "signing": self.signing_key is not None,
            "radio_by": "bridge" if self.relay else "the runtimes' own neighbour link",
            "max_steps": self.max_steps,
            "cut_links": [list(c) for c in self.cut_links],
        }

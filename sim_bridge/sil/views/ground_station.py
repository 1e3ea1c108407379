"""The bridge's ground-station feed: every robot as a vehicle a ground station lists and maps.

``swarm-sim --gcs ADDR`` (repeatable; ``swarm-sil`` passes it on) opens one MAVLink link per
address and sends there what each robot's firmware would tell a ground station -- ArduPilot
SITL's convention of an extra output (``--out udp:127.0.0.1:14550``) for the ground station,
beside the links the vehicle is driven on:

* every second, each robot's firmware HEARTBEAT (system id = robot id, component 1,
  ``MAV_TYPE_GROUND_ROVER``, mode GUIDED, armed while it drives; ``docs/protocol_mavlink.md``
  section 5.1): BOOT until the episode starts, FAULT for a robot the fault model failed,
  POWEROFF once the episode is over;
* five times a second (the twin's tick, in wall time, whatever the lockstep pace), each
  robot's ``LOCAL_POSITION_NED`` and ``ATTITUDE`` (the world frame as NED, as in a
  SensorFrame) and, with an ``--origin``, ``GLOBAL_POSITION_INT`` (flat-earth around it,
  :mod:`runtime.links.mavlink_geo`), so the robots stand on the map;
* when the episode ends, one ``STATUSTEXT`` per robot ("episode over: settled after 57 ticks").

Typical addresses: ``mavlink:udpout:127.0.0.1:14550`` (QGroundControl and MAVProxy listen
there by default) or ``mavlink:tcpin:0.0.0.0:5760`` (a ground station connects, as to
ArduPilot SITL).  The feed only talks: what a ground station sends is read and dropped, never
acted on (the robots are driven by their runtimes), so it is not signed.

A :class:`GroundStationFeed` is a bridge observer (:class:`sim_bridge.sil.views.observe.TickObserver`):
:meth:`observe` keeps the latest tick's snapshot and returns at once; a thread of its own sends,
so a slow network never holds the bridge.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.links import Link, LinkBusy, LinkError, open_link
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_geo import GeoOrigin
from runtime.messages import Heartbeat, RobotStatus, Role
from runtime.protocol import HEARTBEAT_PERIOD_S, MAVLINK_COMPONENT_FIRMWARE

__all__ = ["GroundStationFeed", "check_gcs_address"]

log = logging.getLogger(__name__)

#: The MAVLink address kinds a feed can send on before anyone spoke to it (not ``udpin``).
FEED_KINDS = ("udpout", "udpbcast", "mcast", "tcp", "tcpin", "serial")


def check_gcs_address(address: str) -> str:
    """``address`` if a feed can send on it; a one-line ConfigError otherwise."""
    scheme, _, rest = address.partition(":")
    kind = rest.partition(":")[0]
    if scheme != "mavlink" or kind not in FEED_KINDS:
        forms = ", ".join(f"mavlink:{k}:..." for k in FEED_KINDS)
        raise ConfigError(f"--gcs {address}: a ground-station feed is a MAVLink address the bridge can send to "
                          f"first: {forms} (e.g. mavlink:udpout:127.0.0.1:14550)")
    return address


class GroundStationFeed:
    """One ground-station feed of ``n_robots`` robots on ``address`` (see the module docstring).

    Opening the link happens here (a port in use or a refused TCP address raises
    :class:`~runtime.links.LinkError`); :meth:`close` stops the thread and closes it.
    """

    def __init__(self, address: str, n_robots: int, origin: GeoOrigin | None = None,
                 contract: Contract = CONTRACT_V1) -> None:
        self.address = check_gcs_address(address)
        self.n_robots = n_robots
        self.origin = origin
        self.position_period_s = contract.tau_s
        self.heartbeat_period_s = HEARTBEAT_PERIOD_S
        self.link: Link = open_link(address, role="bridge")
        self.sent_positions = 0
        self.sent_heartbeats = 0
        self._lock = threading.Lock()
        self._snapshot: Any = None
        self._previous: tuple[float, np.ndarray] | None = None  # (time_s, poses) of the last positions sent
        self._ended: str | None = None
        self._wake = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"gcs-feed {address}", daemon=True)
        self._thread.start()

    # ---- bridge observer -------------------------------------------------------------------------
    def observe(self, snapshot: Any) -> None:
        """Keep the newest tick (the thread sends it at its own pace)."""
        with self._lock:
            self._snapshot = snapshot

    def finish(self, summary: dict[str, Any]) -> None:
        """The episode is over: POWEROFF heartbeats and one STATUSTEXT per robot, at once.  Idempotent."""
        with self._lock:
            if self._ended is not None:
                return
            self._ended = f"episode over: {summary.get('end_reason') or 'stopped'} after {summary.get('steps', 0)} ticks"
        self._wake.set()

    def close(self) -> None:
        """Stop the thread (it sends what :meth:`finish` asked for first) and close the link.  Idempotent."""
        self._stopping = True
        self._wake.set()
        self._thread.join(5.0)
        with contextlib.suppress(Exception):
            self.link.close()

    # ---- the thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        next_heartbeat = next_position = time.monotonic()
        told_end = False
        while True:
            now = time.monotonic()
            with self._lock:
                snapshot, ended = self._snapshot, self._ended
            try:
                if ended is not None and not told_end:
                    self._send_heartbeats(snapshot, RobotStatus.SHUTDOWN)
                    self._send_statustexts(ended)
                    told_end = True
                elif now >= next_heartbeat and not told_end:
                    self._send_heartbeats(snapshot, None)
                    next_heartbeat = now + self.heartbeat_period_s
                if now >= next_position and snapshot is not None and not told_end:
                    self._send_positions(snapshot)
                    next_position = now + self.position_period_s
                self._drain()
            except LinkError as exc:  # a dead feed must not stop the episode; it says so once
                log.warning("ground-station feed %s failed: %s; it sends no more", self.address, exc)
                return
            if self._stopping:
                return
            self._wake.wait(max(0.0, min(next_heartbeat, next_position) - time.monotonic()))
            self._wake.clear()

    def _status(self, snapshot: Any, k: int, forced: RobotStatus | None) -> RobotStatus:
        if forced is not None:
            return forced
        if snapshot is None:
            return RobotStatus.BOOTING  # the episode has not started: the bridge waits for its runtimes
        if not bool(snapshot.alive[k]):
            return RobotStatus.FAULT
        return RobotStatus[snapshot.statuses[k]]

    def _send_heartbeats(self, snapshot: Any, forced: RobotStatus | None) -> None:
        for k in range(self.n_robots):
            self.link.send(Heartbeat(k + 1, self.sent_heartbeats, Role.FIRMWARE, self._status(snapshot, k, forced)))
        self.sent_heartbeats += 1

    def _send_positions(self, snapshot: Any) -> None:
        poses = np.asarray(snapshot.poses, dtype=np.float64)
        time_s = float(snapshot.time_s)
        velocity = np.zeros((len(poses), 2))
        if self._previous is not None and time_s > self._previous[0]:
            velocity = (poses[:, :2] - self._previous[1][:, :2]) / (time_s - self._previous[0])
        self._previous = (time_s, poses.copy())
        t_ms = int(round(time_s * 1000.0)) % (1 << 32)
        for k in range(self.n_robots):
            x, y, yaw = (float(v) for v in poses[k])
            rid = k + 1
            self._send_message(dialect.MAVLink_local_position_ned_message(
                t_ms, x, -y, 0.0, float(velocity[k, 0]), float(-velocity[k, 1]), 0.0), rid)
            self._send_message(dialect.MAVLink_attitude_message(t_ms, 0.0, 0.0, -yaw, 0.0, 0.0, 0.0), rid)
            if self.origin is not None:
                self._send_message(self.origin.global_position_int(time_s, (x, y, yaw), tuple(velocity[k])), rid)
        self.sent_positions += 1

    def _send_statustexts(self, text: str) -> None:
        for k in range(self.n_robots):
            self._send_message(dialect.MAVLink_statustext_message(
                dialect.MAV_SEVERITY_NOTICE, text[:50].encode("ascii", "replace")), k + 1)

    def _send_message(self, message: Any, robot_id: int) -> None:
        """One message from robot ``robot_id``'s firmware (component 1); a peer not there yet costs nothing."""
        try:
            self.link.send_message(message, system_id=robot_id, component_id=MAVLINK_COMPONENT_FIRMWARE)
        except LinkBusy:
            pass

    def _drain(self) -> None:
        """Read and drop what the ground station sent (its heartbeats, requests): the feed only talks."""
        with contextlib.suppress(LinkError):
            self.link.recv_all()

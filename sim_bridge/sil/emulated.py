"""The emulated firmware side: the bridge plays every robot's firmware on the robot's own link.

:class:`EmulatedSide` is the :class:`~sim_bridge.sil.bridge.FirmwareSide` of ``swarm-sim``'s
default (``--firmware emulated``): one :class:`~sim_bridge.sil.firmware.FirmwareEmulator` per
robot on the bridge's end of its firmware link (:meth:`~sim_bridge.sil.config.LinkPlan.open_bridge_link`:
MAVLink UDP or a CAN bus of its own, signed with the swarm key when there is one, recorded with
``--record``), and one selector that waits on all the links.  A link without a file
descriptor makes :meth:`EmulatedSide.pump` poll every link instead.

On CAN each robot has its own bus; the bridge hears its own multicast relays back and drops
them by sender.  Without a key a process on a robot's bus can command it; with one
(authenticated CAN, ``docs/protocol_can.md``) only holders of the swarm key can.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.links import Link, LinkError
from runtime.messages import Heartbeat, NeighbourState, Record, Role, WheelCommand
from sim_bridge.sil.firmware import SHUTDOWN_GAP_S, SHUTDOWN_REPEATS, FirmwareEmulator

if TYPE_CHECKING:
    from sim_bridge.sil.bridge import Bridge, WheelInput

__all__ = ["EmulatedSide"]

log = logging.getLogger(__name__)


class EmulatedSide:
    """Every robot's :class:`FirmwareEmulator` (see the module docstring).

    ``open_link(robot_id)``: how robot ``robot_id``'s link is opened (default: the bridge's
    :class:`~sim_bridge.sil.config.LinkPlan`); tests give their own.
    """

    name = "emulated"
    lockstep = True

    def __init__(self, open_link: Callable[[int], Link] | None = None) -> None:
        self.robots: list[FirmwareEmulator] = []
        self._open_link = open_link
        self._selector: selectors.BaseSelector | None = None
        self._polled = False
        self._bridge: Bridge | None = None

    def open(self, bridge: "Bridge") -> None:
        self._bridge = bridge
        cfg = bridge.config
        if self._open_link is None:
            self._open_link = lambda robot_id: bridge.plan.open_bridge_link(robot_id, signing_key=cfg.signing_key,
                                                                            record=cfg.record)
        # answer duplicates only where a heartbeat is proven genuine (signed) and not heard back
        # (CAN hears itself): unsigned, a forged heartbeat would make the genuine runtime exit
        self.open_links(cfg.n_robots, answer_duplicates=bridge.plan.scheme == "mavlink" and cfg.signing_key is not None)

    def open_links(self, n_robots: int, *, answer_duplicates: bool = False) -> None:
        """Open robots 1..n's links by ``open_link`` (what :meth:`open` does; tests call it alone)."""
        assert self._open_link is not None
        self._selector = selectors.DefaultSelector()
        for k in range(n_robots):
            link = self._open_link(k + 1)
            self.robots.append(FirmwareEmulator(k + 1, link, answer_duplicates=answer_duplicates))
            fd = link.fileno()
            if fd < 0:
                self._polled = True
            else:
                self._selector.register(fd, selectors.EVENT_READ, k)

    def __getitem__(self, k: int) -> FirmwareEmulator:
        return self.robots[k]

    # ---- receiving -----------------------------------------------------------------------------
    def pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for traffic on any link; file every record that arrived."""
        ready: Iterable[int]
        if self._selector is not None and not self._polled:
            ready = [key.data for key, _ in self._selector.select(timeout_s)]
        else:
            ready = range(len(self.robots))
            if timeout_s:
                time.sleep(min(timeout_s, 0.001))
        for k in ready:
            r = self.robots[k]
            try:
                records = r.link.recv_all()
            except LinkError as exc:
                r.send_errors += 1
                log.warning("robot %d: receive failed: %s", r.robot_id, exc)
                continue
            for record in records:
                self._take(k, record)

    def _take(self, k: int, record: Record) -> None:
        bridge = self._bridge
        assert bridge is not None
        if not bridge.is_live(k):
            return  # a cut cable carries nothing; a failed robot's firmware hears nothing
        tick = bridge.tick
        r = self.robots[k]
        now = time.monotonic()
        r.hear(now, tick, bridge.started)
        lockstep = bridge.config.lockstep
        if isinstance(record, WheelCommand):
            r.take_command(record, now, tick, lockstep)
        elif isinstance(record, Heartbeat) and record.role is Role.RUNTIME:
            r.take_heartbeat(record, now)
        elif isinstance(record, NeighbourState):
            if lockstep:
                bridge.radio.store(k, record)
                r.take_state_seq(record.seq, tick)
            else:
                bridge.route(k, record, now)

    # ---- sending -------------------------------------------------------------------------------
    def send_frames(self, tick: int, sensing: Any, live: np.ndarray, cut: np.ndarray) -> None:
        assert self._bridge is not None
        time_s = tick * self._bridge.contract.tau_s
        for k in np.flatnonzero(live).tolist():
            r = self.robots[k]
            r.send_frame(tick, time_s, sensing, r.status)

    def send_heartbeats(self, seq: int, live: np.ndarray) -> None:
        for k in np.flatnonzero(live).tolist():
            self.robots[k].send_heartbeat(seq)

    def send_relays(self, k: int, records: Sequence[Record]) -> bool:
        return self.robots[k].send_many(records)

    def wheel_inputs(self, tick_start_s: float, tau_s: float) -> list["WheelInput"]:
        assert self._bridge is not None
        timeout_s = self._bridge.config.firmware_timeout_s
        return [r.wheel_input(tick_start_s, tau_s, timeout_s) for r in self.robots]

    # ---- the end -------------------------------------------------------------------------------
    def announce_shutdown(self, cut: Iterable[int] = (), seq: int = 0) -> None:
        """Tell every runtime that the episode is over (:meth:`FirmwareEmulator.send_shutdown`), but over ``cut`` links.

        ``cut``: twin robot indices whose link carries nothing (fault injection).  Sent
        :data:`SHUTDOWN_REPEATS` times, :data:`SHUTDOWN_GAP_S` apart; a failure is counted, never
        raised.  After :meth:`close` there is nobody left to tell.
        """
        skipped = set(cut)
        chosen = [robot for k, robot in enumerate(self.robots) if k not in skipped]
        for repeat in range(SHUTDOWN_REPEATS):
            if repeat:
                time.sleep(SHUTDOWN_GAP_S)
            for robot in chosen:
                with contextlib.suppress(Exception):  # a link closed under us: nothing left to tell
                    robot.send_shutdown(seq)

    def close(self, started: bool = False, cut: np.ndarray | None = None) -> None:
        """Close every link; ``started``: first tell each runtime the episode is over (docs/protocol.md 6)."""
        if started:
            self.announce_shutdown(cut=np.flatnonzero(cut).tolist() if cut is not None else ())
        for robot in self.robots:
            with contextlib.suppress(Exception):
                robot.link.close()
        self.robots = []
        if self._selector is not None:
            with contextlib.suppress(Exception):
                self._selector.close()
            self._selector = None

    def summary(self) -> dict[str, Any]:
        assert self._bridge is not None
        plan = self._bridge.plan
        return {"robots": [r.summary(plan.bridge_address(r.robot_id)) for r in self.robots]}

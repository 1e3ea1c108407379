"""One twin robot's firmware as the bridge plays it: its link, its watchdog, what it heard.

A :class:`FirmwareEmulator` is what a real robot's microcontroller would be on the other end of
``swarm-runtime``'s firmware link: it sends SensorFrames and Heartbeats, takes WheelCommands,
and stops the wheels when commands stop coming (the protocol's watchdog,
:data:`runtime.protocol.FIRMWARE_TIMEOUT_S`).  The bridge owns one per robot and decides *when*
things happen (lockstep rounds or the real-time clock); the emulator keeps the per-robot state
and the counters the run summary reports.

:class:`CommandSnap` turns a received command into the twin's wheel input: a command that equals
a row of the contract's action table within the link's quantisation (MAVLink carries float32,
CAN 0.1 mm/s) drives the twin with that row exactly, so a lossy encoding does not make SIL drift
from the in-process run; any other command is used as sent.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from runtime.contract import Contract
from runtime.identity import InstanceWatch
from runtime.links import Link, LinkError
from runtime.messages import Heartbeat, Record, RobotStatus, Role, SensorFrame, WheelCommand

__all__ = ["FirmwareEmulator", "CommandSnap", "SHUTDOWN_REPEATS", "SHUTDOWN_GAP_S"]

log = logging.getLogger(__name__)

#: The episode-over Heartbeat (status SHUTDOWN) goes to each robot this many times, this far apart:
#: one lost datagram must not leave a runtime running; a runtime acts on the first it hears.
SHUTDOWN_REPEATS = 3
SHUTDOWN_GAP_S = 0.02

#: how close (relative) a commanded velocity must be to an action-table row to be that row:
#: above float32 rounding (6e-8) and CAN's 0.1 mm/s on 40 mm/s (2.5e-3 would be too loose
#: for small rows, so the absolute part covers CAN's quantum)
_SNAP_REL = 1e-6
_SNAP_ABS_MPS = 0.6e-4
_SNAP_ABS_RADPS = 0.6e-3


class FirmwareEmulator:
    """The firmware side of robot ``robot_id``'s link (twin robot ``robot_id - 1``).

    Lockstep: :meth:`begin_round` clears the round's answers, :meth:`take` files what arrives
    (``state_seq`` / ``command`` of the round), the bridge waits until :meth:`answered`.
    Real time: :meth:`take` keeps the latest command and its arrival time; :meth:`wheel_input`
    applies the watchdog at each tick boundary.

    Runtime Heartbeats go to :meth:`take_heartbeat`, which watches their instance nonces
    (:class:`runtime.identity.InstanceWatch`): two live runtimes speaking for this robot are a
    duplicate, counted and warned once.  With ``answer_duplicates`` each duplicate heartbeat
    is answered with the other instance's latest Heartbeat, so the runtime this link replies
    to hears that its robot id is taken and exits (a runtime's own link drops such frames as
    its echo otherwise).  Not on a link that hears its own frames back (CAN multicast): the
    answer would come back as yet another heartbeat of that instance; and not on an unsigned
    link, where anyone could forge the "other instance" and make the genuine runtime exit.
    """

    def __init__(self, robot_id: int, link: Link, *, answer_duplicates: bool = False) -> None:
        self.robot_id = robot_id
        self.link = link
        self.answer_duplicates = answer_duplicates
        self.instances = InstanceWatch()
        self.heard = False  # any record heard since the start (or since it went silent)
        self.wait_from = 0  # lockstep: the first tick whose answers are waited for (heard before its frame)
        self.last_heard_s = -math.inf
        self.state_seq = -1  # lockstep: the NeighbourState of this round arrived
        self.command: WheelCommand | None = None  # lockstep: this round's command
        self.latest: WheelCommand | None = None  # real time: the newest command ...
        self.latest_at_s = -math.inf  # ... and when it arrived
        self.status = RobotStatus.OK
        self.commands = 0
        self.missed = 0  # ticks its wheels did not follow a command (silent, or stopped by the watchdog)
        self.stale = 0  # answers for a tick already past
        self.send_errors = 0
        self.timeouts = 0  # watchdog stops (real time) / silences (lockstep)

    # ---- sending ----------------------------------------------------------------------------
    def send(self, record: Record) -> bool:
        """Send on the robot's link; a failure is counted and logged (rarely), never raised."""
        return self.send_many((record,))

    def send_many(self, records: Sequence[Record]) -> bool:
        """Send several records in order, packed as the link allows (:meth:`runtime.links.Link.send_many`).

        One wake-up of the runtime for the lot instead of one per record.  A failure is
        counted once and logged (rarely), never raised.
        """
        try:
            if len(records) == 1:
                self.link.send(records[0])
            else:
                self.link.send_many(records)
            return True
        except LinkError as exc:
            self.send_errors += 1
            if self.send_errors == 1 or self.send_errors % 100 == 0:
                log.warning("robot %d: send failed (%d so far): %s", self.robot_id, self.send_errors, exc)
            return False

    def send_frame(self, t: int, time_s: float, sensing: Any, status: RobotStatus) -> bool:
        """SensorFrame(seq ``t``) with the readings and pose the world observed for this robot."""
        k = self.robot_id - 1
        pose = sensing.poses[k]
        return self.send(SensorFrame(
            robot_id=self.robot_id,
            seq=t,
            time_s=time_s,
            readings_m=tuple(sensing.distances_m[k].tolist()),
            pose=(float(pose[0]), float(pose[1]), float(pose[2])),
            pose_valid=True,
            status=status,
        ))

    def send_heartbeat(self, seq: int) -> bool:
        return self.send(Heartbeat(robot_id=self.robot_id, seq=seq, role=Role.FIRMWARE, status=self.status))

    def send_shutdown(self, seq: int) -> bool:
        """Say that this firmware goes away for good (the episode is over): its runtime stops and exits.

        A firmware Heartbeat with status SHUTDOWN (MAVLink: MAV_STATE_POWEROFF, disarmed);
        ``docs/protocol.md`` section 6.
        """
        self.status = RobotStatus.SHUTDOWN
        return self.send(Heartbeat(robot_id=self.robot_id, seq=seq, role=Role.FIRMWARE, status=RobotStatus.SHUTDOWN))

    def marker(self, t: int) -> Heartbeat:
        """The lockstep round marker: "every neighbour state of tick t has been relayed, act now"."""
        return Heartbeat(robot_id=self.robot_id, seq=t, role=Role.BRIDGE, status=RobotStatus.OK)

    # ---- receiving --------------------------------------------------------------------------
    def hear(self, now_s: float, tick: int, started: bool) -> None:
        """Note that the robot's runtime was heard (it said anything at all)."""
        if not self.heard:
            if tick > 0:
                log.info("robot %d heard (again) at tick %d", self.robot_id, tick)
            self.heard = True
            # it cannot have this tick's frame: wait for its answers from the next tick on
            self.wait_from = tick + 1 if tick > 0 or started else 0
        self.last_heard_s = now_s

    def take_command(self, command: WheelCommand, now_s: float, tick: int, lockstep: bool) -> None:
        self.commands += 1
        if not lockstep:
            self.latest, self.latest_at_s = command, now_s
        elif command.seq == tick:
            self.command = command
        else:
            self.stale += 1

    def take_heartbeat(self, heartbeat: Heartbeat, now_s: float) -> None:
        """A runtime Heartbeat for this robot arrived: watch its instance (see the class docstring)."""
        other = self.instances.hear(heartbeat, now_s)
        if other is None:
            return
        if self.instances.duplicates == 1:
            log.warning("robot %d: two runtimes speak for it (instances %08x and %08x): its robot id is used twice",
                        self.robot_id, heartbeat.instance, other)
        answer = self.instances.latest(other)
        if self.answer_duplicates and answer is not None:
            self.send(answer)

    def take_state_seq(self, seq: int, tick: int) -> None:
        """Lockstep: a NeighbourState carrying ``seq`` arrived from this robot."""
        if seq == tick:
            self.state_seq = seq
        elif seq < tick:
            self.stale += 1

    # ---- lockstep ---------------------------------------------------------------------------
    def begin_round(self) -> None:
        self.state_seq, self.command = -1, None

    def expected(self, tick: int) -> bool:
        """Whether the bridge waits for this robot's answers of ``tick``."""
        return self.heard and self.wait_from <= tick

    def give_up(self, what: str, tick: int, timeout_s: float) -> None:
        """No answer within the timeout: not waited for again until heard (a dead runtime costs one timeout)."""
        self.heard = False
        self.timeouts += 1
        log.warning("robot %d sent no %s for tick %d within %.1f s; it holds still until heard again",
                    self.robot_id, what, tick, timeout_s)

    # ---- real time --------------------------------------------------------------------------
    def wheel_input(self, tick_start_s: float, tau_s: float, timeout_s: float) -> tuple[WheelCommand | None, float]:
        """The command the wheels follow this tick and for what fraction of it (the watchdog).

        The watchdog fires ``timeout_s`` after the last command arrived, at that exact moment
        inside the tick: the twin's arc over a fraction ``f`` of a tick is the command's arc
        scaled by ``f``.  A cut link stops commands arriving, not the wheels: this does.
        """
        if self.latest is None:
            self.missed += 1
            return None, 0.0
        f = (self.latest_at_s + timeout_s - tick_start_s) / tau_s
        if f < 1.0:
            if self.status is not RobotStatus.STOPPED_BY_TIMEOUT:
                self.timeouts += 1
                log.info("robot %d: no WheelCommand for %.2f s, wheels stopped", self.robot_id, timeout_s)
            self.status = RobotStatus.STOPPED_BY_TIMEOUT
            if f <= 0.0:
                self.missed += 1
        else:
            self.status = RobotStatus.OK
        return (self.latest if f > 0.0 else None), min(1.0, max(0.0, f))

    # ---- report -----------------------------------------------------------------------------
    @property
    def duplicates(self) -> int:
        """Heartbeats of a second runtime speaking for this robot's id."""
        return self.instances.duplicates

    def summary(self, address: str) -> dict[str, Any]:
        return {
            "robot_id": self.robot_id,
            "address": address,
            "commands": self.commands,
            "missed_ticks": self.missed,
            "timeouts": self.timeouts,
            "stale": self.stale,
            "send_errors": self.send_errors,
            "duplicate_heartbeats": self.instances.duplicates,
            "duplicate_instances": [f"{i:08x}" for i in sorted(self.instances.instances)],
            "final_status": self.status.name,
            "link": self.link.stats.as_dict(),
        }


class CommandSnap:
    """Command -> (v m/s, w rad/s) for the twin, snapped to the action table within link quantisation."""

    def __init__(self, contract: Contract) -> None:
        self._n_actions = contract.n_actions
        self._v = np.array([row[0] for row in contract.action_table], dtype=np.float64)
        self._w = np.array([row[1] for row in contract.action_table], dtype=np.float64)

    def __call__(self, cmd: WheelCommand) -> tuple[float, float]:
        dv = np.abs(self._v - cmd.linear_mps)
        dw = np.abs(self._w - cmd.angular_radps)
        ok = (dv <= _SNAP_ABS_MPS + _SNAP_REL * np.abs(self._v)) & (dw <= _SNAP_ABS_RADPS + _SNAP_REL * np.abs(self._w))
        if 0 <= cmd.action < len(ok) and ok[cmd.action]:
            return float(self._v[cmd.action]), float(self._w[cmd.action])
        if ok.any():
            row = int(np.flatnonzero(ok)[0])
            return float(self._v[row]), float(self._w[row])
        return float(cmd.linear_mps), float(cmd.angular_radps)

    def wheel_inputs(self, commands: list[WheelCommand | None], fraction: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
        """Every robot's (v, w) for this tick (each for ``fraction`` of it; no command = still), the
        actions the twin records (-1: none or not a table row) and the actions as sent, for the log."""
        n = len(commands)
        v = np.zeros(n)
        w = np.zeros(n)
        actions = np.full(n, -1, dtype=np.int64)
        logged = [-1] * n
        for k, cmd in enumerate(commands):
            if cmd is None:
                continue
            v[k], w[k] = self(cmd)
            if 0 <= cmd.action < self._n_actions:
                actions[k] = cmd.action
            logged[k] = cmd.action
        return v * fraction, w * fraction, actions, logged

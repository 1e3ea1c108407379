"""What one robot knows about its neighbours: the newest NeighbourState of each, and its age.

The table keeps one state per neighbour, the newest by ``(time_s, seq)``, so a lost or
reordered message leaves the previous state in use, one tick older -- the training
environment's rule (``docs/protocol.md`` section 8).  Which states the policy then uses
is the contract's business (:func:`runtime.contract.build_robot_step` drops stale ones).

"Newest wins" would let one state stamped far in the future hide its robot for good (every
genuine state after it is older), so the table judges every stamp against the receiver's
own clock (:meth:`NeighbourTable.my_clock_s`):

* a state stamped more than one tick (tau) ahead of my clock is refused
  (:attr:`Hearing.FUTURE`): genuine states are never that far ahead -- in lockstep a
  neighbour's state of tick t can arrive while I still hold frame t-1, and in real time
  robots run on their own phase within a tick;
* :meth:`NeighbourTable.forget_old`, before every policy step, forgets states that are
  older than :data:`FORGET_AFTER_S` by my clock or (heard before I had a clock) more than a
  tick ahead of it, so no stamp can make a state stay.

A spoofer whose stamp is only slightly newer than the genuine state (within the tick) still
wins until the genuine robot's next state overtakes it; sending such a state every tick
keeps a false pose in use.  Nothing in an unsigned NeighbourState tells the two apart:
only signed links (the sender must hold the swarm key) prevent it.

My clock and ages (``docs/protocol.md`` section 4) are computed one of two ways, fixed when
the table is made:

* whole ticks (lockstep): my clock is my current frame's ``time_s``; ages are
  ``rint((my frame's time_s - its time_s) / tau) * tau``, the twin's own arithmetic, so a
  lockstep SIL run builds bit-identical windows;
* by clock (real time): my clock is my latest frame's ``time_s`` plus the monotonic time
  since the frame arrived (neighbours run on their own phase: without the elapsed time a
  state heard after my frame would get a negative age and be dropped); ages in
  ``[-tau, 0)`` (clock jitter between robots) count as 0.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from runtime.messages import NeighbourState

__all__ = ["NeighbourTable", "Hearing", "Forgotten", "FORGET_AFTER_S", "FUTURE_LIMIT_TAU"]

#: States older than this (by the receiver's clock) are forgotten; the contract drops them long before.
FORGET_AFTER_S = 10.0
#: A state stamped more than this many ticks ahead of the receiver's clock is refused.
FUTURE_LIMIT_TAU = 1.0
#: Relative slack on the future limit: a stamp exactly one tick ahead, computed in floating
#: point by another process, may come out a few ulps over it.
_FUTURE_SLACK = 1e-6


class Hearing(enum.Enum):
    """What :meth:`NeighbourTable.hear` did with a state; true only for :attr:`HEARD`."""

    HEARD = "heard"  # another robot's state: kept when it is the newest of that robot
    OWN = "own"  # our own state heard back: neither counted nor kept
    FUTURE = "future"  # stamped more than a tick ahead of my clock: refused

    def __bool__(self) -> bool:
        return self is Hearing.HEARD


@dataclass(frozen=True)
class Forgotten:
    """What one :meth:`NeighbourTable.forget_old` dropped: states too old, states too far ahead."""

    expired: int = 0
    future: int = 0


class NeighbourTable:
    """The newest state heard from each neighbour of robot ``own_robot_id``, and their ages."""

    def __init__(self, own_robot_id: int, tau_s: float, *, whole_tick_ages: bool,
                 forget_after_s: float = FORGET_AFTER_S) -> None:
        self.own_robot_id = own_robot_id
        self.tau_s = tau_s
        self.whole_tick_ages = whole_tick_ages
        self.forget_after_s = forget_after_s
        self._future_limit_s = FUTURE_LIMIT_TAU * tau_s * (1.0 + _FUTURE_SLACK)
        self._newest: dict[int, NeighbourState] = {}

    def __len__(self) -> int:
        return len(self._newest)

    def my_clock_s(self, frame_time_s: float, since_frame_s: float) -> float:
        """My clock for my frame stamped ``frame_time_s`` that arrived ``since_frame_s`` ago (module docstring)."""
        return frame_time_s if self.whole_tick_ages else frame_time_s + since_frame_s

    def hear(self, state: NeighbourState, my_clock_s: float | None = None) -> Hearing:
        """Take a received state, judged against ``my_clock_s`` (None: no frame yet, nothing to judge by)."""
        if state.robot_id == self.own_robot_id:
            return Hearing.OWN
        if my_clock_s is not None and self._ahead(state, my_clock_s):
            return Hearing.FUTURE
        old = self._newest.get(state.robot_id)
        if old is None or (state.time_s, state.seq) >= (old.time_s, old.seq):
            self._newest[state.robot_id] = state
        return Hearing.HEARD

    def held(self) -> list[NeighbourState]:
        """Every state held, in robot id order (the twin's message order, so distance ties resolve alike)."""
        return [self._newest[rid] for rid in sorted(self._newest)]

    def clear(self) -> None:
        """Forget everything (a restarted firmware may have a new time base)."""
        self._newest.clear()

    def forget_old(self, my_clock_s: float) -> Forgotten:
        """Drop the states older than ``forget_after_s``, or more than a tick ahead, by ``my_clock_s``."""
        expired = [rid for rid, s in self._newest.items() if my_clock_s - s.time_s > self.forget_after_s]
        future = [rid for rid, s in self._newest.items() if self._ahead(s, my_clock_s)]
        for rid in (*expired, *future):
            del self._newest[rid]
        return Forgotten(len(expired), len(future))

    def ages_s(self, states: Sequence[NeighbourState], frame_time_s: float, since_frame_s: float) -> np.ndarray:
        """Ages [m] of ``states`` for my frame stamped ``frame_time_s`` that arrived ``since_frame_s`` ago."""
        times = np.array([s.time_s for s in states], dtype=np.float64)
        if self.whole_tick_ages:
            return np.rint((frame_time_s - times) / self.tau_s) * self.tau_s
        ages = (frame_time_s + since_frame_s) - times
        return np.where((ages < 0.0) & (ages >= -self.tau_s), 0.0, ages)

    def _ahead(self, state: NeighbourState, my_clock_s: float) -> bool:
        return state.time_s - my_clock_s > self._future_limit_s

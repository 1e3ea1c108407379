"""What one robot knows about its neighbours: the newest NeighbourState of each, and its age.

The table keeps one state per neighbour, the newest by ``(time_s, seq)``, so a lost or
reordered message leaves the previous state in use, one tick older -- the training
environment's rule (``docs/protocol.md`` section 8).  Which states the policy then uses
is the contract's business (:func:`runtime.contract.build_robot_step` drops stale ones).

Ages (``docs/protocol.md`` section 4) are computed one of two ways, fixed when the table is
made:

* whole ticks (lockstep): ``rint((my frame's time_s - its time_s) / tau) * tau``, the twin's
  own arithmetic, so a lockstep SIL run builds bit-identical windows;
* by clock (real time): my clock is my frame's ``time_s`` plus the monotonic time since the
  frame arrived (neighbours run on their own phase: without the elapsed time a state heard
  after my frame would get a negative age and be dropped); ages in ``[-tau, 0)`` (clock
  jitter between robots) count as 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from runtime.messages import NeighbourState

__all__ = ["NeighbourTable", "FORGET_AFTER_S"]

#: States older than this (by the real-time clock) are forgotten; the contract drops them long before.
FORGET_AFTER_S = 10.0


class NeighbourTable:
    """The newest state heard from each neighbour of robot ``own_robot_id``, and their ages."""

    def __init__(self, own_robot_id: int, tau_s: float, *, whole_tick_ages: bool,
                 forget_after_s: float = FORGET_AFTER_S) -> None:
        self.own_robot_id = own_robot_id
        self.tau_s = tau_s
        self.whole_tick_ages = whole_tick_ages
        self.forget_after_s = forget_after_s
        self._newest: dict[int, NeighbourState] = {}

    def __len__(self) -> int:
        return len(self._newest)

    def hear(self, state: NeighbourState) -> bool:
        """Take a received state; False if it is our own (heard back), which is not counted or kept."""
        if state.robot_id == self.own_robot_id:
            return False
        old = self._newest.get(state.robot_id)
        if old is None or (state.time_s, state.seq) >= (old.time_s, old.seq):
            self._newest[state.robot_id] = state
        return True

    def held(self) -> list[NeighbourState]:
        """Every state held, in robot id order (the twin's message order, so distance ties resolve alike)."""
        return [self._newest[rid] for rid in sorted(self._newest)]

    def clear(self) -> None:
        """Forget everything (a restarted firmware may have a new time base)."""
        self._newest.clear()

    def forget_old(self, my_clock_s: float) -> None:
        """Drop the states older than ``forget_after_s`` by ``my_clock_s`` (real time)."""
        old = [rid for rid, s in self._newest.items() if my_clock_s - s.time_s > self.forget_after_s]
        for rid in old:
            del self._newest[rid]

    def ages_s(self, states: Sequence[NeighbourState], frame_time_s: float, since_frame_s: float) -> np.ndarray:
        """Ages [m] of ``states`` for my frame stamped ``frame_time_s`` that arrived ``since_frame_s`` ago."""
        times = np.array([s.time_s for s in states], dtype=np.float64)
        if self.whole_tick_ages:
            return np.rint((frame_time_s - times) / self.tau_s) * self.tau_s
        ages = (frame_time_s + since_frame_s) - times
        return np.where((ages < 0.0) & (ages >= -self.tau_s), 0.0, ages)

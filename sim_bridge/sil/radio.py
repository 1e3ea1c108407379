"""The radio between runtimes in SIL: which NeighbourState reaches whom, and when.

Runtimes send their NeighbourState on their firmware link; the bridge hands each one to a
:class:`Radio`, which relays it to the robots the world's fault model says receive it this tick
(``sensing.delivered``: loss, range, failed robots), ``latency`` ticks late
(``sensing.latency_ticks``; the state is held, its ``time_s`` stays the sender's, so the receiver
sees its true age).  The relayed record keeps the sender's ``robot_id``.  Only delivered
(receiver, sender) pairs are relayed, so with a finite ``message_range_m`` nothing goes to a
robot out of range; each receiver's relays of a round go out in one
:meth:`~runtime.links.Link.send_many` (MAVLink packs them into few datagrams, and a
NeighbourState's frame is packed once for all its receivers).

Lockstep: the states of tick ``t`` are collected (:meth:`Radio.store`), then
:meth:`Radio.relay_round` sends the deliveries of tick ``t`` -- each taken from the tick
``t - latency`` history -- with the round marker last in each receiver's batch.  Real time: each state is
routed as it arrives (:meth:`Radio.route`); undelayed ones are held at most
:data:`RELAY_HOLD_S` and go out together (:meth:`Radio.flush`), delayed ones when their tick
comes (:meth:`Radio.release`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.messages import NeighbourState, Record

__all__ = ["Radio", "RadioStats", "RELAY_HOLD_S"]

#: Real time: how long an undelayed relay may wait for others to the same receiver, so that
#: one datagram carries many.  The runtimes' states of a tick trickle in over a few
#: milliseconds; sent as each receive round ends, a receiver's relays went out in as many
#: datagrams as there were rounds.  Far below a tick (0.2 s), so no relay misses the
#: receiver's next step because of it.
RELAY_HOLD_S = 0.01

#: send(receiver index, records in order) -> whether they went out
Send = Callable[[int, Sequence[Record]], bool]


@dataclass
class RadioStats:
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


class Radio:
    """Relays NeighbourStates among ``n_robots`` robots through ``send``; keeps :class:`RadioStats`."""

    def __init__(self, n_robots: int, max_latency_ticks: int, send: Send) -> None:
        self.stats = RadioStats()
        self._n = n_robots
        self._keep = max_latency_ticks + 1
        self._send = send
        # lockstep: tick -> [n] states the robots sent at that tick
        self._history: dict[int, list[NeighbourState | None]] = {}
        # real time: tick due -> [(receiver index, state)]; relays of the current receive round
        self._held: dict[int, list[tuple[int, NeighbourState]]] = {}
        self._outbox: dict[int, list[NeighbourState]] = {}
        self._outbox_since_s: float | None = None  # monotonic time the oldest relay in the outbox was queued

    def count_offered(self, live: np.ndarray, delivered: np.ndarray) -> None:
        """Account one tick: every live sender offers its state to every other live robot."""
        m = int(live.sum())
        offered = m * (m - 1)
        got = int(delivered.sum())
        self.stats.offered += offered
        self.stats.delivered += got
        self.stats.lost += offered - got

    def _note_age(self, lag: int) -> None:
        self.stats.ages_ticks[lag] = self.stats.ages_ticks.get(lag, 0) + 1
        if lag:
            self.stats.held += 1

    def _relay(self, receiver: int, states: list[NeighbourState], closing: Record | None = None) -> None:
        """Send one receiver its states (then ``closing``, if any) in one batch; count the states relayed."""
        records: list[Record] = [*states, closing] if closing is not None else list(states)
        if records and self._send(receiver, records):
            self.stats.relayed += len(states)

    # ---- lockstep ---------------------------------------------------------------------------
    def begin_round(self, t: int) -> None:
        self._history[t] = [None] * self._n
        self._history.pop(t - self._keep, None)

    def store(self, sender: int, state: NeighbourState) -> None:
        """Keep robot ``sender``'s state for the round it names (ignored if that round is gone)."""
        states = self._history.get(state.seq)
        if states is not None:
            states[sender] = state

    def relay_round(self, t: int, live: np.ndarray, sensing: Any,
                    closing: Callable[[int], Record] | None = None) -> None:
        """Send the deliveries of tick ``t`` (each from the history of tick ``t - latency``).

        Receiver by receiver, senders in robot order, in one batch each; ``closing(i)``, if
        given, is sent to every live robot ``i`` after its states, in the same batch (the
        lockstep round marker).
        """
        delivered = sensing.delivered & live[:, None] & live[None, :]
        self.count_offered(live, delivered)
        outbox: dict[int, list[NeighbourState]] = {}
        receivers, senders = np.nonzero(delivered)
        for i, j in zip(receivers.tolist(), senders.tolist()):
            lag = int(sensing.latency_ticks[i, j])
            states = self._history.get(t - lag)
            state = states[j] if states is not None else None
            if state is None:
                self.stats.missing += 1
                continue
            self._note_age(lag)
            outbox.setdefault(i, []).append(state)
        if closing is None:
            for i, batch in outbox.items():
                self._relay(i, batch)
            return
        for i in np.flatnonzero(live).tolist():
            self._relay(i, outbox.get(i, []), closing(i))

    # ---- real time --------------------------------------------------------------------------
    def route(self, sender: int, state: NeighbourState, tick: int, live: np.ndarray, sensing: Any,
              now_s: float = 0.0) -> None:
        """Robot ``sender``'s state arrived during ``tick`` (at monotonic ``now_s``): queue it for its receivers."""
        if not live[sender]:
            return
        for i in np.flatnonzero(sensing.delivered[:, sender] & live).tolist():
            lag = int(sensing.latency_ticks[i, sender])
            self._note_age(lag)
            if lag:
                self._held.setdefault(tick + lag, []).append((i, state))
            else:
                if self._outbox_since_s is None:
                    self._outbox_since_s = now_s
                self._outbox.setdefault(i, []).append(state)

    @property
    def flush_due_s(self) -> float | None:
        """When the held relays must go out (monotonic; :data:`RELAY_HOLD_S` after the oldest), None if none are held."""
        return None if self._outbox_since_s is None else self._outbox_since_s + RELAY_HOLD_S

    def flush_if_due(self, now_s: float) -> None:
        """:meth:`flush` once the oldest held relay has waited :data:`RELAY_HOLD_S`."""
        due = self.flush_due_s
        if due is not None and now_s >= due:
            self.flush()

    def flush(self) -> None:
        """Send the relays held, receiver by receiver, each receiver's in one batch.

        One batch per receiver: its process wakes once for it instead of once per state (on
        a machine running every runtime, each wake-up can preempt the bridge).
        """
        self._outbox_since_s = None
        if not self._outbox:
            return
        outbox, self._outbox = self._outbox, {}
        for i, states in outbox.items():
            self._relay(i, states)

    def release(self, tick: int, live: np.ndarray) -> None:
        """Send the delayed states due at ``tick`` to the receivers still live."""
        due: dict[int, list[NeighbourState]] = {}
        for i, state in self._held.pop(tick, []):
            if live[i]:
                due.setdefault(i, []).append(state)
        for i, states in due.items():
            self._relay(i, states)

"""Who is speaking for a robot id: the instance nonce every runtime puts in its Heartbeats.

A robot id names one robot; two processes started with the same id would both command it.
Every ``swarm-runtime`` process draws a random nonzero uint32 when it starts
(:func:`new_instance`) and sends it in each of its Heartbeats
(:attr:`runtime.messages.Heartbeat.instance`).  Two rules use it:

* a runtime that hears a runtime Heartbeat carrying its own robot id and another instance
  (:func:`is_other_instance`) knows the id is used twice: it stops its robot and exits
  (``swarm-runtime`` exit code :data:`runtime.cli_args.EXIT_DUPLICATE_ID`);
* a firmware (the SIL bridge plays it) that hears two instances for its robot
  (:class:`InstanceWatch`) reports a duplicate.  A restarted runtime is *not* one: its old
  instance falls silent when the new one starts, so the watch reports only when an instance
  it heard before another one began speaks again while that one is still alive.

The nonce is an identity, not a credential: anyone can copy it from a heard Heartbeat.
It catches the honest mistake (the same ``--robot-id`` twice); a spoofer is kept out by
signing, not by this.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field

from runtime.messages import NO_INSTANCE, Heartbeat, Role
from runtime.protocol import HEARTBEAT_PERIOD_S

__all__ = ["new_instance", "is_other_instance", "InstanceWatch", "DUPLICATE_WINDOW_S"]

#: An instance not heard for this long no longer counts as alive (three missed heartbeats).
DUPLICATE_WINDOW_S = 3.0 * HEARTBEAT_PERIOD_S


def new_instance() -> int:
    """A fresh instance nonce: a random uint32 other than :data:`~runtime.messages.NO_INSTANCE`."""
    while True:
        value = secrets.randbits(32)
        if value != NO_INSTANCE:
            return value


def is_other_instance(heartbeat: Heartbeat, robot_id: int, instance: int) -> bool:
    """Whether ``heartbeat`` is another runtime process speaking for ``robot_id`` (mine is ``instance``)."""
    return (
        heartbeat.role is Role.RUNTIME
        and heartbeat.robot_id == robot_id
        and heartbeat.instance not in (NO_INSTANCE, instance)
    )


@dataclass
class InstanceWatch:
    """The runtime instances heard for one robot id, and whether more than one is alive.

    :meth:`hear` takes each runtime Heartbeat of the robot with the time it arrived (s,
    monotonic) and returns the instance it duplicates, if any: an instance heard, then
    superseded by another, speaking again while the other is alive (heard within
    :data:`DUPLICATE_WINDOW_S`).  ``duplicates`` counts such heartbeats; ``instances`` holds
    every instance ever part of a duplicate.
    """

    window_s: float = DUPLICATE_WINDOW_S
    duplicates: int = 0
    instances: set[int] = field(default_factory=set)
    _last_heard_s: dict[int, float] = field(default_factory=dict)
    _latest: dict[int, Heartbeat] = field(default_factory=dict)
    _current: int | None = None  # the instance that spoke last

    def hear(self, heartbeat: Heartbeat, now_s: float) -> int | None:
        inst = heartbeat.instance
        if heartbeat.role is not Role.RUNTIME or inst == NO_INSTANCE:
            return None
        for old in [i for i, t in self._last_heard_s.items() if now_s - t > self.window_s]:
            del self._last_heard_s[old]
            self._latest.pop(old, None)
        rivals = [i for i in self._last_heard_s if i != inst]
        speaks_again = inst in self._last_heard_s and inst != self._current
        known = bool(self.instances & {inst, *rivals})  # a duplicate already seen keeps counting
        duplicate = None
        if rivals and (speaks_again or known):
            duplicate = max(rivals, key=self._last_heard_s.__getitem__)
            self.duplicates += 1
            self.instances |= {inst, duplicate}
        self._last_heard_s[inst] = now_s
        self._latest[inst] = heartbeat
        self._current = inst
        return duplicate

    def latest(self, instance: int) -> Heartbeat | None:
        """The last Heartbeat heard from ``instance`` (while it counts as alive)."""
        return self._latest.get(instance)

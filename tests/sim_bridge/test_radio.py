"""The SIL radio hands each receiver its deliveries in one batch, and only the delivered ones.

The fault model's ``sensing.delivered`` (loss, range, failed robots) decides who hears whom;
the radio must not hand a link anything else (with a finite message range, a state nobody
is in range of is never even encoded), and each receiver's relays of a round go out as one
batch (one ``send_many``), the lockstep round marker last.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus
from sim_bridge.sil.radio import RELAY_HOLD_S, Radio

N = 5
RANGE_M = 1.0
#: robots on a line 0.6 m apart: each hears only its next neighbours within 1 m
X_M = np.arange(N) * 0.6


def sensing() -> SimpleNamespace:
    distance = np.abs(X_M[:, None] - X_M[None, :])
    delivered = (distance <= RANGE_M) & ~np.eye(N, dtype=bool)
    return SimpleNamespace(delivered=delivered, latency_ticks=np.zeros((N, N), dtype=np.int64))


def state(k: int, seq: int) -> NeighbourState:
    return NeighbourState(robot_id=k + 1, seq=seq, time_s=seq * 0.2, pose=(float(X_M[k]), 0.0, 0.0),
                          readings_m=(math.inf,) * 8)


def marker(k: int, seq: int) -> Heartbeat:
    return Heartbeat(robot_id=k + 1, seq=seq, role=Role.BRIDGE, status=RobotStatus.OK)


class Recorder:
    def __init__(self) -> None:
        self.batches: list[tuple[int, list]] = []

    def __call__(self, receiver: int, records) -> bool:
        self.batches.append((receiver, list(records)))
        return True


def test_lockstep_relays_only_delivered_pairs_one_batch_per_receiver_marker_last() -> None:
    sent = Recorder()
    radio = Radio(N, 0, sent)
    live = np.ones(N, dtype=bool)
    radio.begin_round(7)
    for k in range(N):
        radio.store(k, state(k, 7))
    radio.relay_round(7, live, sensing(), closing=lambda k: marker(k, 7))
    assert [receiver for receiver, _ in sent.batches] == list(range(N))  # one batch each
    for receiver, records in sent.batches:
        *states, last = records
        assert last == marker(receiver, 7)
        heard = [s.robot_id - 1 for s in states]
        assert heard == [j for j in range(N) if j != receiver and abs(X_M[j] - X_M[receiver]) <= RANGE_M]
    assert radio.stats.relayed == int(sensing().delivered.sum()) == 8
    assert radio.stats.lost == N * (N - 1) - 8


def test_a_robot_out_of_everyones_range_is_never_handed_to_a_link() -> None:
    far = sensing()
    far.delivered[:, 4] = False  # robot 5 went out of range of everyone
    far.delivered[4, :] = False
    sent = Recorder()
    radio = Radio(N, 0, sent)
    radio.begin_round(0)
    for k in range(N):
        radio.store(k, state(k, 0))
    radio.relay_round(0, np.ones(N, dtype=bool), far)
    relayed = [s for _, records in sent.batches for s in records]
    assert all(s.robot_id != 5 for s in relayed)
    assert 4 not in [receiver for receiver, _ in sent.batches]  # nothing to send, no batch


def test_real_time_sends_each_receivers_states_of_a_receive_round_as_one_batch() -> None:
    sent = Recorder()
    radio = Radio(N, 0, sent)
    live = np.ones(N, dtype=bool)
    for k in range(N):
        radio.route(k, state(k, 3), 3, live, sensing())
    radio.flush()
    receivers = [receiver for receiver, _ in sent.batches]
    assert sorted(receivers) == list(range(N)) and len(set(receivers)) == N
    assert radio.stats.relayed == 8
    radio.flush()
    assert len(sent.batches) == N  # nothing left over


def test_real_time_holds_relays_briefly_so_states_trickling_in_share_a_batch() -> None:
    sent = Recorder()
    radio = Radio(N, 0, sent)
    live = np.ones(N, dtype=bool)
    assert radio.flush_due_s is None
    radio.route(0, state(0, 3), 3, live, sensing(), now_s=100.0)
    radio.flush_if_due(100.0 + RELAY_HOLD_S / 2)
    radio.route(2, state(2, 3), 3, live, sensing(), now_s=100.0 + RELAY_HOLD_S / 2)
    assert sent.batches == []  # still within the hold
    assert radio.flush_due_s == 100.0 + RELAY_HOLD_S  # from the oldest held relay
    radio.flush_if_due(100.0 + RELAY_HOLD_S)
    # robot 2 (index 1) hears both robots 1 and 3 in one batch
    assert [s.robot_id for s in dict(sent.batches)[1]] == [1, 3]
    assert radio.flush_due_s is None

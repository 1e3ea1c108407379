"""A runtime acts on every record of batched datagrams: a lockstep round's relays and marker in few datagrams.

The SIL bridge sends each runtime a round's relayed NeighbourStates and the round marker
with one ``send_many``: on MAVLink several records share a datagram.  The runtime's
receive thread hands everything one wake-up found to the loop at once; the command must
be the one the contract and policy give with every one of those states, as when each
record came in a datagram of its own (tests/runtime/test_loop.py).
"""

from __future__ import annotations

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.messages import Heartbeat, NeighbourState, Role, WheelCommand
from tests.runtime import test_loop
from tests.runtime.test_loop import ROBOT, TAU, Expected
from tests.support.records import neighbour_state_near, random_sensor_frame

bench_factory = test_loop.bench_factory  # the runtime in a thread, a bridge link to it


def test_lockstep_over_mavlink_acts_on_every_state_of_a_batched_round(bench_factory, onnx_policy) -> None:
    bench = bench_factory("mavlink", lockstep=True)
    bridge = bench.bridge
    rng = np.random.default_rng(5)
    expected = Expected(onnx_policy)
    relayed_total = 0
    for t in range(4):
        fr = random_sensor_frame(t, rng, time_s=round(t * TAU, 3))
        bridge.send(fr)
        got = bridge.quantise(fr)
        assert isinstance(bench.expect(NeighbourState), NeighbourState)
        # 20 neighbours, fresh: more frames than one datagram may carry, so the round spans datagrams
        relayed = [neighbour_state_near(robot_id, t, got.time_s, got, rng)
                   for robot_id in range(4, 24)]
        bridge.send_many([*relayed, Heartbeat(ROBOT, t, Role.BRIDGE)])
        relayed_total += len(relayed)
        cmd = bench.expect(WheelCommand)
        quantised = [bridge.quantise(s) for s in relayed]
        action, _ = expected.step(got, quantised, [0.0] * len(quantised))
        assert cmd == bridge.quantise(WheelCommand(ROBOT, t, *CONTRACT_V1.action_table[action], action))
    assert bench.runtime.stats.markers == 4 and bench.runtime.stats.lockstep_timeouts == 0
    assert bench.runtime.stats.neighbour_states == relayed_total
    assert bench.runtime.firmware_link.stats.dropped == 0

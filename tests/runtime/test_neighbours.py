"""What a robot keeps of its neighbours (NeighbourTable) and which of them the contract uses (build_robot_step)."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Contract, build_robot_step
from runtime.messages import NeighbourState
from runtime.neighbours import FORGET_AFTER_S, Forgotten, Hearing, NeighbourTable

ME = 3
TAU = CONTRACT_V1.tau_s


def state(robot: int, seq: int, time_s: float, x: float = 0.0) -> NeighbourState:
    return NeighbourState(robot, seq, time_s, (x, 0.0, 0.0), (0.1,) * 8)


# ---- NeighbourTable ----------------------------------------------------------------------------
def test_table_keeps_the_newest_state_per_neighbour_by_time_then_seq():
    table = NeighbourTable(ME, TAU, whole_tick_ages=True)
    assert table.hear(state(5, 10, 2.0))
    assert table.hear(state(5, 9, 1.8))  # late and older: counted as heard, not kept
    assert table.held() == [state(5, 10, 2.0)]
    table.hear(state(5, 3, 2.2))  # newer time wins even with a lower seq (a restarted sender)
    assert table.held() == [state(5, 3, 2.2)]
    table.hear(state(5, 4, 2.2, x=1.0))  # same time: the higher seq
    assert table.held() == [state(5, 4, 2.2, x=1.0)]


def test_table_ignores_our_own_state_heard_back_and_lists_neighbours_in_robot_id_order():
    table = NeighbourTable(ME, TAU, whole_tick_ages=False)
    assert not table.hear(state(ME, 1, 0.0))
    for rid in (9, 2, 7):
        table.hear(state(rid, 1, 0.0))
    assert [s.robot_id for s in table.held()] == [2, 7, 9] and len(table) == 3
    table.clear()
    assert table.held() == []


def test_table_forgets_states_older_than_ten_seconds_by_my_clock():
    table = NeighbourTable(ME, TAU, whole_tick_ages=False)
    table.hear(state(4, 1, 0.0))
    table.hear(state(6, 1, 0.5))
    table.forget_old(FORGET_AFTER_S + 0.5)  # robot 6 is exactly 10 s old: kept
    assert [s.robot_id for s in table.held()] == [6]


def test_a_state_more_than_one_tick_ahead_of_my_clock_is_refused_and_cannot_hide_the_neighbour():
    table = NeighbourTable(ME, TAU, whole_tick_ages=True)
    genuine = state(5, 10, 2.0)
    assert table.hear(genuine, my_clock_s=2.0) is Hearing.HEARD
    assert table.hear(state(5, 11, 4_294_967.0), my_clock_s=2.0) is Hearing.FUTURE  # the far-future stamp
    assert not table.hear(state(5, 11, 2.0 + TAU + 0.001), my_clock_s=2.0)  # just over a tick: refused too
    assert table.held() == [genuine]
    # exactly one tick ahead (in lockstep a neighbour's state of tick t may come before my frame t),
    # computed by another process in floating point: kept
    ahead = state(5, 11, 11 * 0.2)  # 2.2000000000000006 - 2.0 > 0.2
    assert table.hear(ahead, my_clock_s=10 * 0.2) is Hearing.HEARD and table.held() == [ahead]
    assert table.hear(state(ME, 1, 9e6), my_clock_s=2.0) is Hearing.OWN


def test_a_state_heard_before_i_had_a_clock_is_forgotten_once_it_is_far_ahead_or_old():
    table = NeighbourTable(ME, TAU, whole_tick_ages=False)
    assert table.hear(state(5, 1, 4_294_967.0))  # no frame yet: nothing to judge it by
    table.hear(state(6, 1, 0.5))
    table.hear(state(7, 1, 11.0))
    assert table.forget_old(11.0) == Forgotten(expired=1, future=1)
    assert [s.robot_id for s in table.held()] == [7]
    table.hear(state(5, 2, 11.0), my_clock_s=11.0)  # the genuine robot 5 is back in the table
    assert [s.robot_id for s in table.held()] == [5, 7]


def test_a_spoofed_state_slightly_newer_than_the_genuine_one_wins_until_the_genuine_one_overtakes_it():
    # the limit of an unsigned link: nothing tells a state 0.15 s ahead from jitter
    table = NeighbourTable(ME, TAU, whole_tick_ages=False)
    table.hear(state(5, 10, 2.0), my_clock_s=2.05)
    spoof = state(5, 10, 2.15, x=9.0)
    assert table.hear(spoof, my_clock_s=2.05) and table.held() == [spoof]
    table.hear(state(5, 11, 2.2), my_clock_s=2.25)
    assert table.held() == [state(5, 11, 2.2)]


def test_lockstep_ages_are_whole_ticks_as_the_twin_computes_them():
    table = NeighbourTable(ME, TAU, whole_tick_ages=True)
    states = [state(4, 1, 1.4), state(5, 1, 0.8), state(6, 1, 1.2)]
    ages = table.ages_s(states, 1.4, since_frame_s=0.123)  # elapsed time does not count in lockstep
    # 1.4 - 0.8 is 0.5999999999999999 in floating point; three whole ticks are 0.6000000000000001: stale
    np.testing.assert_array_equal(ages, [0.0, 3 * TAU, TAU])
    assert ages[1] > CONTRACT_V1.max_message_age_s


def test_realtime_ages_add_the_time_since_my_frame_and_forgive_jitter_up_to_one_tau():
    table = NeighbourTable(ME, TAU, whole_tick_ages=False)
    states = [state(4, 1, 2.0), state(5, 1, 2.1), state(6, 1, 2.35), state(7, 1, 1.5)]
    ages = table.ages_s(states, 2.0, since_frame_s=0.05)  # my clock reads 2.05
    assert ages[0] == pytest.approx(0.05)
    assert ages[1] == 0.0  # 0.05 s ahead of my clock: jitter, counts as fresh
    assert ages[2] == pytest.approx(-0.3)  # more than tau ahead: left negative, so the contract drops it
    assert ages[3] == pytest.approx(0.55)
    assert table.ages_s([], 2.0, 0.0).shape == (0,)


# ---- build_robot_step: the neighbours it chose -------------------------------------------------
def robot_step(xy: list[tuple[float, float]], ages: list[float], contract: Contract = CONTRACT_V1):
    m = len(xy)
    poses = np.array([[x, y, 0.0] for x, y in xy]).reshape(m, 3)
    readings = np.arange(m * 8, dtype=np.float32).reshape(m, 8) / (m * 8)
    return build_robot_step(np.zeros(8), np.zeros(3), poses, readings, np.array(ages, dtype=float).reshape(m), 0,
                            contract), readings


def test_robot_step_chooses_the_two_nearest_fresh_neighbours_and_fills_their_blocks_nearest_first():
    step, readings = robot_step([(1.0, 0.0), (0.3, 0.4), (0.1, 0.0), (0.2, 0.0)], [0.2, 0.0, 0.8, 0.6])
    assert step.fresh == (True, True, False, True)  # 0.8 s is stale; 0.6 s is the limit, still fresh
    assert step.chosen == (3, 1)  # 0.2 m, then 0.5 m; the nearest (0.1 m) is stale
    assert step.distances_m == pytest.approx((1.0, 0.5, 0.1, 0.2))
    s = CONTRACT_V1.feature_slices()
    np.testing.assert_array_equal(step.features[s["neighbour1_readings"]], readings[3])
    np.testing.assert_array_equal(step.features[s["neighbour2_readings"]], readings[1])
    assert step.features[s["neighbour1_distance"]][0] == np.float32(0.2 / 2.0)
    assert step.features.shape == (CONTRACT_V1.features_per_step,)


def test_robot_step_ties_go_to_the_earlier_message_and_nobody_fresh_is_the_absent_encoding():
    step, _ = robot_step([(0.0, 0.5), (0.5, 0.0), (-0.5, 0.0)], [0.0, 0.0, 0.0])
    assert step.chosen == (0, 1)
    step, _ = robot_step([(0.5, 0.0)], [np.nan])
    assert step.chosen == () and step.fresh == (False,)
    s = CONTRACT_V1.feature_slices()
    assert step.features[s["neighbour1_distance"]][0] == CONTRACT_V1.absent_neighbour_distance
    step, _ = robot_step([], [])
    assert (step.chosen, step.fresh, step.distances_m) == ((), (), ())


def test_robot_step_chooses_as_many_as_the_contract_has_neighbour_blocks():
    step, _ = robot_step([(0.4, 0.0), (0.1, 0.0), (0.3, 0.0), (0.2, 0.0)], [0.0] * 4, Contract(n_neighbours=3))
    assert step.chosen == (1, 3, 2)

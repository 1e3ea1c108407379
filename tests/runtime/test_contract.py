"""The observation contract: layout, normalisation, neighbour selection, window alignment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.contract import (
    CONTRACT_V1,
    Action,
    Contract,
    ObservationWindow,
    build_step_features,
    contract_diff,
    readings_from_distances,
)
from runtime.errors import ContractError

C = CONTRACT_V1
SL = C.feature_slices()


def _step(own_pose, nb_poses, nb_ages, prev=Action.STOP, own_read=None, nb_read=None):
    n_nb = len(nb_poses)
    own_read = np.zeros((1, 8)) if own_read is None else np.asarray(own_read, dtype=float)[None]
    nb_read = np.zeros((1, n_nb, 8)) if nb_read is None else np.asarray(nb_read, dtype=float)[None]
    return build_step_features(
        own_read,
        np.asarray(own_pose, dtype=float)[None],
        np.asarray(nb_poses, dtype=float).reshape(1, n_nb, 3),
        nb_read,
        np.asarray(nb_ages, dtype=float).reshape(1, n_nb),
        np.array([prev]),
    )[0]


def test_layout_is_132_features_as_in_the_thesis():
    assert C.window_shape == (4, 33)
    assert C.history_k * C.features_per_step == 132
    assert [s.stop - s.start for s in SL.values()] == [8, 8, 1, 1, 8, 1, 1, 5]
    assert SL["previous_action"] == slice(28, 33)


def test_readings_normalise_range_and_nothing_seen():
    r = readings_from_distances(np.array([0.0, 0.01, 0.50, 0.255, 0.51, np.inf, np.nan, 0.004]))
    # 0.255 quantises to 0.26 m; 0.51 is beyond range; below the minimum range reads closest
    np.testing.assert_allclose(r, [1.0, 1.0, 0.0, 1 - 0.25 / 0.49, 0.0, 0.0, 0.0, 1.0], atol=1e-6)
    # 0.50 m is the edge of range: seen, reading exactly 0 by the formula
    assert r[2] == pytest.approx(0.0, abs=1e-6)


def test_readings_are_quantised_to_one_centimetre():
    a = readings_from_distances(np.array([0.2049, 0.2001, 0.1951]))
    assert a[0] == a[1] == a[2] == pytest.approx(1 - (0.20 - 0.01) / 0.49, abs=1e-6)


def test_two_nearest_fresh_neighbours_fill_the_blocks_nearest_first():
    own = (0.0, 0.0, 0.0)
    poses = [(0.5, 0.0, 0.0), (0.0, 0.2, 0.0), (-0.1, 0.0, 0.0), (0.05, 0.0, 0.0)]
    ages = [0.0, 0.2, 0.4, 5.0]  # the closest one is stale: ignored
    nb_read = np.arange(32, dtype=float).reshape(4, 8) / 40.0
    f = _step(own, poses, ages, nb_read=nb_read)
    # nearest fresh: (-0.1, 0) at 0.1 m, bearing pi -> -1 after wrapping; then (0, 0.2) at 0.2 m, bearing +pi/2
    assert f[SL["neighbour1_distance"]][0] == pytest.approx(0.1 / C.distance_scale_m)
    assert f[SL["neighbour1_bearing"]][0] == pytest.approx(-1.0)
    np.testing.assert_allclose(f[SL["neighbour1_readings"]], nb_read[2], atol=1e-7)
    assert f[SL["neighbour2_distance"]][0] == pytest.approx(0.2 / C.distance_scale_m)
    assert f[SL["neighbour2_bearing"]][0] == pytest.approx(0.5)
    np.testing.assert_allclose(f[SL["neighbour2_readings"]], nb_read[1], atol=1e-7)


def test_bearing_is_in_my_body_frame():
    # I face +y (yaw pi/2); a neighbour at +x is to my right: bearing -pi/2
    f = _step((0.0, 0.0, math.pi / 2), [(0.3, 0.0, 0.0)], [0.0])
    assert f[SL["neighbour1_bearing"]][0] == pytest.approx(-0.5)


def test_absent_neighbours_use_the_contract_encoding():
    f = _step((0.0, 0.0, 0.0), [(0.3, 0.0, 0.0)], [np.nan])
    for j in (1, 2):
        assert np.all(f[SL[f"neighbour{j}_readings"]] == 0.0)
        assert f[SL[f"neighbour{j}_distance"]][0] == C.absent_neighbour_distance
        assert f[SL[f"neighbour{j}_bearing"]][0] == C.absent_neighbour_bearing
    # no messages at all (m = 0) gives the same block
    g = _step((0.0, 0.0, 0.0), [], [])
    np.testing.assert_array_equal(f, g)


def test_message_age_limit_is_inclusive():
    fresh = _step((0, 0, 0), [(0.3, 0, 0)], [C.max_message_age_s])
    stale = _step((0, 0, 0), [(0.3, 0, 0)], [C.max_message_age_s + 1e-6])
    assert fresh[SL["neighbour1_distance"]][0] == pytest.approx(0.15)
    assert stale[SL["neighbour1_distance"]][0] == C.absent_neighbour_distance


def test_far_neighbour_distance_saturates():
    f = _step((0, 0, 0), [(10.0, 0, 0)], [0.0])
    assert f[SL["neighbour1_distance"]][0] == 1.0


def test_previous_action_is_one_hot():
    f = _step((0, 0, 0), [], [], prev=Action.ROTATE_CW)
    np.testing.assert_array_equal(f[SL["previous_action"]], [0, 0, 0, 0, 1])


def test_batched_rows_equal_single_robot_calls():
    rng = np.random.default_rng(3)
    n, m = 6, 5
    own_r = rng.random((n, 8))
    own_p = rng.normal(size=(n, 3))
    nb_p = rng.normal(size=(n, m, 3))
    nb_r = rng.random((n, m, 8))
    ages = rng.uniform(0, 1.0, size=(n, m))
    prev = rng.integers(0, 5, size=n)
    batch = build_step_features(own_r, own_p, nb_p, nb_r, ages, prev)
    for i in range(n):
        one = build_step_features(own_r[i : i + 1], own_p[i : i + 1], nb_p[i : i + 1], nb_r[i : i + 1], ages[i : i + 1], prev[i : i + 1])
        np.testing.assert_array_equal(batch[i], one[0])


def test_window_is_oldest_first_and_pads_with_the_first_block():
    win = ObservationWindow(2)
    blocks = [np.full((2, 33), float(t)) for t in range(6)]
    first = win.push(blocks[0])
    assert first.shape == (2, 4, 33)
    assert np.all(first == 0.0)  # padded by repeating block 0
    win.push(blocks[1])
    w = win.push(blocks[2])
    np.testing.assert_array_equal(w[:, :, 0], [[0, 0, 1, 2], [0, 0, 1, 2]])
    win.push(blocks[3])
    w = win.push(blocks[4])
    np.testing.assert_array_equal(w[0, :, 0], [1, 2, 3, 4])


def test_window_steps_stay_aligned_to_one_tick():
    """Every feature of a window row comes from the same tick (no mixing of ticks within a block)."""
    win = ObservationWindow(3)
    for t in range(7):
        step = np.full((3, 33), float(t)) + np.arange(3)[:, None] * 100.0
        w = win.push(step)
    for row in range(4):
        # each block is constant across its 33 features: built from exactly one tick
        assert np.all(w[:, row, :] == w[:, row, :1])
    np.testing.assert_array_equal(w[1, :, 0], [103, 104, 105, 106])


def test_window_reset_of_one_robot_pads_only_that_row():
    win = ObservationWindow(2)
    for t in range(4):
        win.push(np.full((2, 33), float(t)))
    win.reset(np.array([1]))
    w = win.push(np.full((2, 33), 9.0))
    np.testing.assert_array_equal(w[0, :, 0], [1, 2, 3, 9])
    np.testing.assert_array_equal(w[1, :, 0], [9, 9, 9, 9])


def test_fingerprint_changes_with_any_field_and_diff_names_it():
    other = Contract(max_message_age_s=1.0)
    assert other.fingerprint() != C.fingerprint()
    assert contract_diff(C.to_dict(), other.to_dict()) == ["max_message_age_s"]
    assert Contract.from_dict(C.to_dict()).fingerprint() == C.fingerprint()


def test_bad_shapes_are_refused_with_the_expected_shape():
    with pytest.raises(ContractError, match=r"own_readings must be \[n, 8\]"):
        build_step_features(np.zeros((1, 7)), np.zeros((1, 3)), np.zeros((1, 0, 3)), np.zeros((1, 0, 8)), np.zeros((1, 0)), np.zeros(1, int))
    with pytest.raises(ContractError, match="previous_actions"):
        build_step_features(np.zeros((1, 8)), np.zeros((1, 3)), np.zeros((1, 0, 3)), np.zeros((1, 0, 8)), np.zeros((1, 0)), np.array([7]))


def test_action_table_wheel_speeds():
    left, right = C.wheel_speeds_mps(Action.ROTATE_CCW)
    assert left == pytest.approx(-0.0265) and right == pytest.approx(0.0265)
    assert C.wheel_speeds_mps(Action.FORWARD) == (0.04, 0.04)


def test_quantised_distances_read_the_same_as_raw_ones():
    from runtime.contract import quantise_distances

    rng = np.random.default_rng(0)
    d = np.concatenate([rng.uniform(0.0, 0.6, 5000), [np.inf, np.nan, 0.125, 0.495, 0.505]])
    q = quantise_distances(d)
    assert np.all(np.isinf(q) | np.isclose(q * 100, np.round(q * 100)))
    np.testing.assert_array_equal(readings_from_distances(q), readings_from_distances(d))
    # values on the grid survive a millimetre encoding exactly (what the CAN frame carries)
    finite = np.isfinite(q)
    np.testing.assert_array_equal(readings_from_distances(np.round(q[finite] * 1000) / 1000), readings_from_distances(q[finite]))


def test_distances_from_readings_inverts_the_reading_rule_on_the_grid():
    from runtime.contract import distances_from_readings, quantise_distances, readings_from_distances

    d = np.array([0.0, 0.005, 0.01, 0.02, 0.137, 0.35, 0.5, 0.51, np.inf, np.nan])
    back = distances_from_readings(readings_from_distances(d))
    # touching reads as the minimum range; exactly the maximum range reads 0, i.e. nothing seen
    expected = np.maximum(quantise_distances(d), CONTRACT_V1.range_min_m)
    expected[6] = np.inf
    np.testing.assert_array_equal(back, expected)

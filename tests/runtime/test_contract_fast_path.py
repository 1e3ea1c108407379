"""The one-robot path (``build_robot_step``) is bit-identical to the batched ``build_step_features``.

The deployed runtime builds its features for its one robot (the fast path); the twin and
the SIL reference run batched over n robots.  Lockstep SIL must match the in-process twin tick for
tick, so the two paths must agree bit for bit, including ties, stale/NaN/negative ages, ages
at the freshness limit, coincident poses and poses that overflow float32.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from runtime import contract as contract_module
from runtime.contract import CONTRACT_V1, Contract, build_robot_step, build_step_features

AGES = np.array([0.0, 0.2, 0.4, 0.6, 0.6000000000000001, 0.5999999999999999, -0.1, -0.0, np.nan, np.inf, -np.inf])


def random_case(rng: np.random.Generator, m: int):
    own = rng.uniform(0.0, 1.0, (1, 8)).astype(np.float32)
    own[0, rng.random(8) < 0.3] = 0.0
    pose = np.array([[rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-7, 7)]])
    nb_pose = pose[:, None, :] + rng.normal(0.0, rng.choice([0.05, 0.5, 3.0]), (1, m, 3))
    kind = rng.integers(0, 6)
    if m and kind == 0:
        nb_pose[0, rng.integers(0, m)] = pose[0]  # on top of me: distance 0, bearing atan2(0, 0)
    if m >= 2 and kind == 1:
        nb_pose[0, 1] = nb_pose[0, 0]  # a tie: message order decides
    if m and kind == 2:
        nb_pose[0, rng.integers(0, m), rng.integers(0, 3)] = rng.choice([np.nan, 1e39, -1e39])
    if m >= 3 and kind == 3:
        # mirror images: equal distances, different bearings
        d = nb_pose[0, 0, :2] - pose[0, :2]
        nb_pose[0, 1, :2] = pose[0, :2] - d
        nb_pose[0, 2, :2] = pose[0, :2] + d[::-1]
    nb_read = rng.uniform(0.0, 1.0, (1, m, 8)).astype(np.float32)
    ages = np.where(rng.random((1, m)) < 0.6, rng.choice(AGES, (1, m)), rng.uniform(-0.3, 1.0, (1, m)))
    prev = rng.integers(0, 5, 1)
    if rng.random() < 0.2:
        prev = prev.astype(np.float64)  # the contract accepts any numeric dtype
    return own, pose, nb_pose, nb_read, ages, prev


def batched_reference(own, pose, nb_pose, nb_read, ages, prev, contract: Contract = CONTRACT_V1) -> np.ndarray:
    """The batched path on the same inputs, converted exactly as build_step_features converts them."""
    return contract_module._batched_features(
        np.asarray(own, dtype=np.float32),
        np.asarray(pose, dtype=np.float32).astype(np.float64),
        np.asarray(nb_pose, dtype=np.float32).astype(np.float64),
        np.asarray(nb_read, dtype=np.float32),
        np.asarray(ages, dtype=np.float64),
        np.asarray(prev),
        contract,
    )


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


@pytest.mark.parametrize(
    ("contract", "n_cases"),
    [(CONTRACT_V1, 1800), (Contract(n_neighbours=3, max_message_age_s=np.inf), 450)],
    ids=["v1", "3-neighbours"],
)
def test_one_robot_path_is_bit_identical_to_the_batched_path(contract, n_cases):
    rng = np.random.default_rng(2024)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflowing poses warn in both paths alike
        for case in range(n_cases):
            m = case % 9 if case % 10 else 17 + case % 7  # 0..8 messages; sometimes more
            own, pose, nb_pose, nb_read, ages, prev = random_case(rng, m)
            fast = build_robot_step(own[0], pose[0], nb_pose[0], nb_read[0], ages[0], prev[0], contract).features[None]
            reference = batched_reference(own, pose, nb_pose, nb_read, ages, prev, contract)
            np.testing.assert_array_equal(bits(fast), bits(reference), err_msg=f"case {case}, m={m}")
            # build_step_features at n = 1 (a caller with a batch of one) gives the same block
            as_batch = build_step_features(own, pose, nb_pose, nb_read, ages, prev, contract)
            np.testing.assert_array_equal(bits(as_batch), bits(reference), err_msg=f"case {case}, m={m}, n=1")
            if case % 4 == 0:
                # and the same robot as one row of a batch, as the twin computes it
                others = [random_case(rng, m) for _ in range(2)]
                mine = (own, pose, nb_pose, nb_read, ages, prev.astype(np.int64))
                stacked = [np.concatenate(parts) for parts in zip(others[0], mine, others[1])]
                row = build_step_features(*stacked, contract)[1:2]
                np.testing.assert_array_equal(bits(fast), bits(row), err_msg=f"case {case} in a batch")


def test_fast_path_is_taken_for_one_robot_and_refuses_the_same_bad_input(monkeypatch):
    calls = []
    original = contract_module._one_robot_step
    monkeypatch.setattr(contract_module, "_one_robot_step", lambda *a: calls.append(1) or original(*a))
    rng = np.random.default_rng(1)
    build_step_features(*random_case(rng, 3))
    assert calls == [1]
    own, pose, nb_pose, nb_read, ages, _ = random_case(rng, 3)
    for bad in (np.array([5]), np.array([-1]), np.array([np.nan])):
        with pytest.raises(contract_module.ContractError, match="previous_actions"):
            build_step_features(own, pose, nb_pose, nb_read, ages, bad)
        with pytest.raises(contract_module.ContractError, match="previous_action"):
            build_robot_step(own[0], pose[0], nb_pose[0], nb_read[0], ages[0], bad[0])
    assert calls == [1]


def test_absent_block_template_cannot_be_corrupted_by_a_caller():
    rng = np.random.default_rng(3)
    first = build_step_features(*random_case(rng, 0))
    first[:] = 7.0  # the caller owns its result
    again = build_step_features(np.zeros((1, 8)), np.zeros((1, 3)), np.zeros((1, 0, 3)), np.zeros((1, 0, 8)),
                                np.zeros((1, 0)), np.array([0]))
    slices = CONTRACT_V1.feature_slices()
    assert again[0, slices["neighbour1_distance"]] == 1.0 and again[0, slices["own_readings"]].sum() == 0.0
    mine = build_robot_step(np.zeros(8), np.zeros(3), np.zeros((0, 3)), np.zeros((0, 8)), np.zeros(0), 0).features
    mine[:] = 7.0
    again = build_robot_step(np.zeros(8), np.zeros(3), np.zeros((0, 3)), np.zeros((0, 8)), np.zeros(0), 0).features
    assert again[slices["neighbour1_distance"]] == 1.0 and again[slices["own_readings"]].sum() == 0.0

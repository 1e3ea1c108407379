"""Behaviour of the prioritized replay memory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError, ContractError
from training.replay import PrioritizedReplay, linear_beta

SHAPE = CONTRACT_V1.window_shape


def transitions(ids: np.ndarray, terminated: bool = False):
    """Transitions whose obs[:, 0, 0] carries an id, so tests can tell rows apart."""
    ids = np.asarray(ids, dtype=np.float32)
    n = ids.shape[0]
    obs = np.zeros((n, *SHAPE), dtype=np.float32)
    obs[:, 0, 0] = ids
    next_obs = obs + 0.5
    return obs, np.arange(n) % 5, ids * 10.0, next_obs, np.full(n, terminated)


def stored_ids(replay: PrioritizedReplay) -> set[float]:
    return set(replay.state_dict()["obs"][:, 0, 0].tolist())


def test_sampling_frequencies_follow_priorities_to_the_alpha() -> None:
    alpha = 0.9
    replay = PrioritizedReplay(8, alpha=alpha, xi=1e-3, seed=0)
    rows = replay.add_batch(*transitions(np.arange(8)))
    # a spread wide enough that dropping alpha or rounding P to 3 decimals moves bins by > tolerance
    td = np.array([0.0, 0.05, 0.2, 0.5, 1.0, 2.0, 4.0, 8.0])
    replay.update_priorities(rows, td)
    p_alpha = (np.abs(td) + 1e-3) ** alpha
    expected = p_alpha / p_alpha.sum()

    counts = np.zeros(8)
    for _ in range(200):
        counts += np.bincount(replay.sample(1000, beta=0.5).indices, minlength=8)
    freq = counts / counts.sum()

    np.testing.assert_allclose(freq, expected, atol=0.003)
    np.testing.assert_allclose(replay.probabilities(rows), expected, rtol=1e-12)
    assert stats.chisquare(counts, counts.sum() * expected).pvalue > 1e-3
    # the row with zero TD error still gets sampled (xi keeps its priority positive)
    assert counts[0] > 0


def test_sampled_arrays_are_the_stored_transitions() -> None:
    replay = PrioritizedReplay(16, seed=1)
    obs, action, reward, next_obs, term = transitions(np.arange(10))
    term[3] = True
    replay.add_batch(obs, action, reward, next_obs, term)
    batch = replay.sample(64, beta=0.4)
    np.testing.assert_array_equal(batch.obs, obs[batch.indices])
    np.testing.assert_array_equal(batch.next_obs, next_obs[batch.indices])
    np.testing.assert_array_equal(batch.action, action[batch.indices])
    np.testing.assert_array_equal(batch.reward, reward[batch.indices].astype(np.float32))
    np.testing.assert_array_equal(batch.terminated, term[batch.indices])
    assert batch.obs.shape == (64, *SHAPE) and batch.obs.dtype == np.float32
    assert batch.action.dtype == np.int64 and batch.terminated.dtype == np.bool_
    assert len(batch) == 64


def test_full_memory_evicts_the_lowest_priority_transitions() -> None:
    replay = PrioritizedReplay(8, seed=0)
    rows = replay.add_batch(*transitions(np.arange(8)))
    td = np.array([5.0, 0.1, 7.0, 0.3, 3.0, 0.2, 6.0, 4.0])  # lowest: ids 1, 5, 3
    replay.update_priorities(rows, td)

    new_rows = replay.add_batch(*transitions(np.array([100, 101, 102])))

    assert len(replay) == 8
    assert sorted(new_rows.tolist()) == [1, 3, 5]
    assert stored_ids(replay) == {0, 2, 4, 6, 7, 100, 101, 102}
    # the survivors keep their priorities; the newcomers enter at p_MAX = 7 + xi
    np.testing.assert_allclose(replay.priorities(np.array([0, 2, 4, 6, 7])), td[[0, 2, 4, 6, 7]] + 1e-3)
    np.testing.assert_allclose(replay.priorities(new_rows), 7.0 + 1e-3)


def test_batch_larger_than_free_space_fills_the_tail_then_evicts_older_lowest() -> None:
    replay = PrioritizedReplay(8, seed=0)
    rows = replay.add_batch(*transitions(np.arange(6)))
    replay.update_priorities(rows, np.array([0.5, 0.1, 0.9, 0.2, 0.3, 0.8]))
    # all priorities below p_MAX = 1, so a newcomer would be the lowest only if it could be chosen

    replay.add_batch(*transitions(np.array([100, 101, 102, 103, 104])))  # 2 free, 3 evicted

    assert len(replay) == 8
    assert stored_ids(replay) == {0, 2, 5, 100, 101, 102, 103, 104}


def test_eviction_in_a_large_memory_removes_exactly_the_k_lowest() -> None:
    rng = np.random.default_rng(5)
    replay = PrioritizedReplay(1000, seed=0)  # not a power of two: 24 padding leaves
    rows = replay.add_batch(*transitions(np.arange(1000)))
    td = rng.permutation(1000) * 0.01  # distinct priorities
    replay.update_priorities(rows, td)
    replay.add_batch(*transitions(np.arange(2000, 2137)))
    lowest = set(np.argsort(td)[:137].tolist())
    assert stored_ids(replay) == (set(range(1000)) - lowest) | set(range(2000, 2137))


def test_eviction_never_removes_transitions_of_the_same_batch_even_on_ties() -> None:
    replay = PrioritizedReplay(4, seed=0)
    replay.add_batch(*transitions(np.arange(4)))  # all at p_MAX = 1: every priority ties
    replay.add_batch(*transitions(np.array([100, 101, 102])))
    assert {100, 101, 102} <= stored_ids(replay)
    replay.add_batch(*transitions(np.array([200, 201, 202, 203])))  # a batch of the full capacity
    assert stored_ids(replay) == {200, 201, 202, 203}


def test_batch_larger_than_capacity_is_refused() -> None:
    replay = PrioritizedReplay(4, seed=0)
    with pytest.raises(ContractError, match="at most 4"):
        replay.add_batch(*transitions(np.arange(5)))


def test_new_transitions_enter_at_max_priority_and_begin_stage_resets_it() -> None:
    replay = PrioritizedReplay(16, alpha=0.9, xi=1e-3, seed=0)
    first = replay.add_batch(*transitions(np.arange(3)))
    np.testing.assert_allclose(replay.priorities(first), 1.0)  # p_MAX = 1 at the start

    replay.update_priorities(first, np.array([0.2, 2.5, -0.4]))
    assert replay.max_priority == pytest.approx(2.5 + 1e-3)
    second = replay.add_batch(*transitions(np.array([10, 11])))
    np.testing.assert_allclose(replay.priorities(second), 2.5 + 1e-3)

    replay.update_priorities(first, np.array([0.1, 0.1, 0.1]))  # p_MAX is the max seen, it stays
    assert replay.max_priority == pytest.approx(2.5 + 1e-3)

    replay.begin_stage()
    third = replay.add_batch(*transitions(np.array([20])))
    np.testing.assert_allclose(replay.priorities(third), 1.0)
    assert len(replay) == 6  # a new stage keeps the memory


def test_importance_weights_are_normalised_n_p_to_the_minus_beta() -> None:
    alpha, xi, beta = 0.5, 1e-3, 0.7
    replay = PrioritizedReplay(4, alpha=alpha, xi=xi, seed=3)
    rows = replay.add_batch(*transitions(np.arange(4)))
    td = np.array([3.0, 1.0, 0.25, 8.0])
    replay.update_priorities(rows, td)

    p = (td + xi) ** alpha
    prob = p / p.sum()
    w_all = (4 * prob) ** (-beta)
    expected = w_all / w_all.max()  # max over the memory, not over the batch

    batch = replay.sample(2, beta=beta)  # a batch that may miss the lowest-priority row
    np.testing.assert_allclose(batch.weights, expected[batch.indices], rtol=1e-6)
    big = replay.sample(400, beta=beta)
    assert set(big.indices.tolist()) == {0, 1, 2, 3}
    np.testing.assert_allclose(big.weights, expected[big.indices], rtol=1e-6)
    assert big.weights[big.indices == 2].max() == pytest.approx(1.0)  # the least likely row
    np.testing.assert_allclose(replay.sample(50, beta=0.0).weights, 1.0)


def test_beta_schedule_runs_from_0_1_to_1() -> None:
    assert linear_beta(0.0) == pytest.approx(0.1)
    assert linear_beta(1.0) == pytest.approx(1.0)
    assert linear_beta(0.5) == pytest.approx(0.55)
    assert linear_beta(2.0) == pytest.approx(1.0)  # clipped, never past the end value
    assert linear_beta(-1.0) == pytest.approx(0.1)


def test_state_dict_round_trip_gives_identical_subsequent_samples(tmp_path) -> None:
    rng = np.random.default_rng(7)
    replay = PrioritizedReplay(64, seed=11)
    for _ in range(12):
        n = 7
        replay.add_batch(
            rng.random((n, *SHAPE), dtype=np.float32),
            rng.integers(0, 5, n),
            rng.normal(size=n),
            rng.random((n, *SHAPE), dtype=np.float32),
            rng.random(n) < 0.2,
        )
        batch = replay.sample(16, beta=0.3)
        replay.update_priorities(batch.indices, rng.normal(size=16))

    path = tmp_path / "replay.npz"
    np.savez(path, **replay.state_dict())
    with np.load(path, allow_pickle=False) as data:
        restored = PrioritizedReplay(64, seed=999)
        restored.load_state_dict(dict(data))

    assert len(restored) == len(replay)
    assert restored.max_priority == replay.max_priority
    for _ in range(5):
        a, b = replay.sample(32, beta=0.6), restored.sample(32, beta=0.6)
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.weights, b.weights)
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.terminated, b.terminated)
        td = rng.normal(size=32)
        replay.update_priorities(a.indices, td)
        restored.update_priorities(b.indices, td)
    extra = transitions(np.array([500, 501, 502]))
    np.testing.assert_array_equal(replay.add_batch(*extra), restored.add_batch(*extra))


def test_state_dict_refuses_a_memory_of_another_capacity() -> None:
    replay = PrioritizedReplay(8, seed=0)
    replay.add_batch(*transitions(np.arange(3)))
    with pytest.raises(ConfigError, match="capacity"):
        PrioritizedReplay(16, seed=0).load_state_dict(replay.state_dict())


def id_priorities(replay: PrioritizedReplay) -> dict[float, float]:
    if len(replay) == 0:
        return {}
    ids = replay.state_dict()["obs"][:, 0, 0]
    return dict(zip(ids.tolist(), replay.priorities().tolist()))


@settings(max_examples=40, deadline=None)
@given(
    capacity=st.integers(1, 40),
    ops=st.lists(
        st.tuples(st.integers(1, 12), st.lists(st.floats(-50, 50), min_size=1, max_size=12)),
        min_size=1,
        max_size=8,
    ),
)
def test_trees_stay_consistent_with_the_stored_priorities(capacity: int, ops) -> None:
    replay = PrioritizedReplay(capacity, alpha=0.7, seed=0)
    next_id = 0
    for n_add, tds in ops:
        n_add = min(n_add, capacity)
        before = id_priorities(replay)
        new_ids = set(range(next_id, next_id + n_add))
        replay.add_batch(*transitions(np.arange(next_id, next_id + n_add)))
        next_id += n_add
        after = id_priorities(replay)
        assert new_ids <= set(after)
        evicted = set(before) - set(after)
        assert len(evicted) == max(0, len(before) + n_add - capacity)
        if evicted:  # every evicted row had a priority no higher than any surviving old row
            survivors = set(before) & set(after)
            if survivors:
                assert max(before[i] for i in evicted) <= min(before[i] for i in survivors)
        idx = replay.sample(len(tds), beta=0.5).indices
        replay.update_priorities(idx, np.array(tds))
        leaves = replay.priorities() ** 0.7
        assert replay.total_priority == pytest.approx(leaves.sum(), rel=1e-9)
        np.testing.assert_allclose(replay.probabilities().sum(), 1.0)
        assert len(replay) == min(next_id, capacity)


def test_bad_input_is_refused_with_a_clear_error() -> None:
    replay = PrioritizedReplay(8, seed=0)
    obs, action, reward, next_obs, term = transitions(np.arange(2))
    with pytest.raises(ContractError, match=r"\[n, 4, 33\]"):
        replay.add_batch(obs[:, :, :10], action, reward, next_obs, term)
    with pytest.raises(ContractError, match="bool"):
        replay.add_batch(obs, action, reward, next_obs, term.astype(int))
    with pytest.raises(ContractError, match="empty"):
        replay.sample(4, beta=0.5)
    replay.add_batch(obs, action, reward, next_obs, term)
    with pytest.raises(ContractError, match=r"\[0, 2\)"):
        replay.update_priorities(np.array([5]), np.array([1.0]))
    with pytest.raises(ContractError, match="non-finite"):
        replay.update_priorities(np.array([0]), np.array([np.nan]))
    with pytest.raises(ConfigError):
        PrioritizedReplay(0)

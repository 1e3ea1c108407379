"""Behaviour of Boltzmann and epsilon-greedy exploration."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import ConfigError, ContractError
from training.exploration import (
    boltzmann_action,
    boltzmann_probabilities,
    epsilon_greedy_action,
    greedy_action,
    linear_temperature,
)

Q = np.array([[0.1, 0.9, -0.3, 0.5, 0.0], [2.0, -1.0, 0.0, 1.9, 3.0], [-5.0, -4.0, -4.5, -6.0, -4.1]])


def test_zero_or_tiny_temperature_is_greedy() -> None:
    rng = np.random.default_rng(0)
    greedy = np.argmax(Q, axis=1)
    for temperature in (0.0, 1e-9, 1e-7):
        for _ in range(20):
            np.testing.assert_array_equal(boltzmann_action(Q, temperature, rng), greedy)
    np.testing.assert_array_equal(boltzmann_probabilities(Q, 0.0).argmax(axis=1), greedy)
    np.testing.assert_array_equal(boltzmann_probabilities(Q, 0.0).sum(axis=1), 1.0)


def test_high_temperature_is_near_uniform() -> None:
    rng = np.random.default_rng(1)
    q = np.repeat(Q[1:2], 100_000, axis=0)
    freq = np.bincount(boltzmann_action(q, 1e6, rng), minlength=5) / q.shape[0]
    np.testing.assert_allclose(freq, 0.2, atol=0.01)


def test_frequencies_match_softmax_of_q_over_t() -> None:
    rng = np.random.default_rng(2)
    temperature = 0.5
    for row in Q:
        q = np.repeat(row[None], 100_000, axis=0)
        expected = np.exp(row / temperature) / np.exp(row / temperature).sum()
        freq = np.bincount(boltzmann_action(q, temperature, rng), minlength=5) / q.shape[0]
        np.testing.assert_allclose(freq, expected, atol=0.006)
        np.testing.assert_allclose(boltzmann_probabilities(row[None], temperature)[0], expected, rtol=1e-12)


def test_softmax_is_stable_for_large_q_over_t() -> None:
    q = np.array([[1000.0, 999.0, -1000.0, 0.0, 1000.0]])
    probs = boltzmann_probabilities(q, 0.01)
    assert np.all(np.isfinite(probs))
    np.testing.assert_allclose(probs[0], [0.5, 0.0, 0.0, 0.0, 0.5], atol=1e-12)
    actions = boltzmann_action(np.repeat(q, 1000, axis=0), 0.01, np.random.default_rng(3))
    assert set(actions.tolist()) == {0, 4}


def test_same_generator_state_gives_same_actions() -> None:
    a = boltzmann_action(np.repeat(Q, 50, axis=0), 1.0, np.random.default_rng(9))
    b = boltzmann_action(np.repeat(Q, 50, axis=0), 1.0, np.random.default_rng(9))
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.int64 and a.shape == (150,)


def test_epsilon_greedy_mixes_greedy_and_uniform() -> None:
    rng = np.random.default_rng(4)
    np.testing.assert_array_equal(epsilon_greedy_action(Q, 0.0, rng), greedy_action(Q))
    q = np.repeat(Q[0:1], 100_000, axis=0)  # greedy action 1
    freq = np.bincount(epsilon_greedy_action(q, 0.3, rng), minlength=5) / q.shape[0]
    expected = np.full(5, 0.3 / 5)
    expected[1] += 0.7
    np.testing.assert_allclose(freq, expected, atol=0.006)
    uniform = np.bincount(epsilon_greedy_action(q, 1.0, rng), minlength=5) / q.shape[0]
    np.testing.assert_allclose(uniform, 0.2, atol=0.006)


def test_linear_temperature_runs_from_t_b_at_the_first_episode_to_zero_at_the_last() -> None:
    assert linear_temperature(4.0, 0, 100) == pytest.approx(4.0)
    assert linear_temperature(4.0, 99, 100) == 0.0
    assert linear_temperature(4.0, 33, 100) == pytest.approx(4.0 * (1 - 33 / 99))
    temps = [linear_temperature(3.0, e, 50) for e in range(50)]
    assert np.allclose(np.diff(temps), -3.0 / 49)  # the same decrement every episode
    assert linear_temperature(4.0, 150, 100) == 0.0
    assert linear_temperature(5.0, 0, 1) == 5.0


def test_bad_arguments_are_refused() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError):
        boltzmann_action(Q, -1.0, rng)
    with pytest.raises(ConfigError):
        epsilon_greedy_action(Q, 1.5, rng)
    with pytest.raises(ContractError, match="finite"):
        boltzmann_action(np.array([[np.nan, 0.0]]), 1.0, rng)
    with pytest.raises(ConfigError):
        linear_temperature(1.0, 0, 0)

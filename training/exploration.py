"""Exploration strategies (thesis 4.x eq. 4.5 and 6.1): Boltzmann and epsilon-greedy.

All functions take Q-values for n agents at once, ``q`` [n, A], and an explicit
``numpy.random.Generator``; nothing here touches a global random state.

Boltzmann: ``P(a) = exp(Q(a)/T) / sum_i exp(Q(a_i)/T)`` (eq. 4.5), computed as a softmax with
the row maximum subtracted so large Q/T never overflows.  A temperature below
``min_temperature`` (default 1e-6, including exactly 0 at the last episode of a stage) selects
the greedy action: the limit of the distribution as T -> 0 (up to ties, broken towards the
lowest action index).

Departures from the thesis: none in the rules; the greedy floor is an implementation detail that
avoids dividing by zero at the last episode, where :func:`linear_temperature` reaches 0.
"""

from __future__ import annotations

import numpy as np

from runtime.errors import ConfigError, ContractError

__all__ = [
    "DEFAULT_MIN_TEMPERATURE",
    "boltzmann_probabilities",
    "boltzmann_action",
    "epsilon_greedy_action",
    "greedy_action",
    "linear_temperature",
]

DEFAULT_MIN_TEMPERATURE = 1e-6


def _as_q(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] < 1:
        raise ContractError(f"Q-values must be [n, n_actions], got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ContractError("Q-values must be finite")
    return q


def greedy_action(q: np.ndarray) -> np.ndarray:
    """argmax_a Q [n] (int64); ties go to the lowest action index."""
    return np.argmax(_as_q(q), axis=1).astype(np.int64)


def boltzmann_probabilities(q: np.ndarray, temperature: float, min_temperature: float = DEFAULT_MIN_TEMPERATURE) -> np.ndarray:
    """softmax(Q / T) per row [n, A]; one-hot on the greedy action when T < ``min_temperature``."""
    q = _as_q(q)
    if not temperature >= 0.0:
        raise ConfigError(f"Boltzmann temperature must be >= 0, got {temperature}")
    if temperature < min_temperature:
        probs = np.zeros_like(q)
        probs[np.arange(q.shape[0]), np.argmax(q, axis=1)] = 1.0
        return probs
    z = (q - q.max(axis=1, keepdims=True)) / float(temperature)  # [n, A], max 0: no overflow
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def boltzmann_action(
    q: np.ndarray,
    temperature: float,
    rng: np.random.Generator,
    min_temperature: float = DEFAULT_MIN_TEMPERATURE,
) -> np.ndarray:
    """One action per row [n] (int64) drawn from softmax(Q / T); greedy below ``min_temperature``."""
    q = _as_q(q)
    if temperature < min_temperature and temperature >= 0.0:
        return np.argmax(q, axis=1).astype(np.int64)
    probs = boltzmann_probabilities(q, temperature, min_temperature)  # [n, A]
    cdf = np.cumsum(probs, axis=1)  # [n, A]
    u = rng.random(q.shape[0]) * cdf[:, -1]  # [n], scaled so rounding in the cdf cannot overshoot
    return np.minimum((cdf <= u[:, None]).sum(axis=1), q.shape[1] - 1).astype(np.int64)


def epsilon_greedy_action(q: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Greedy with probability 1 - epsilon, else a uniform random action (which may be the greedy one)."""
    q = _as_q(q)
    if not 0.0 <= epsilon <= 1.0:
        raise ConfigError(f"epsilon must lie in [0, 1], got {epsilon}")
    n, n_actions = q.shape
    explore = rng.random(n) < epsilon  # [n]
    random_actions = rng.integers(0, n_actions, size=n)  # [n]
    return np.where(explore, random_actions, np.argmax(q, axis=1)).astype(np.int64)


def linear_temperature(initial_temperature: float, episode: int, n_episodes: int) -> float:
    """Boltzmann temperature for ``episode`` (0-based) of a stage of ``n_episodes`` (thesis 6.1).

    Decays linearly from ``initial_temperature`` (T_B) at the first episode to exactly 0 at the
    last one (``episode == n_episodes - 1``), which is then played greedily.  A one-episode stage
    plays at T_B.  Episodes past the end stay at 0.
    """
    if int(n_episodes) < 1:
        raise ConfigError(f"n_episodes must be a positive integer, got {n_episodes}")
    if int(episode) < 0:
        raise ConfigError(f"episode is a 0-based index and must be >= 0, got {episode}")
    if not initial_temperature >= 0.0:
        raise ConfigError(f"initial temperature must be >= 0, got {initial_temperature}")
    if n_episodes == 1:
        return float(initial_temperature)
    fraction = min(int(episode) / (int(n_episodes) - 1), 1.0)
    return float(initial_temperature) * (1.0 - fraction)

"""The pieces of learning from an expert: n-step folding, shaping, labelled replay, the margin loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError, ContractError
from training.algorithm import DoubleDQN, DQNConfig
from training.imitation import ExpertConfig, linear_schedule, mix_actions
from training.nstep import NStepFolder
from training.replay import PrioritizedReplay
from training.shaping import ShapingConfig, shaping_terms

K, F = CONTRACT_V1.window_shape


def _obs(n: int, value: float) -> np.ndarray:
    return np.full((n, K, F), value, dtype=np.float32)


def test_n_step_returns_are_discounted_sums_and_termination_flushes_the_tail():
    folder = NStepFolder(3, 0.5)
    alive = np.array([True, False])  # robot 1 is dead: none of its rows are stored
    out = []
    for t, r in enumerate([1.0, 2.0, 4.0, 8.0]):
        out += folder.push(_obs(2, t), np.array([t, t]), np.array([r, r]), _obs(2, t + 1), alive, None, terminated=t == 3)
    # t=2 completes (s0: 1 + 0.5*2 + 0.25*4 = 3, s3); t=3 completes s1 (2 + 2 + 2 = 6) and, terminated,
    # flushes s2 (4 + 4 = 8) and s3 (8), none bootstrapped
    assert [f.reward.tolist() for f in out] == [[3.0], [6.0], [8.0], [8.0]]
    assert [float(f.obs[0, 0, 0]) for f in out] == [0.0, 1.0, 2.0, 3.0]
    assert [float(f.next_obs[0, 0, 0]) for f in out] == [3.0, 4.0, 4.0, 4.0]
    assert [bool(f.terminated[0]) for f in out] == [False, True, True, True]


def test_n_step_targets_bootstrap_with_gamma_to_the_n():
    algo = DoubleDQN(DQNConfig(gamma=0.9, n_step=3, batch_size=2), seed=0)
    next_obs = torch.zeros(2, K, F)
    z = algo.compute_targets(torch.tensor([1.0, 1.0]), next_obs, torch.tensor([False, True]))
    q_next = algo.target(next_obs)[0, algo.online(next_obs).argmax(dim=1)[0]]
    assert torch.allclose(z, torch.stack([1.0 + 0.9**3 * q_next, torch.tensor(1.0)]))
    with pytest.raises(ConfigError, match="n_step must be an integer >= 1"):
        DQNConfig(n_step=0)


def test_potential_shaping_rewards_the_change_of_the_robots_own_discrepancy():
    config = ShapingConfig(potential_scale=0.01, potential_clip=5.0)
    prev, now = np.array([900.0, 10.0, 0.0]), np.array([880.0, 10.0, 2000.0])
    f = shaping_terms(config, 0.9, prev, now, _obs(3, 0.5))
    np.testing.assert_allclose(f, [0.01 * (900 - 0.9 * 880), 0.01 * (10 - 9.0), -5.0])  # the last one clipped


def test_isolation_cost_charges_a_robot_that_heard_nobody():
    s = CONTRACT_V1.feature_slices()
    obs = np.zeros((2, K, F), dtype=np.float32)
    for j in (1, 2):  # both neighbour blocks absent for robot 0 (distance 1, bearing 0, readings 0)
        obs[:, -1, s[f"neighbour{j}_distance"].start] = CONTRACT_V1.absent_neighbour_distance
    obs[1, -1, s["neighbour1_distance"].start] = 0.2  # robot 1 hears a neighbour 0.4 m away
    f = shaping_terms(ShapingConfig(isolation_cost=0.5), 0.9, np.zeros(2), np.zeros(2), obs)
    assert f.tolist() == [-0.5, 0.0]


def test_labelled_replay_keeps_the_experts_actions_through_a_checkpoint():
    replay = PrioritizedReplay(8, (K, F), seed=0, labelled=True)
    replay.add_batch(_obs(3, 0), np.array([0, 1, 2]), np.zeros(3), _obs(3, 1), np.zeros(3, bool), expert_action=np.array([4, -1, 2]))
    replay.add_batch(_obs(1, 0), np.array([3]), np.zeros(1), _obs(1, 1), np.zeros(1, bool))  # no label: -1
    again = PrioritizedReplay(8, (K, F), seed=1, labelled=True)
    again.load_state_dict(replay.state_dict())
    batch = again.sample(16, 1.0)
    labels = dict(zip(batch.action.tolist(), batch.expert_action.tolist()))
    assert labels == {0: 4, 1: -1, 2: 2, 3: -1}
    plain = PrioritizedReplay(8, (K, F), seed=0)
    plain.add_batch(_obs(1, 0), np.array([0]), np.zeros(1), _obs(1, 1), np.zeros(1, bool))
    assert plain.sample(2, 1.0).expert_action is None and "expert_action" not in plain.state_dict()
    with pytest.raises(ContractError, match="keeps no labels"):
        plain.add_batch(_obs(1, 0), np.array([0]), np.zeros(1), _obs(1, 1), np.zeros(1, bool), expert_action=np.array([1]))
    with pytest.raises(ConfigError, match="keeps no expert labels"):
        again.load_state_dict(PrioritizedReplay(8, (K, F), seed=0).state_dict())


class _Batch:
    def __init__(self, obs, action, expert_action):
        b = obs.shape[0]
        self.obs, self.next_obs, self.action = obs, obs, action
        self.reward, self.terminated = np.zeros(b, np.float32), np.ones(b, bool)
        self.weights, self.expert_action = np.ones(b, np.float32), expert_action


def test_margin_loss_makes_the_experts_action_the_greedy_one():
    rng = np.random.default_rng(0)
    obs = rng.random((64, K, F)).astype(np.float32)
    experts = (obs[:, -1, 0] > 0.5).astype(np.int64) * 3  # a rule of the window: action 0 or 3
    algo = DoubleDQN(DQNConfig(optimizer="adam", learning_rate=3e-3, batch_size=64), seed=0)
    for _ in range(150):
        stats = algo.update(_Batch(obs, rng.integers(0, 5, 64), experts), margin_weight=1.0, margin_m=0.8)
    assert stats["expert_agreement"] > 0.95 and stats["margin_loss"] < 0.2
    q = algo.q_values(obs)
    assert np.mean(q.argmax(axis=1) == experts) > 0.95
    # rows without a label (-1) add nothing: a batch of only those has no margin loss
    none = algo.update(_Batch(obs, rng.integers(0, 5, 64), np.full(64, -1)), margin_weight=1.0)
    assert none["margin_loss"] == 0.0


def test_dagger_mix_is_annealed_and_draws_once_per_robot():
    config = ExpertConfig(dagger_episodes=5, mix_start=1.0, mix_end=0.0)
    assert [config.mix(k) for k in range(5)] == [1.0, 0.75, 0.5, 0.25, 0.0]
    assert linear_schedule(0.3, 0.9, 0, 1) == 0.3
    rng = np.random.default_rng(0)
    expert, student = np.full(1000, 1), np.full(1000, 2)
    assert (mix_actions(expert, student, 1.0, rng) == 1).all()
    assert (mix_actions(expert, student, 0.0, rng) == 2).all()
    assert 0.2 < np.mean(mix_actions(expert, student, 0.3, rng) == 1) < 0.4
    with pytest.raises(ConfigError, match="mix_end must be in"):
        ExpertConfig(mix_end=1.5)


def test_scrambling_replaces_the_previous_action_of_the_chosen_rows_only():
    from training.imitation import scramble_previous_action

    prev = CONTRACT_V1.feature_slices()["previous_action"]
    obs = np.zeros((400, K, F), dtype=np.float32)
    obs[:, :, prev.start] = 1.0  # every row: previous action 0 (stop) in every step
    obs[:, :, 0] = 0.25  # other features
    out = scramble_previous_action(obs, 0.5, np.random.default_rng(0), prev)
    assert obs[:, :, prev.start].min() == 1.0  # the input is not changed
    np.testing.assert_array_equal(out[:, :, :prev.start], obs[:, :, :prev.start])
    assert np.all(out[:, :, prev].sum(axis=2) == 1.0)  # still one-hot
    changed = np.any(out != obs, axis=(1, 2))
    assert 0.3 < changed.mean() < 0.5  # half the rows drawn, 4 in 5 of those land on another action
    assert np.all(out[changed][:, :1, prev] == out[changed][:, 1:, prev])  # the same action in every step


def test_potential_gamma_one_is_the_plain_change_of_the_discrepancy():
    config = ShapingConfig(potential_scale=0.01, potential_gamma=1.0)
    f = shaping_terms(config, 0.9, np.array([500.0, 500.0]), np.array([500.0, 480.0]), _obs(2, 0.5))
    np.testing.assert_allclose(f, [0.0, 0.2])  # standing still earns nothing; closing 20 earns 0.2
    with pytest.raises(ConfigError, match="potential_gamma must be in"):
        ShapingConfig(potential_gamma=1.5)

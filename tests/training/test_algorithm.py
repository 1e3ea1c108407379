"""Behaviour of the Double-DQN learner."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from torch import nn

from runtime.errors import ConfigError, ContractError, UnknownNameError
from training.algorithm import DoubleDQN, DQNConfig
from training.exploration import linear_temperature
from training.modules import QNetworkConfig
from training.replay import Batch, PrioritizedReplay, linear_beta

K, F, A = 4, 33, 5


class LastStepLinear(nn.Module):
    """Q = W x_last + b: a network whose Q-values a test can set by hand."""

    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(F, A)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self.linear(window[:, -1, :])


def make_batch(obs, action, reward, next_obs, terminated, weights=None) -> Batch:
    n = len(action)
    return Batch(
        indices=np.arange(n),
        obs=np.asarray(obs, dtype=np.float32),
        action=np.asarray(action, dtype=np.int64),
        reward=np.asarray(reward, dtype=np.float32),
        next_obs=np.asarray(next_obs, dtype=np.float32),
        terminated=np.asarray(terminated, dtype=bool),
        weights=np.ones(n, dtype=np.float32) if weights is None else np.asarray(weights, dtype=np.float32),
    )


def random_batch(rng: np.random.Generator, n: int = 32) -> Batch:
    return make_batch(
        rng.normal(size=(n, K, F)),
        rng.integers(0, A, n),
        rng.normal(size=n),
        rng.normal(size=(n, K, F)),
        rng.random(n) < 0.3,
        rng.random(n),
    )


def test_double_dqn_target_uses_online_argmax_target_value_and_stops_at_termination() -> None:
    learner = DoubleDQN(DQNConfig(gamma=0.9, optimizer="sgd", learning_rate=0.1), network=LastStepLinear())
    with torch.no_grad():
        # online: Q(s, .) = first five features of the newest step
        learner.online.linear.weight.zero_()
        learner.online.linear.weight[:, :5] = torch.eye(5)
        learner.online.linear.bias.zero_()
        # target: Q_hat(s, .) = features 5..9 of the newest step
        learner.target.linear.weight.zero_()
        learner.target.linear.weight[:, 5:10] = torch.eye(5)
        learner.target.linear.bias.zero_()

    next_obs = np.zeros((3, K, F))
    next_obs[:, -1, :5] = [0, 1, 0, 0, 0]  # online argmax: action 1
    next_obs[:, -1, 5:10] = [3.0, 0.5, 7.0, 0.0, 0.0]  # target: 0.5 for action 1, max 7 for action 2
    obs = np.zeros((3, K, F))
    obs[:, -1, :5] = [[0.2, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.4, 0.0, 0.0], [0.0, 0.0, 0.0, -1.0, 0.0]]
    batch = make_batch(obs, [0, 2, 3], [1.0, -2.0, 0.5], next_obs, [False, True, False], [1.0, 0.5, 0.25])

    z = learner.compute_targets(torch.tensor(batch.reward), torch.tensor(batch.next_obs), torch.tensor(batch.terminated))
    expected_z = np.array([1.0 + 0.9 * 0.5, -2.0, 0.5 + 0.9 * 0.5])  # not 1 + 0.9 * 7 (max of target)
    np.testing.assert_allclose(z.numpy(), expected_z, rtol=1e-6)

    stats = learner.update(batch)
    q_before = np.array([0.2, 0.4, -1.0])  # Q(s_j, a_j) before the step
    np.testing.assert_allclose(stats["td_errors"], expected_z - q_before, rtol=1e-6)
    expected_loss = np.mean(np.array([1.0, 0.5, 0.25]) * (expected_z - q_before) ** 2)  # eq. 5.25
    assert stats["loss"] == pytest.approx(expected_loss, rel=1e-6)
    assert stats["learner_steps"] == 1 and not stats["target_copied"]


def test_truncated_transitions_still_bootstrap() -> None:
    learner = DoubleDQN(DQNConfig(gamma=0.9), seed=0)
    rng = np.random.default_rng(0)
    next_obs = torch.tensor(rng.normal(size=(4, K, F)), dtype=torch.float32)
    reward = torch.zeros(4)
    z_open = learner.compute_targets(reward, next_obs, torch.zeros(4, dtype=torch.bool))
    z_done = learner.compute_targets(reward, next_obs, torch.ones(4, dtype=torch.bool))
    with torch.no_grad():
        best = learner.online(next_obs).argmax(1, keepdim=True)
        expected = 0.9 * learner.target(next_obs).gather(1, best).squeeze(1)
    torch.testing.assert_close(z_open, expected)
    torch.testing.assert_close(z_done, torch.zeros(4))


def test_target_is_copied_exactly_every_c_learner_steps() -> None:
    config = DQNConfig(target_copy_steps=3, optimizer="adam", learning_rate=1e-2)
    learner = DoubleDQN(config, seed=1)
    rng = np.random.default_rng(1)

    def same(a: nn.Module, b: nn.Module) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))

    assert same(learner.online, learner.target)
    copies = []
    for step in range(1, 10):
        stats = learner.update(random_batch(rng))
        copies.append(stats["target_copied"])
        assert same(learner.online, learner.target) == (step % 3 == 0)
    assert copies == [False, False, True] * 3
    assert learner.learner_steps == 9


def test_target_stays_at_the_last_copy_between_copies() -> None:
    learner = DoubleDQN(DQNConfig(target_copy_steps=20, optimizer="adam", learning_rate=1e-2), seed=2)
    rng = np.random.default_rng(2)
    initial = {k: v.clone() for k, v in learner.target.state_dict().items()}
    for _ in range(19):
        learner.update(random_batch(rng))
    for k, v in learner.target.state_dict().items():
        assert torch.equal(v, initial[k])
    assert all(not p.requires_grad for p in learner.target.parameters())


def test_learning_rate_scales_the_sgd_step_and_can_change_per_stage() -> None:
    rng = np.random.default_rng(3)
    batch = random_batch(rng)
    deltas = []
    for lr in (1e-3, 2e-3):
        learner = DoubleDQN(DQNConfig(optimizer="sgd", learning_rate=0.5), seed=3)
        learner.set_learning_rate(lr)
        before = [p.detach().clone() for p in learner.online.parameters()]
        learner.update(batch)
        deltas.append(torch.cat([(p.detach() - b).flatten() for p, b in zip(learner.online.parameters(), before)]))
        assert learner.optimizer.param_groups[0]["lr"] == lr
    torch.testing.assert_close(deltas[1], 2 * deltas[0], rtol=1e-3, atol=5e-7)  # float32 subtraction
    assert deltas[0].abs().max() > 1e-5
    with pytest.raises(ConfigError):
        DoubleDQN(DQNConfig(), seed=0).set_learning_rate(0.0)


def test_gradient_clipping_bounds_the_step_and_reports_the_raw_norm() -> None:
    batch = random_batch(np.random.default_rng(4))
    learner = DoubleDQN(DQNConfig(optimizer="sgd", learning_rate=1.0, grad_clip_norm=1e-3), seed=4)
    before = [p.detach().clone() for p in learner.online.parameters()]
    stats = learner.update(batch)
    step = torch.cat([(p.detach() - b).flatten() for p, b in zip(learner.online.parameters(), before)])
    assert stats["grad_norm"] > 1e-3
    assert step.norm().item() == pytest.approx(1e-3, rel=1e-3)


def test_zero_importance_weights_leave_the_network_unchanged() -> None:
    batch = random_batch(np.random.default_rng(5))
    batch = make_batch(batch.obs, batch.action, batch.reward, batch.next_obs, batch.terminated, np.zeros(32))
    learner = DoubleDQN(DQNConfig(optimizer="sgd", learning_rate=1.0), seed=5)
    before = [p.detach().clone() for p in learner.online.parameters()]
    stats = learner.update(batch)
    assert stats["loss"] == 0.0 and np.any(stats["td_errors"] != 0)
    assert all(torch.equal(p, b) for p, b in zip(learner.online.parameters(), before))


def test_next_stage_starts_from_previous_target_in_both_networks() -> None:
    rng = np.random.default_rng(6)
    previous = DoubleDQN(DQNConfig(optimizer="adam", learning_rate=1e-2, target_copy_steps=5), seed=6)
    for _ in range(7):  # online has moved on since the copy at step 5
        previous.update(random_batch(rng))
    target_state = previous.target.state_dict()

    stage = DoubleDQN(DQNConfig(optimizer="adam", learning_rate=5e-3), seed=7)
    stage.load_target_into_both(target_state)
    for net in (stage.online, stage.target):
        for k, v in net.state_dict().items():
            assert torch.equal(v, target_state[k])
    assert not torch.equal(stage.online.head[0].weight, previous.online.head[0].weight)
    assert stage.optimizer.state_dict()["state"] == {}  # fresh optimiser for the new stage
    assert stage.steps_since_copy == 0


def test_checkpoint_round_trip_resumes_identically() -> None:
    rng = np.random.default_rng(8)
    config = DQNConfig(optimizer="adam", learning_rate=3e-3, target_copy_steps=4)
    learner = DoubleDQN(config, seed=8)
    for _ in range(6):
        learner.update(random_batch(rng))
    buffer = io.BytesIO()
    torch.save(learner.state_dict(), buffer)
    buffer.seek(0)
    resumed = DoubleDQN(config, seed=99)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert resumed.learner_steps == 6 and resumed.steps_since_copy == 2

    for _ in range(3):  # steps 7, 8 (copy), 9: Adam moments and the copy phase must both match
        batch = random_batch(rng)
        a, b = learner.update(batch), resumed.update(batch)
        np.testing.assert_array_equal(a["td_errors"], b["td_errors"])
        assert a["target_copied"] == b["target_copied"]
    for x, y in zip(learner.target.state_dict().values(), resumed.target.state_dict().values()):
        assert torch.equal(x, y)


def test_act_uses_the_online_network() -> None:
    learner = DoubleDQN(DQNConfig(), network=LastStepLinear())
    with torch.no_grad():
        learner.online.linear.weight.zero_()
        learner.online.linear.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 5.0, 0.0]))
        learner.target.linear.bias.copy_(torch.tensor([9.0, 0.0, 0.0, 0.0, 0.0]))
    windows = np.zeros((6, K, F), dtype=np.float32)
    actions = learner.act(windows, temperature=0.0, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(actions, 3)
    assert actions.dtype == np.int64


def test_config_refuses_unknown_optimizer_and_bad_values() -> None:
    with pytest.raises(UnknownNameError, match="sgd, adam"):
        DQNConfig(optimizer="rmsprop")
    with pytest.raises(ConfigError, match="gamma"):
        DQNConfig(gamma=1.5)
    with pytest.raises(ConfigError, match="valid"):
        DQNConfig.from_mapping({"gama": 0.9})
    config = DQNConfig.from_mapping({"learning_rate": 5e-4, "network": {"lstm_units": 16}})
    assert config.network.lstm_units == 16 and config.learning_rate == 5e-4
    assert isinstance(DoubleDQN(config).optimizer, torch.optim.SGD)
    with pytest.raises(ContractError, match="history_k"):
        DoubleDQN(DQNConfig(), seed=0).act(np.zeros((4, 33)), 1.0, np.random.default_rng(0))


# ---- end to end: a memory task only a recurrent reading of the window can solve -----------------


def cue_windows(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Windows whose only informative value is feature 0 of the OLDEST step (+1 or -1)."""
    cue = rng.choice(np.array([-1.0, 1.0]), size=n)
    windows = rng.normal(scale=0.5, size=(n, K, F)).astype(np.float32)
    windows[:, :, 0] = 0.0
    windows[:, 0, 0] = cue
    return windows, cue


def test_double_dqn_with_prioritized_replay_learns_a_memory_task() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    learner = DoubleDQN(
        DQNConfig(optimizer="adam", learning_rate=1e-2, batch_size=64, network=QNetworkConfig()),
        seed=0,
    )
    replay = PrioritizedReplay(4000, alpha=0.9, xi=1e-3, rng=rng)
    n_iterations, agents = 120, 32  # about 1 s on one CPU core
    for it in range(n_iterations):
        windows, cue = cue_windows(rng, agents)
        actions = learner.act(windows, linear_temperature(1.0, it, n_iterations), rng)
        correct = np.where(cue > 0, 1, 2)  # forward for +1, backward for -1
        reward = (actions == correct).astype(np.float32)
        replay.add_batch(windows, actions, reward, np.zeros_like(windows), np.ones(agents, dtype=bool))
        batch = replay.sample(learner.config.batch_size, beta=linear_beta(it / n_iterations))
        stats = learner.update(batch)
        replay.update_priorities(batch.indices, stats["td_errors"])

    windows, cue = cue_windows(np.random.default_rng(123), 2000)
    greedy = learner.act(windows, 0.0, rng)
    accuracy = np.mean(greedy == np.where(cue > 0, 1, 2))
    assert accuracy >= 0.95, f"greedy accuracy {accuracy:.3f}"


def test_step_per_action_takes_one_sgd_step_per_action_on_its_own_sub_batch_mean() -> None:
    """The thesis' code's learner step: sub-batches by action, each its own SGD step on its mean loss."""
    lr = 0.1
    learner = DoubleDQN(DQNConfig(gamma=0.9, optimizer="sgd", learning_rate=lr, step_per_action=True),
                        network=LastStepLinear())
    with torch.no_grad():
        learner.online.linear.weight.zero_()
        learner.online.linear.bias.zero_()
        learner.target.linear.weight.zero_()
        learner.target.linear.bias.zero_()
    obs = np.zeros((4, K, F))  # every input zero: Q = bias, and only the biases get a gradient
    # actions 0, 0, 3, 3 and one action-1 row: three sub-batches; rewards = the targets (Q_hat = 0)
    batch = make_batch(obs[[0, 1, 2, 3, 0]], [0, 0, 3, 3, 1], [2.0, 4.0, -1.0, -3.0, 5.0], obs[[0, 1, 2, 3, 0]],
                       [False] * 5, [1.0, 0.5, 1.0, 1.0, 1.0])
    stats = learner.update(batch)
    # each action's bias: b <- b + lr * mean_j 2 w_j (z_j - b) over its own rows only (a full-batch
    # mean would divide by 5 rows instead and move each bias 2.5x / 5x less)
    expected = np.zeros(A)
    expected[0] = lr * np.mean([2 * 1.0 * 2.0, 2 * 0.5 * 4.0])
    expected[3] = lr * np.mean([2 * -1.0, 2 * -3.0])
    expected[1] = lr * 2 * 5.0
    np.testing.assert_allclose(learner.online.linear.bias.detach().numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(stats["td_errors"], [2.0, 4.0, -1.0, -3.0, 5.0], rtol=1e-6)  # before any sub-step
    assert stats["learner_steps"] == 1  # one learner step (C counts these), however many sub-steps


def test_step_per_action_off_is_one_full_batch_step() -> None:
    rng = np.random.default_rng(7)
    batch = random_batch(rng)
    a = DoubleDQN(DQNConfig(optimizer="sgd", learning_rate=0.05), seed=11)
    b = DoubleDQN(DQNConfig(optimizer="sgd", learning_rate=0.05, step_per_action=True), seed=11)
    a.update(batch)
    b.update(batch)
    differs = any(not torch.equal(p, q) for p, q in zip(a.online.parameters(), b.online.parameters()))
    assert differs  # the two learner steps are different updates

"""The batched environment and its PettingZoo adapter."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action, build_step_features, readings_from_distances
from runtime.errors import ConfigError, UnknownNameError
from sim_bridge.world.env import EnvConfig, SwarmEnv
from sim_bridge.world.faults import FaultProfile
from sim_bridge.world.rewards import RewardConfig, thesis_reward

SL = CONTRACT_V1.feature_slices()


def _rollout(env: SwarmEnv, seed: int, steps: int, action_seed: int = 1):
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    traj = [info["poses"]]
    observations = [obs]
    for _ in range(steps):
        obs, terminated, truncated, info = env.step(rng.integers(0, 5, env.n_robots))
        traj.append(info["poses"])
        observations.append(obs)
        if terminated or truncated:
            break
    return np.array(traj), np.array(observations)


def test_reset_returns_batched_windows():
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=5)) as env:
        obs, info = env.reset(seed=0)
        assert obs.shape == (5, 4, 33) and obs.dtype == np.float32
        # padded start: all four blocks equal, previous action "stop"
        assert np.all(obs[:, 0] == obs[:, 3])
        assert np.all(obs[:, -1, SL["previous_action"]] == [1, 0, 0, 0, 0])
        assert info["discrepancy"].shape == (5,)
        assert info["total_discrepancy"] == pytest.approx(info["discrepancy"].sum())


def test_same_seed_gives_identical_trajectories_and_observations():
    config = EnvConfig(task="chain", n_robots=5, max_steps=40, end_on_collision=False, faults="harsh")
    with SwarmEnv(config) as env:
        t1, o1 = _rollout(env, seed=7, steps=40)
        t2, o2 = _rollout(env, seed=7, steps=40)
        t3, _ = _rollout(env, seed=8, steps=40)
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(o1, o2)
    assert t1.shape != t3.shape or not np.array_equal(t1, t3)


def test_window_blocks_come_from_consecutive_ticks_with_previous_actions():
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=4, max_steps=10, end_on_collision=False)) as env:
        env.reset(seed=3)
        actions = [np.full(4, a) for a in (Action.FORWARD, Action.ROTATE_CCW, Action.BACKWARD)]
        for a in actions:
            obs, *_ = env.step(a)
        prev = obs[:, :, SL["previous_action"]].argmax(axis=2)
        # oldest first: the block of tick t carries the action taken at t-1
        np.testing.assert_array_equal(prev[0], [Action.STOP, Action.FORWARD, Action.ROTATE_CCW, Action.BACKWARD])


def test_observation_is_the_contract_function_of_firmware_data():
    """The env builds features only through the contract (no second code path)."""
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=3)) as env:
        obs, info = env.reset(seed=11)
        poses = info["poses"]
        readings = readings_from_distances(env.twin.ray_distances())
        n = 3
        nb_pose = np.broadcast_to(poses, (n, n, 3))
        nb_read = np.broadcast_to(readings, (n, n, 8))
        ages = np.where(np.eye(n, dtype=bool), np.nan, 0.0)
        expected = build_step_features(readings, poses, nb_pose, nb_read, ages, np.zeros(n, dtype=int))
        np.testing.assert_array_equal(obs[:, -1], expected)


def test_step_limit_truncates_and_reports_the_reason():
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=3, max_steps=3, end_on_collision=False)) as env:
        env.reset(seed=0)
        for _ in range(2):
            _, terminated, truncated, info = env.step(np.zeros(3, dtype=int))
            assert not terminated and not truncated and info["end_reason"] is None
        _, terminated, truncated, info = env.step(np.zeros(3, dtype=int))
        assert truncated and not terminated and info["end_reason"] == "step_limit"
        with pytest.raises(ConfigError, match="reset"):
            env.step(np.zeros(3, dtype=int))


def test_collision_terminates_when_configured():
    with SwarmEnv(EnvConfig(task="aggregation", n_robots=2, max_steps=200)) as env:
        env.reset(seed=0)
        # face the two robots at each other and drive forward until they touch
        env.twin.set_poses(np.array([[0.0, 0.0, 0.0], [0.09, 0.0, np.pi]]))
        for _ in range(50):
            _, terminated, truncated, info = env.step(np.full(2, Action.FORWARD))
            if terminated:
                break
        assert terminated and info["end_reason"] == "collision"
        assert info["collided"].all()


def test_completed_and_diverged_end_reasons():
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=2, end_on_collision=False)) as env:
        env.reset(seed=0)
        env.twin.set_poses(np.array([[0.0, 0.0, 0.0], [0.35, 0.0, 0.0]]))
        _, terminated, _, info = env.step(np.zeros(2, dtype=int))
        assert terminated and info["end_reason"] == "completed"
        env.reset(seed=0)
        env.twin.set_poses(np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]))  # 3000 (4.65)^2 >> 150 n
        _, terminated, _, info = env.step(np.zeros(2, dtype=int))
        assert terminated and info["end_reason"] == "diverged"


def test_a_failed_robot_stops_moving_and_stops_talking():
    profile = FaultProfile(name="kill", robot_failure_prob=1.0, robot_failure_tick_range=(2, 2))
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=3, faults=profile, end_on_collision=False)) as env:
        env.reset(seed=5)
        dead = env.faults.episode.failed_robot
        for _ in range(2):
            env.step(np.full(3, Action.ROTATE_CCW))
        before = env.twin.poses[dead].copy()
        obs, _, _, info = env.step(np.full(3, Action.FORWARD))
        np.testing.assert_array_equal(env.twin.poses[dead], before)
        assert not info["alive"][dead] and info["moved"][dead] == False  # noqa: E712
        # the dead robot stops talking: the others keep its last state (sent at tick 1, before it
        # failed at tick 2) while the contract calls it fresh, then it is absent.  Ages are
        # k * tau_s, and 3 * 0.2 = 0.6000000000000001 > 0.6 s: a state 3 ticks old is stale.
        others = [i for i in range(3) if i != dead]
        assert np.all(obs[others, -1, SL["neighbour2_distance"]] != CONTRACT_V1.absent_neighbour_distance)  # age 0.4 s
        obs, _, _, _ = env.step(np.full(3, Action.STOP))
        assert np.all(obs[others, -1, SL["neighbour2_distance"]] == CONTRACT_V1.absent_neighbour_distance)  # stale


def test_a_lost_message_leaves_the_last_state_in_use_until_it_is_stale():
    # every message lost from tick 1 on: tick 0's states stay in use while fresh (ages 0.2 and
    # 0.4 s; 3 ticks = 0.6000000000000001 s is past the 0.6 s limit), then vanish
    profile = FaultProfile(name="mute-later", message_loss_prob=0.0)
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=4, faults=profile, end_on_collision=False)) as env:
        obs, _ = env.reset(seed=1)
        first = obs[:, -1, SL["neighbour1_distance"]].copy()
        assert np.all(first != CONTRACT_V1.absent_neighbour_distance)
        env.faults.profile = FaultProfile(name="mute", message_loss_prob=1.0)
        present = []
        for _ in range(4):
            obs, _, _, _ = env.step(np.zeros(4, dtype=int))
            present.append(bool(np.all(obs[:, -1, SL["neighbour1_distance"]] != CONTRACT_V1.absent_neighbour_distance)))
        assert present == [True, True, False, False]


def test_message_loss_makes_neighbours_absent():
    profile = FaultProfile(name="mute", message_loss_prob=1.0)
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=4, faults=profile)) as env:
        obs, _ = env.reset(seed=1)
    assert np.all(obs[:, :, SL["neighbour1_distance"]] == CONTRACT_V1.absent_neighbour_distance)


def test_latency_serves_older_broadcasts_with_their_age():
    profile = FaultProfile(name="slow", message_latency_ticks=1)
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=2, faults=profile, end_on_collision=False)) as env:
        obs, _ = env.reset(seed=2)
        # at tick 0 there is no tick -1 broadcast yet: neighbour absent
        assert obs[0, -1, SL["neighbour1_distance"]][0] == CONTRACT_V1.absent_neighbour_distance
        start = env.twin.poses
        obs, *_ = env.step(np.array([Action.STOP, Action.FORWARD]))
        # robot 0 sees robot 1 where it was one tick ago
        d_then = np.hypot(*(start[1, :2] - start[0, :2]))
        assert obs[0, -1, SL["neighbour1_distance"]][0] == pytest.approx(min(d_then, 2.0) / 2.0, abs=1e-6)


def test_bad_configuration_is_refused_clearly():
    with pytest.raises(UnknownNameError, match="dispersion"):
        SwarmEnv(EnvConfig(task="flocking", n_robots=4))
    with pytest.raises(ConfigError, match=">= 2"):
        EnvConfig(task="dispersion", n_robots=1)
    with pytest.raises(ConfigError):
        SwarmEnv(EnvConfig(task="square_lattice", n_robots=7))
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=3)) as env:
        with pytest.raises(ConfigError, match="reset"):
            env.step(np.zeros(3, dtype=int))
        env.reset(seed=0)
        with pytest.raises(ConfigError, match="shape"):
            env.step(np.zeros(4, dtype=int))
        with pytest.raises(ConfigError, match="0..4"):
            env.step(np.full(3, 9))


def test_thesis_reward_signs_and_penalties():
    cfg = RewardConfig()
    r = thesis_reward(
        discrepancy_now=np.array([0.0, 200.0, 10.0, 10.0]),
        discrepancy_prev=np.array([5.0, 5.0, 10.0, 10.0]),
        discrepancy_only_moved=np.array([1.0, 9.0, 10.0, 10.0]),
        moved=np.array([True, True, False, True]),
        collided=np.array([False, False, False, True]),
        config=cfg,
    )
    sigma = lambda x: max(0.5, -0.03 * x + 5)  # noqa: E731
    np.testing.assert_allclose(r, [sigma(0) * 0.9, sigma(200) * -1.1, 0.0, sigma(10) * -0.1 - 5.0])


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from sim_bridge.world.pettingzoo_env import parallel_env

    env = parallel_env("dispersion", n_robots=4, max_steps=30, end_on_collision=False)
    parallel_api_test(env, num_cycles=40)
    env.close()


def test_pettingzoo_seeded_reset_is_deterministic():
    from sim_bridge.world.pettingzoo_env import parallel_env

    env = parallel_env("aggregation", n_robots=3, max_steps=20)
    a, _ = env.reset(seed=4)
    b, _ = env.reset(seed=4)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    env.close()

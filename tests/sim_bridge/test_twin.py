"""Behaviour of the PyBullet twin (sim_bridge.world.twin): sensing, kinematics, collisions, starts."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action, readings_from_distances
from runtime.errors import ConfigError, SimulationError
from sim_bridge.world.twin import StepResult, Twin, TwinConfig, TwinInputError

D = CONTRACT_V1.body_diameter_m
R = D / 2.0
ANGLES = CONTRACT_V1.sensor_angles_rad
PS0, PS7 = 0, 7
FAR = 50.0  # metres: a robot parked here is out of every other robot's range


@pytest.fixture
def pair() -> Iterator[Twin]:
    with Twin(TwinConfig(n_robots=2)) as twin:
        yield twin


@pytest.fixture
def trio() -> Iterator[Twin]:
    with Twin(TwinConfig(n_robots=3)) as twin:
        yield twin


def _surface_distance(centre_distance_m: float, ray_angle_rad: float) -> float:
    """Hand geometry: a ray leaving A's centre at ``ray_angle_rad`` to the line of
    centres, against a circle of radius R whose centre is ``centre_distance_m``
    away; distance from A's surface to the first crossing, inf if it misses."""
    offset = centre_distance_m * math.sin(ray_angle_rad)  # miss distance of the line
    if abs(offset) > R or math.cos(ray_angle_rad) <= 0:
        return math.inf
    along = centre_distance_m * math.cos(ray_angle_rad) - math.sqrt(R * R - offset * offset)
    return along - R


def _pairwise(poses: np.ndarray) -> np.ndarray:
    diff = poses[:, None, :2] - poses[None, :, :2]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, np.inf)
    return dist


# ---- sensors ------------------------------------------------------------------------------------
def test_front_sensors_see_robot_ahead_at_hand_computed_distance(pair: Twin) -> None:
    centre = 0.10  # close enough that the +-17 deg rays still cross B's body
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [centre, 0.0, 1.234]]))
    dist = pair.ray_distances()
    expected = _surface_distance(centre, ANGLES[PS0])
    assert math.isfinite(expected)  # the geometry really is a hit
    assert dist[0, PS0] == pytest.approx(expected, abs=2e-4)
    assert dist[0, PS7] == pytest.approx(expected, abs=2e-4)
    # every other sensor of A points away from B or misses it
    for k in range(1, 7):
        assert math.isinf(_surface_distance(centre, ANGLES[k]))
        assert math.isinf(dist[0, k]), f"sensor ps{k} should see nothing"


def test_front_sensors_miss_robot_straight_ahead_at_twenty_centimetres(pair: Twin) -> None:
    # at 0.20 m a 70 mm body subtends +-10 deg: the +-17 deg front rays pass beside it
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [0.20, 0.0, 0.0]]))
    assert math.isinf(_surface_distance(0.20, ANGLES[PS0]))
    assert np.all(np.isinf(pair.ray_distances()[0]))


def test_sensor_aimed_at_centre_sees_gap_between_surfaces(pair: Twin) -> None:
    # turn A so ps0 points straight at B: the reading is the surface gap
    pair.set_poses(np.array([[0.0, 0.0, -ANGLES[PS0]], [0.20, 0.0, 0.0]]))
    assert pair.ray_distances()[0, PS0] == pytest.approx(0.20 - D, abs=1e-4)


def test_sensor_directions_turn_with_the_robot(pair: Twin) -> None:
    yaw = 2.0
    centre = 0.10
    pair.set_poses(np.array([[0.3, -0.2, yaw], [0.3 + centre * math.cos(yaw), -0.2 + centre * math.sin(yaw), 0.0]]))
    dist = pair.ray_distances()
    expected = _surface_distance(centre, ANGLES[PS0])
    assert dist[0, PS0] == pytest.approx(expected, abs=2e-4)
    assert dist[0, PS7] == pytest.approx(expected, abs=2e-4)
    assert np.all(np.isinf(dist[0, 1:7]))


def test_robot_beyond_range_is_not_seen_and_just_inside_is(pair: Twin) -> None:
    aim = -ANGLES[PS0]
    reach = CONTRACT_V1.range_max_m
    pair.set_poses(np.array([[0.0, 0.0, aim], [D + reach + 0.005, 0.0, 0.0]]))
    assert math.isinf(pair.ray_distances()[0, PS0])
    pair.set_poses(np.array([[0.0, 0.0, aim], [D + reach - 0.005, 0.0, 0.0]]))
    assert pair.ray_distances()[0, PS0] == pytest.approx(reach - 0.005, abs=1e-4)


def test_lone_robot_never_sees_itself(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, 0.7], [FAR, FAR, 0.0]]))
    assert np.all(np.isinf(pair.ray_distances()))


def test_touching_robot_reads_zero_distance_and_full_reading(pair: Twin) -> None:
    # B's surface is 50 micrometres from A's, inside the ray start offset
    pair.set_poses(np.array([[0.0, 0.0, -ANGLES[PS0]], [D + 5e-5, 0.0, 0.0]]))
    dist = pair.ray_distances()
    assert dist[0, PS0] == 0.0
    assert readings_from_distances(dist)[0, PS0] == pytest.approx(1.0)


def test_ray_distances_follow_moves(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, -ANGLES[PS0]], [0.30, 0.0, 0.0]]))
    before = pair.ray_distances()[0, PS0]
    pair.step_actions(np.array([Action.STOP, Action.BACKWARD]))  # B faces +x: backing up nears A
    after = pair.ray_distances()[0, PS0]
    assert after == pytest.approx(before - 0.008, abs=1e-4)


# ---- kinematics ---------------------------------------------------------------------------------
def test_forward_tick_moves_eight_millimetres_along_heading(pair: Twin) -> None:
    pair.set_poses(np.array([[0.1, 0.2, 0.5], [FAR, FAR, 0.0]]))
    result = pair.step_actions(np.array([Action.FORWARD, Action.STOP]))
    x, y, yaw = pair.poses[0]
    assert x == pytest.approx(0.1 + 0.008 * math.cos(0.5), abs=1e-12)
    assert y == pytest.approx(0.2 + 0.008 * math.sin(0.5), abs=1e-12)
    assert yaw == pytest.approx(0.5, abs=1e-12)
    assert result.moved.tolist() == [True, False]
    assert not result.collided.any()


def test_backward_tick_moves_eight_millimetres_against_heading(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, math.pi / 2], [FAR, FAR, 0.0]]))
    pair.step_actions(np.array([Action.BACKWARD, Action.STOP]))
    assert pair.positions[0] == pytest.approx([0.0, -0.008], abs=1e-12)


def test_rotate_ticks_turn_by_point_two_radians_in_place(pair: Twin) -> None:
    pair.set_poses(np.array([[0.1, 0.2, 0.5], [FAR, FAR, 0.0]]))
    pair.step_actions(np.array([Action.ROTATE_CCW, Action.STOP]))
    assert pair.poses[0] == pytest.approx([0.1, 0.2, 0.7], abs=1e-12)
    pair.step_actions(np.array([Action.ROTATE_CW, Action.STOP]))
    pair.step_actions(np.array([Action.ROTATE_CW, Action.STOP]))
    assert pair.poses[0] == pytest.approx([0.1, 0.2, 0.3], abs=1e-12)


def test_step_actions_uses_contract_action_table(pair: Twin, trio: Twin) -> None:
    start = np.array([[0.0, 0.0, 0.3], [1.0, 0.0, -2.0]])
    pair.set_poses(start)
    pair.step_actions(np.array([Action.FORWARD, Action.ROTATE_CCW]))
    by_action = pair.poses
    pair.set_poses(start)
    (v0, w0), (v1, w1) = CONTRACT_V1.action_table[Action.FORWARD], CONTRACT_V1.action_table[Action.ROTATE_CCW]
    pair.step_velocities(np.array([v0, v1]), np.array([w0, w1]))
    assert np.array_equal(pair.poses, by_action)


def test_arc_command_follows_exact_unicycle_arc(pair: Twin) -> None:
    v, w, tau, th = 0.05, 1.5, CONTRACT_V1.tau_s, -0.4
    pair.set_poses(np.array([[0.0, 0.0, th], [FAR, FAR, 0.0]]))
    pair.step_velocities(np.array([v, 0.0]), np.array([w, 0.0]))
    expected = [
        v / w * (math.sin(th + w * tau) - math.sin(th)),
        -v / w * (math.cos(th + w * tau) - math.cos(th)),
        th + w * tau,
    ]
    assert pair.poses[0] == pytest.approx(expected, abs=1e-12)


def test_wheel_speeds_are_clipped_to_epuck_limit(pair: Twin) -> None:
    limit = math.pi * CONTRACT_V1.wheel_diameter_m  # 1 rev/s of a 41 mm wheel
    assert pair.max_wheel_speed_mps == pytest.approx(limit)
    assert 0.125 < limit < 0.13
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [FAR, FAR, 0.0]]))
    pair.step_velocities(np.array([1.0, 0.0]), np.array([0.0, 0.0]))
    assert pair.positions[0] == pytest.approx([limit * CONTRACT_V1.tau_s, 0.0], abs=1e-12)
    # a spin far beyond the limit turns at the limit: wheels at +-limit
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [FAR, FAR, 0.0]]))
    pair.step_velocities(np.array([0.0, 0.0]), np.array([100.0, 0.0]))
    max_turn = 2 * limit / CONTRACT_V1.axle_length_m * CONTRACT_V1.tau_s
    assert pair.poses[0, 2] == pytest.approx(math.remainder(max_turn, 2 * math.pi), abs=1e-12)
    assert pair.positions[0] == pytest.approx([0.0, 0.0], abs=1e-15)


def test_yaw_stays_in_half_open_pi_interval(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, math.pi - 0.1], [FAR, FAR, 0.0]]))
    pair.step_actions(np.array([Action.ROTATE_CCW, Action.STOP]))
    assert pair.poses[0, 2] == pytest.approx(-math.pi + 0.1, abs=1e-12)
    pair.set_poses(np.array([[0.0, 0.0, 3 * math.pi], [FAR, FAR, -math.pi]]))
    yaw = pair.poses[:, 2]
    assert np.all((yaw >= -math.pi) & (yaw < math.pi))


def test_frozen_robot_ignores_its_command(pair: Twin) -> None:
    start = np.array([[0.0, 0.0, 0.0], [FAR, FAR, 0.0]])
    pair.set_poses(start)
    result = pair.step_actions(np.array([Action.FORWARD, Action.FORWARD]), frozen=np.array([True, False]))
    assert np.array_equal(pair.poses[0], start[0])
    assert result.moved.tolist() == [False, True]


# ---- collisions ---------------------------------------------------------------------------------
def test_head_on_robots_both_collide_and_stay_put(pair: Twin) -> None:
    start = np.array([[0.0, 0.0, 0.0], [D + 0.012, 0.0, math.pi]])  # 12 mm gap, each moves 8 mm
    pair.set_poses(start)
    placed = pair.poses
    assert placed[1, 2] == -math.pi  # yaw pi is stored wrapped
    result = pair.step_actions(np.array([Action.FORWARD, Action.FORWARD]))
    assert isinstance(result, StepResult)
    assert result.collided.tolist() == [True, True]
    assert result.moved.tolist() == [False, False]
    assert result.contacts == [(0, 1)]
    assert np.array_equal(pair.poses, placed)


def test_robot_driving_into_another_stops_at_contact_and_never_overlaps(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [D + 0.020, 0.0, 1.0]]))
    history = []
    for _ in range(10):
        result = pair.step_actions(np.array([Action.FORWARD, Action.STOP]))
        history.append(result.collided[0])
        assert not result.collided[1]  # struck, did not move: not blocked
        gap = np.linalg.norm(pair.positions[0] - pair.positions[1]) - D
        assert gap >= -1e-6
    # 20 mm gap: two 8 mm moves fit, the third would overlap and is refused
    assert history == [False, False] + [True] * 8
    assert np.linalg.norm(pair.positions[0] - pair.positions[1]) == pytest.approx(D + 0.004, abs=1e-9)


def test_two_robots_pushed_together_never_interpenetrate(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [0.2, 0.0, math.pi]]))
    collided = False
    for _ in range(40):
        result = pair.step_actions(np.array([Action.FORWARD, Action.FORWARD]))
        collided |= bool(result.collided.any())
        assert np.linalg.norm(pair.positions[0] - pair.positions[1]) >= D - 1e-6
    assert collided


def test_undone_robot_blocks_third_robot_moving_into_its_old_place(trio: Twin) -> None:
    # A is blocked by X ahead; C, behind A, would only fit if A had moved
    a, x, c = [0.0, 0.0, 0.0], [D + 0.005, 0.0, 0.0], [-(D + 0.0075), 0.0, 0.0]
    trio.set_poses(np.array([a, x, c]))
    result = trio.step_actions(np.array([Action.FORWARD, Action.STOP, Action.FORWARD]))
    assert result.collided.tolist() == [True, False, True]
    assert result.moved.tolist() == [False, False, False]
    assert result.contacts == [(0, 1), (0, 2)]
    assert np.array_equal(trio.poses, np.array([a, x, c]))


def test_frozen_robot_still_blocks_others(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [D + 0.004, 0.0, 0.0]]))
    result = pair.step_actions(np.array([Action.FORWARD, Action.STOP]), frozen=np.array([False, True]))
    assert result.collided.tolist() == [True, False]
    assert result.contacts == [(0, 1)]


def test_rotating_in_contact_is_not_a_collision(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [D, 0.0, 0.0]]))  # exactly touching
    result = pair.step_actions(np.array([Action.ROTATE_CCW, Action.ROTATE_CW]))
    assert not result.collided.any()
    assert result.moved.all()


def test_crowd_of_random_moves_never_interpenetrates_and_only_blocks_real_overlaps() -> None:
    n = 12
    config = TwinConfig(n_robots=n, start_spread_factor=1.0, min_start_separation_m=0.075)
    rng = np.random.default_rng(11)
    blocked = 0
    with Twin(config) as twin:
        twin.reset(4)
        for _ in range(300):
            before = twin.poses
            v = rng.uniform(-0.13, 0.13, n)
            w = rng.uniform(-3.0, 3.0, n)
            result = twin.step_velocities(v, w)
            after = twin.poses
            assert _pairwise(after).min() >= D - 1e-6
            assert np.array_equal(after[result.collided], before[result.collided])
            assert np.array_equal(result.moved, np.any(after != before, axis=1))
            # a blocked robot's intended pose overlapped another body's start or intended pose
            intended = np.array([_intended_pose(before[i], v[i], w[i]) for i in range(n)])
            for i in np.flatnonzero(result.collided):
                blocked += 1
                others = np.concatenate([np.delete(before, i, axis=0), np.delete(intended, i, axis=0)])
                assert np.hypot(*(others[:, :2] - intended[i, :2]).T).min() < D
    assert blocked > 20  # the crowd really did collide


def _intended_pose(pose: np.ndarray, v: float, w: float) -> np.ndarray:
    """Independent re-derivation of the clipped unicycle step, for the crowd test."""
    c = CONTRACT_V1
    limit = math.pi * c.wheel_diameter_m
    left = min(max(v - w * c.axle_length_m / 2, -limit), limit)
    right = min(max(v + w * c.axle_length_m / 2, -limit), limit)
    v, w = (left + right) / 2, (right - left) / c.axle_length_m
    th = pose[2]
    if abs(w) < 1e-12:
        return np.array([pose[0] + v * c.tau_s * math.cos(th), pose[1] + v * c.tau_s * math.sin(th), th])
    return np.array([
        pose[0] + v / w * (math.sin(th + w * c.tau_s) - math.sin(th)),
        pose[1] - v / w * (math.cos(th + w * c.tau_s) - math.cos(th)),
        th + w * c.tau_s,
    ])


# ---- starts and determinism ---------------------------------------------------------------------
def _trajectory(twin: Twin, seed: int, steps: int = 60) -> list[np.ndarray]:
    twin.reset(seed)
    rng = np.random.default_rng(1000 + seed)
    out = [twin.poses, twin.ray_distances()]
    for _ in range(steps):
        result = twin.step_actions(rng.integers(0, CONTRACT_V1.n_actions, twin.n_robots))
        out += [twin.poses, twin.ray_distances(), result.collided]
    return out


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_reset_with_same_seed_replays_bit_identically() -> None:
    config = TwinConfig(n_robots=8, start_spread_factor=1.0, min_start_separation_m=0.075)
    with Twin(config) as twin:
        first = _trajectory(twin, seed=5, steps=200)
        _trajectory(twin, seed=6, steps=200)  # an episode in between must leave no trace
        second = _trajectory(twin, seed=5, steps=200)
    assert any(c.any() for c in first[4::3])  # the episode had collisions to replay
    assert _same(first, second)


def test_different_seeds_give_different_starts() -> None:
    with Twin(TwinConfig(n_robots=5)) as twin:
        twin.reset(1)
        a = twin.poses
        twin.reset(2)
        b = twin.poses
    assert not np.allclose(a, b)


@pytest.mark.parametrize("n", range(3, 51))
def test_start_respects_thesis_spread_and_min_separation(n: int) -> None:
    config = TwinConfig(n_robots=n)
    with Twin(config) as twin:
        for seed in range(3):
            twin.reset(seed)
            poses = twin.poses
            dist = _pairwise(poses)
            assert dist.min() >= config.min_start_separation_m
            assert dist[np.isfinite(dist)].max() <= 3 * D * n
            assert np.all((poses[:, 2] >= -math.pi) & (poses[:, 2] < math.pi))


def test_two_twins_in_one_process_interleaved_match() -> None:
    config = TwinConfig(n_robots=6, start_spread_factor=1.2, min_start_separation_m=0.08)
    with Twin(config) as a, Twin(config) as b:
        assert a.client_id != b.client_id
        a.reset(9)
        b.reset(9)
        rng_a = np.random.default_rng(3)
        rng_b = np.random.default_rng(3)
        for _ in range(80):
            ra = a.step_actions(rng_a.integers(0, 5, 6))
            rb = b.step_actions(rng_b.integers(0, 5, 6))
            assert np.array_equal(a.poses, b.poses)
            assert np.array_equal(a.ray_distances(), b.ray_distances())
            assert np.array_equal(ra.collided, rb.collided) and ra.contacts == rb.contacts


def test_twins_do_not_see_each_others_bodies() -> None:
    with Twin(TwinConfig(n_robots=2)) as a, Twin(TwinConfig(n_robots=2)) as b:
        a.set_poses(np.array([[0.0, 0.0, 0.0], [FAR, FAR, 0.0]]))
        # b puts a robot right in front of a's robot 0 and one where a's robot 0 would drive
        b.set_poses(np.array([[0.10, 0.0, 0.0], [0.0, 0.0, 0.0]]))
        assert np.all(np.isinf(a.ray_distances()))
        assert not a.step_actions(np.array([Action.FORWARD, Action.STOP])).collided.any()
        b.close()
        assert a.poses[0, 0] == pytest.approx(0.008)


# ---- errors and lifetime ------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 0, -3, 201])
def test_robot_count_out_of_range_is_a_config_error(n: int) -> None:
    with pytest.raises(ConfigError, match="n_robots"):
        TwinConfig(n_robots=n)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"min_start_separation_m": 0.05}, "body diameter"),
        ({"start_spread_factor": 0.2}, "start_spread_factor"),
        ({"sensor_height_m": 0.06}, "sensor_height_m"),
        ({"ray_start_offset_m": 0.02}, "range_min_m"),
    ],
)
def test_bad_config_is_rejected_with_the_field_named(kwargs: dict, word: str) -> None:
    with pytest.raises(ConfigError, match=word):
        Twin(TwinConfig(n_robots=10, **kwargs))


def test_start_that_cannot_be_drawn_raises_simulation_error_saying_what_to_change() -> None:
    config = TwinConfig(n_robots=30, start_spread_factor=0.5, max_start_attempts=30)
    with Twin(config) as twin, pytest.raises(SimulationError, match="start_spread_factor"):
        twin.reset(0)


def test_poses_before_placement_raise(pair: Twin) -> None:
    with pytest.raises(SimulationError, match="reset"):
        pair.poses
    with pytest.raises(SimulationError, match="reset"):
        pair.step_actions(np.array([0, 0]))


@pytest.mark.parametrize(
    "poses, word",
    [
        (np.zeros((3, 3)), "shape"),
        (np.zeros((2, 2)), "shape"),
        (np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0]]), "finite"),
        (np.array([[0.0, 0.0, 0.0], [1.0, np.inf, 0.0]]), "finite"),
        (np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]]), "interpenetrate"),
    ],
)
def test_bad_poses_raise_simulation_error(pair: Twin, poses: np.ndarray, word: str) -> None:
    with pytest.raises(SimulationError, match=word):
        pair.set_poses(poses)


def test_bad_commands_raise_simulation_error(pair: Twin) -> None:
    pair.set_poses(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    with pytest.raises(SimulationError, match="shape"):
        pair.step_actions(np.array([0, 1, 2]))
    with pytest.raises(SimulationError, match="0..4"):
        pair.step_actions(np.array([0, 5]))
    with pytest.raises(SimulationError, match="int"):
        pair.step_actions(np.array([0.0, 1.0]))
    with pytest.raises(SimulationError, match="finite"):
        pair.step_velocities(np.array([0.0, np.nan]), np.zeros(2))
    with pytest.raises(SimulationError, match="shape"):
        pair.step_velocities(np.zeros(3), np.zeros(2))
    with pytest.raises(SimulationError, match="frozen"):
        pair.step_actions(np.array([0, 1]), frozen=np.array([0, 1]))
    assert issubclass(TwinInputError, ValueError)


def test_close_is_idempotent_and_later_use_raises() -> None:
    twin = Twin(TwinConfig(n_robots=2))
    twin.close()
    twin.close()
    assert twin.closed
    with pytest.raises(SimulationError, match="closed"):
        twin.reset(0)


def test_context_manager_closes_the_client() -> None:
    with Twin(TwinConfig(n_robots=2)) as twin:
        twin.reset(0)
    assert twin.closed

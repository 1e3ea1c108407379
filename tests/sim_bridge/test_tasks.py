"""Behaviour of the task discrepancies and the task registry (sim_bridge.world.tasks)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError, UnknownNameError
from sim_bridge.world.tasks import (
    AggregationParams,
    SquareLatticeParams,
    TaskSpec,
    get_task,
    lattice_shape,
    register_task,
    square_assignment,
    square_count,
    square_lattice_discrepancy_for,
    task_names,
    unregister_task,
    usable_square_counts,
)

BUILTIN = ("aggregation", "chain", "dispersion", "square_lattice")
L_SQUARE = 0.28
L_CHAIN = 0.28
L_DISPERSION = 0.35


def _lattice(rows: int, cols: int, side: float) -> np.ndarray:
    return np.array([[x * side, y * side] for y in range(rows) for x in range(cols)], dtype=float)


def _moved(positions: np.ndarray, angle: float, shift: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """Rotated, translated and with robot order shuffled: none of it may matter."""
    c, s = math.cos(angle), math.sin(angle)
    out = positions @ np.array([[c, -s], [s, c]]).T + np.asarray(shift)
    return out[rng.permutation(len(out))]


def _random_start(n: int, rng: np.random.Generator, diameter_m: float | None = None) -> np.ndarray:
    """Uniform in a disc of diameter 3 d_r n with 0.1 m minimum separation (thesis start)."""
    radius = (3 * 0.07 * n if diameter_m is None else diameter_m) / 2
    points: list[np.ndarray] = []
    while len(points) < n:
        r, a = radius * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        if all(np.hypot(*(p - q)) >= 0.1 for q in points):
            points.append(p)
    return np.array(points)


def _brute_force_only_moved(task: TaskSpec, prev: np.ndarray, new: np.ndarray) -> np.ndarray:
    out = np.empty(len(prev))
    for i in range(len(prev)):
        config = prev.copy()
        config[i] = new[i]
        out[i] = task.discrepancy(config)[i]
    return out


# ---- registry ----------------------------------------------------------------------------------
def test_builtin_tasks_are_registered_with_thesis_reward_constants():
    assert set(BUILTIN) <= set(task_names())
    assert get_task("aggregation").collision_penalty == 30
    for name in ("dispersion", "square_lattice", "chain"):
        assert get_task(name).collision_penalty == 5
    for name in BUILTIN:
        assert get_task(name).moving_penalty == pytest.approx(0.1)
    assert {n: get_task(n).min_robots for n in BUILTIN} == {
        "dispersion": 2, "square_lattice": 4, "aggregation": 2, "chain": 3,
    }


def test_unknown_task_name_error_lists_known_names():
    with pytest.raises(UnknownNameError) as info:
        get_task("foo")
    message = str(info.value)
    assert "foo" in message
    for name in BUILTIN:
        assert name in message


@pytest.mark.parametrize(
    ("task", "n", "reason"),
    [
        ("dispersion", 1, "at least 2"),
        ("aggregation", 1, "at least 2"),
        ("chain", 2, "at least 3"),
        ("square_lattice", 1, "fewer than 4"),
        ("square_lattice", 3, "fewer than 4"),
        ("square_lattice", 7, "prime"),
        ("square_lattice", 11, "prime"),
    ],
)
def test_unusable_robot_counts_are_refused_with_a_reason(task: str, n: int, reason: str):
    with pytest.raises(ConfigError, match=reason):
        get_task(task).validate_robot_count(n)
    with pytest.raises(ConfigError, match=reason):
        get_task(task).discrepancy(np.random.default_rng(0).uniform(size=(n, 2)))


def test_square_lattice_refusal_lists_the_usable_counts():
    with pytest.raises(ConfigError) as info:
        get_task("square_lattice").validate_robot_count(7)
    message = str(info.value)
    assert "4, 6, 8, 9, 10, 12" in message and "49, 50" in message
    assert ", 7," not in message and ", 11," not in message


def test_usable_robot_counts_are_accepted_silently():
    for name in BUILTIN:
        get_task(name).validate_robot_count(9 if name == "square_lattice" else 3)
    for n in (4, 6, 8, 9, 50):
        get_task("square_lattice").validate_robot_count(n)


def test_square_count_follows_the_most_squares_factorisation():
    assert {n: square_count(n) for n in (4, 6, 8, 9, 10, 12, 50)} == {
        4: 1, 6: 2, 8: 3, 9: 4, 10: 4, 12: 6, 50: 36,
    }
    assert lattice_shape(50) == (5, 10)
    assert lattice_shape(7) is None and lattice_shape(3) is None
    assert usable_square_counts(16) == (4, 6, 8, 9, 10, 12, 14, 15, 16)


def test_positions_must_be_a_finite_n_by_2_array():
    task = get_task("dispersion")
    with pytest.raises(ConfigError, match=r"\[n, 2\]"):
        task.discrepancy(np.zeros((4, 3)))
    with pytest.raises(ConfigError, match="finite"):
        task.discrepancy(np.array([[0.0, 0.0], [np.nan, 1.0]]))
    with pytest.raises(ConfigError, match="same shape"):
        task.discrepancy_only_moved(np.zeros((3, 2)), np.zeros((4, 2)))


def test_builtin_tasks_cannot_be_unregistered_or_silently_replaced():
    spec = get_task("dispersion")
    with pytest.raises(ConfigError, match="already registered"):
        register_task(spec)
    with pytest.raises(ConfigError, match="built in"):
        unregister_task("dispersion")
    assert get_task("dispersion") is spec


def test_with_params_replaces_parameters_and_rejects_unknown_fields():
    task = get_task("dispersion").with_params(target_distance_m=0.5)
    two = np.array([[0.0, 0.0], [0.5, 0.0]])
    assert task.discrepancy(two) == pytest.approx([0.0, 0.0], abs=1e-9)
    assert get_task("dispersion").discrepancy(two)[0] == pytest.approx(3000 * 0.15**2)
    with pytest.raises(ConfigError, match="target_distance_m"):
        get_task("dispersion").with_params(spacing_m=1.0)
    with pytest.raises(ConfigError, match="> 0"):
        get_task("dispersion").with_params(target_distance_m=-1.0)


# ---- user tasks --------------------------------------------------------------------------------
@dataclass(frozen=True)
class _RingParams:
    radius_m: float = 0.5
    upscale: float = 10.0


def _ring(positions: np.ndarray, params: _RingParams) -> np.ndarray:
    centre = positions.mean(axis=-2, keepdims=True)
    return params.upscale * (np.linalg.norm(positions - centre, axis=-1) - params.radius_m) ** 2


@pytest.fixture
def ring_task():
    names: list[str] = []

    def make(batched: bool) -> TaskSpec:
        name = f"test_ring_{'batched' if batched else 'plain'}"
        register_task(TaskSpec(name, _ring, _RingParams(), min_robots=2, batched=batched))
        names.append(name)
        return get_task(name)

    yield make
    for name in names:
        unregister_task(name)


@pytest.mark.parametrize("batched", [False, True])
def test_user_registered_task_works_end_to_end(ring_task, batched: bool):
    task = ring_task(batched)
    assert task.name in task_names()
    assert task.collision_penalty == 5 and task.moving_penalty == pytest.approx(0.1)
    angles = np.linspace(0, 2 * math.pi, 6, endpoint=False)
    ring = 0.5 * np.stack([np.cos(angles), np.sin(angles)], axis=1) + 3.0
    assert task.discrepancy(ring) == pytest.approx(np.zeros(6), abs=1e-12)
    assert task.total(ring) == pytest.approx(0.0, abs=1e-12)

    rng = np.random.default_rng(7)
    prev = rng.uniform(-1, 1, size=(6, 2))
    new = prev + rng.normal(0, 0.05, size=(6, 2))
    moved = task.discrepancy_only_moved(prev, new)
    assert moved.dtype == np.float64 and moved.shape == (6,)
    np.testing.assert_allclose(moved, _brute_force_only_moved(task, prev, new), rtol=1e-12, atol=1e-12)
    # Only-moved is not the same thing as evaluating the new configuration.
    assert not np.allclose(moved, task.discrepancy(new))
    with pytest.raises(ConfigError, match="at least 2"):
        task.discrepancy(np.zeros((1, 2)))


def test_user_task_must_return_one_value_per_robot():
    register_task(TaskSpec("test_bad_shape", lambda p, params: np.zeros(3), _RingParams()))
    try:
        with pytest.raises(ConfigError, match="shape"):
            get_task("test_bad_shape").discrepancy(np.zeros((4, 2)))
    finally:
        unregister_task("test_bad_shape")


def test_task_spec_rejects_a_params_class_instead_of_an_instance():
    with pytest.raises(ConfigError, match="dataclass instance"):
        TaskSpec("test_bad_params", _ring, _RingParams)


# ---- dispersion --------------------------------------------------------------------------------
def test_dispersion_is_zero_when_every_nearest_robot_is_l_away():
    task = get_task("dispersion")
    two = np.array([[0.0, 0.0], [L_DISPERSION, 0.0]])
    triangle = np.array([[0.0, 0.0], [L_DISPERSION, 0.0], [L_DISPERSION / 2, L_DISPERSION * math.sqrt(3) / 2]])
    assert task.discrepancy(two) == pytest.approx([0.0, 0.0], abs=1e-12)
    assert task.discrepancy(triangle) == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)


def test_dispersion_penalises_the_distance_to_the_nearest_robot_only():
    # Robot 2 is far; robots 0 and 1 are 0.2 m apart: H = 3000 (0.2 - 0.35)^2 = 67.5 each.
    config = np.array([[0.0, 0.0], [0.2, 0.0], [1.0, 0.0]])
    assert get_task("dispersion").discrepancy(config) == pytest.approx([67.5, 67.5, 3000 * (0.8 - 0.35) ** 2])


# ---- aggregation -------------------------------------------------------------------------------
def test_aggregation_matches_a_hand_computed_configuration():
    # Robots on a line at 0, 0.3 and 0.9 m; x = 0.5 m, l_A = 0.035 m, so 2 l_A = 0.07 m.
    # Robot 0: itself and robot 1 within 0.5 -> n = 2; d_max = 0.9 -> min(x, d_max) = 0.5.
    # Robot 1: robots 0, 1 within 0.5 (robot 2 is 0.6 away) -> n = 2; d_max = 0.6 -> 0.5.
    # Robot 2: only itself -> n = 1; d_max = 0.9 -> 0.5.
    config = np.array([[0.0, 0.0], [0.3, 0.0], [0.9, 0.0]])
    rho_2 = 2 * 0.07**2 / (0.5 + 0.07) ** 2  # 0.030163...
    rho_1 = 1 * 0.07**2 / (0.5 + 0.07) ** 2  # 0.015082...
    expected = [250 * (rho_2 - 0.6) ** 2, 250 * (rho_2 - 0.6) ** 2, 250 * (rho_1 - 0.6) ** 2]
    assert get_task("aggregation").discrepancy(config) == pytest.approx(expected, rel=1e-12)
    assert expected[0] == pytest.approx(81.18, abs=0.01)


def test_aggregation_uses_the_farthest_robot_when_it_is_inside_the_sensing_range():
    # Two robots 0.2 m apart: n = 2 each, d_max = 0.2 < x.
    rho = 2 * 0.07**2 / (0.2 + 0.07) ** 2
    value = get_task("aggregation").discrepancy(np.array([[0.0, 0.0], [0.2, 0.0]]))
    assert value == pytest.approx([250 * (rho - 0.6) ** 2] * 2, rel=1e-12)


def test_aggregation_defaults_come_from_the_contract():
    params = AggregationParams()
    assert params.body_radius_m == CONTRACT_V1.body_diameter_m / 2
    assert params.sensing_range_m == CONTRACT_V1.range_max_m
    assert AggregationParams.from_contract(CONTRACT_V1, upscale=100.0).upscale == 100.0


# ---- chain -------------------------------------------------------------------------------------
def test_chain_is_zero_for_collinear_robots_spaced_l():
    task = get_task("chain")
    three = np.array([[0.0, 0.0], [L_CHAIN, 0.0], [2 * L_CHAIN, 0.0]])
    assert task.discrepancy(three) == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    rng = np.random.default_rng(3)
    five = _moved(np.array([[k * L_CHAIN, 0.0] for k in range(5)]), 0.7, (1.0, -2.0), rng)
    assert task.discrepancy(five) == pytest.approx(np.zeros(5), abs=1e-9)


def test_chain_penalises_a_bent_middle_robot():
    # Middle robot with its neighbours at a right angle, both l away: cos = 0, a = 1 -> R_c * 1.
    config = np.array([[L_CHAIN, 0.0], [0.0, 0.0], [0.0, L_CHAIN]])
    assert get_task("chain").discrepancy(config)[1] == pytest.approx(10.0)


def test_chain_survives_coincident_robots():
    config = np.array([[0.0, 0.0], [0.0, 0.0], [0.3, 0.0], [0.3, 0.0]])
    value = get_task("chain").discrepancy(config)
    assert np.all(np.isfinite(value))
    moved = get_task("chain").discrepancy_only_moved(config, config)
    assert np.all(np.isfinite(moved))


# ---- square lattice ----------------------------------------------------------------------------
@pytest.mark.parametrize(("rows", "cols", "n_squares"), [(2, 2, 1), (2, 3, 2), (3, 3, 4), (2, 4, 3)])
def test_square_lattice_is_zero_for_a_perfect_lattice(rows: int, cols: int, n_squares: int):
    rng = np.random.default_rng(rows * 10 + cols)
    config = _moved(_lattice(rows, cols, L_SQUARE), 0.4, (2.0, 1.0), rng)
    assert get_task("square_lattice").discrepancy(config) == pytest.approx(np.zeros(rows * cols), abs=1e-9)
    squares = square_assignment(config)
    assert squares.shape == (n_squares, 4)
    assert set(squares.ravel()) == set(range(rows * cols))


def test_square_lattice_fitted_method_recovers_a_large_lattice():
    rng = np.random.default_rng(50)
    config = _moved(_lattice(5, 10, L_SQUARE), 1.1, (-3.0, 4.0), rng)
    task = get_task("square_lattice")
    assert task.discrepancy(config) == pytest.approx(np.zeros(50), abs=1e-9)
    squares = square_assignment(config)
    assert squares.shape == (36, 4) and set(squares.ravel()) == set(range(50))
    # Jitter raises the discrepancy smoothly instead of breaking the assignment.
    jittered = config + rng.normal(0, 0.005, config.shape)
    assert 0 < task.total(jittered) < 50 * 1.0


def test_square_lattice_is_positive_off_the_lattice_and_independent_of_robot_order():
    rng = np.random.default_rng(11)
    task = get_task("square_lattice")
    config = _random_start(8, rng)
    value = task.discrepancy(config)
    assert np.all(value > 0)
    order = rng.permutation(8)
    np.testing.assert_allclose(task.discrepancy(config[order]), value[order], rtol=1e-12)


def _thesis_member_cost(positions: np.ndarray, member: int, square: tuple[int, ...]) -> float:
    """Eq. 5.8 by enumeration of which other member is the diagonal partner."""
    others = [j for j in square if j != member]
    d = {j: float(np.hypot(*(positions[member] - positions[j]))) for j in others}
    best = math.inf
    for diagonal in others:
        sides = [j for j in others if j != diagonal]
        value = sum(2 * (d[j] - L_SQUARE) ** 2 for j in sides) + (d[diagonal] - L_SQUARE * math.sqrt(2)) ** 2
        best = min(best, value)
    return best


def _brute_force_square(positions: np.ndarray) -> tuple[float, np.ndarray]:
    """Eqs. 5.10-5.12 by trying every family of n_S distinct 4-subsets that covers all robots."""
    n = len(positions)
    n_squares = square_count(n)
    subsets = list(itertools.combinations(range(n), 4))
    member = np.array([[_thesis_member_cost(positions, i, sq) for i in sq] for sq in subsets])
    cost = member.sum(axis=1)
    families = np.array(list(itertools.combinations(range(len(subsets)), n_squares)))
    covered = np.zeros(len(families), dtype=np.int64)
    bits = np.array([sum(1 << i for i in sq) for sq in subsets])
    for k in range(n_squares):
        covered |= bits[families[:, k]]
    valid = families[covered == (1 << n) - 1]
    best = valid[np.argmin(cost[valid].sum(axis=1))]
    sums, counts = np.zeros(n), np.zeros(n)
    for s in best:
        for slot, i in enumerate(subsets[s]):
            sums[i] += member[s, slot]
            counts[i] += 1
    return float(cost[best].sum()), 1000 * sums / counts


@pytest.mark.parametrize("n", [6, 8])
def test_square_lattice_assignment_is_exact_against_brute_force(n: int):
    rng = np.random.default_rng(100 + n)
    task = get_task("square_lattice")
    for trial in range(4):
        diameter = [0.6, 1.0, 3 * 0.07 * n, 0.8][trial]
        config = _random_start(n, rng, diameter)
        objective, expected = _brute_force_square(config)
        np.testing.assert_allclose(task.discrepancy(config), expected, rtol=1e-9, atol=1e-9)
        squares = square_assignment(config)
        found = sum(_thesis_member_cost(config, i, tuple(sq)) for sq in squares for i in sq)
        assert found == pytest.approx(objective, rel=1e-12)
        assert len({tuple(sorted(sq)) for sq in squares}) == square_count(n)  # distinct squares


def test_square_lattice_fitted_method_never_beats_the_exact_optimum():
    rng = np.random.default_rng(9)
    exact = get_task("square_lattice")
    fitted = exact.with_params(exact_max_robots=0)
    for _ in range(3):
        config = _random_start(9, rng)

        def objective(squares: np.ndarray) -> float:
            return sum(_thesis_member_cost(config, i, tuple(sq)) for sq in squares for i in sq)

        assert objective(square_assignment(config, fitted.params)) >= objective(square_assignment(config)) - 1e-12
        assert fitted.total(config) > 0


def test_square_lattice_exact_cutoff_is_bounded():
    with pytest.raises(ConfigError, match="exact_max_robots"):
        SquareLatticeParams(exact_max_robots=12)
    assert SquareLatticeParams(exact_max_robots=10).exact_max_robots == 10


def test_square_lattice_with_given_squares_requires_a_cover():
    config = _lattice(2, 3, L_SQUARE)
    with pytest.raises(ConfigError, match="cover"):
        square_lattice_discrepancy_for(config, np.array([[0, 1, 3, 4]]))
    assert square_lattice_discrepancy_for(config, np.array([[0, 1, 3, 4], [1, 2, 4, 5]])) == pytest.approx(
        np.zeros(6), abs=1e-12
    )


def test_square_lattice_only_moved_keeps_the_unmoved_assignment_above_the_cutoff():
    rng = np.random.default_rng(21)
    task = get_task("square_lattice")
    prev = _moved(_lattice(3, 4, L_SQUARE), 0.3, (0.0, 0.0), rng) + rng.normal(0, 0.03, (12, 2))
    new = prev + rng.normal(0, 0.01, prev.shape)
    squares = square_assignment(prev)
    expected = np.empty(12)
    for i in range(12):
        config = prev.copy()
        config[i] = new[i]
        expected[i] = square_lattice_discrepancy_for(config, squares)[i]
    np.testing.assert_allclose(task.discrepancy_only_moved(prev, new), expected, rtol=1e-12)


# ---- only-moved, every task --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "sizes"),
    [
        ("dispersion", (2, 3, 5, 9, 20)),
        ("aggregation", (2, 3, 5, 9, 20)),
        ("chain", (3, 4, 7, 9, 20)),
        ("square_lattice", (4, 6, 8, 9)),
    ],
)
def test_only_moved_equals_the_one_robot_at_a_time_definition(name: str, sizes: tuple[int, ...]):
    task = get_task(name)
    rng = np.random.default_rng(len(name))
    for n in sizes:
        prev = _random_start(n, rng, diameter_m=0.3 * math.sqrt(n) + 0.3)
        new = prev + rng.normal(0, 0.05, prev.shape)
        np.testing.assert_allclose(
            task.discrepancy_only_moved(prev, new), _brute_force_only_moved(task, prev, new), rtol=1e-10, atol=1e-10
        )


@pytest.mark.parametrize("name", BUILTIN)
def test_discrepancies_are_float64_per_robot_and_total_is_their_sum(name: str):
    task = get_task(name)
    config = _random_start(9, np.random.default_rng(5))
    value = task.discrepancy(config)
    assert value.dtype == np.float64 and value.shape == (9,)
    assert np.all(value >= 0)
    assert task.total(config) == pytest.approx(float(value.sum()))
    batch = task.discrepancy_batch(np.stack([config, config[::-1]]))
    np.testing.assert_allclose(batch, np.stack([value, value[::-1]]), rtol=1e-12)

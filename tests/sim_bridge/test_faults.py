"""Behaviour of the sensor/communication fault models (sim_bridge.world.faults)."""

from __future__ import annotations

import copy
import dataclasses
import importlib.resources
import json
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError, ContractError, SimulationError, UnknownNameError
from sim_bridge.world.faults import (
    FaultModel,
    FaultProfile,
    fault_profile_names,
    load_fault_profile,
)

N_SENSORS = CONTRACT_V1.n_sensors


def _state(rng: np.random.Generator) -> dict:
    return copy.deepcopy(rng.bit_generator.state)


def _run_ticks(model: FaultModel, rng: np.random.Generator, distances, positions, ticks: int):
    """Collect every per-tick output of a model for a few ticks."""
    out = []
    for tick in range(ticks):
        readings = model.apply_to_readings(distances, tick, rng)
        delivered, latency = model.deliveries(positions, tick, rng)
        out.append((readings.copy(), model.robot_alive(tick), delivered, latency))
    return out


def _random_world(n: int, seed: int = 7):
    rng = np.random.default_rng(seed)
    distances = rng.uniform(0.0, 0.6, (n, N_SENSORS))
    distances[rng.random((n, N_SENSORS)) < 0.3] = np.inf
    positions = rng.uniform(-1.5, 1.5, (n, 2))
    return distances, positions


# ---- presets and loading -----------------------------------------------------------------------


def test_shipped_presets_are_none_mild_harsh():
    assert fault_profile_names() == ("harsh", "mild", "none")


@pytest.mark.parametrize("name", ["none", "mild", "harsh"])
def test_every_preset_loads_under_its_name_and_sets_every_key(name):
    profile = load_fault_profile(name)
    assert profile.name == name
    # A preset that omitted a key would silently inherit a default: make them explicit.
    text = importlib.resources.files("sim_bridge.world").joinpath("fault_profiles", f"{name}.toml").read_text(
        encoding="utf-8"
    )
    assert set(tomllib.loads(text)) == set(FaultProfile.valid_keys()) - {"name"}


def test_none_preset_is_the_identity_and_the_others_are_not():
    assert load_fault_profile("none").is_identity
    assert load_fault_profile("none") == FaultProfile(name="none")
    assert not load_fault_profile("mild").is_identity
    assert not load_fault_profile("harsh").is_identity


def test_harsh_is_harsher_than_mild_in_every_probability_and_noise():
    mild, harsh = load_fault_profile("mild"), load_fault_profile("harsh")
    for field in ("reading_noise_std_m", "reading_dropout_prob", "sensor_failure_prob",
                  "message_loss_prob", "robot_failure_prob"):
        assert getattr(harsh, field) > getattr(mild, field), field
    assert harsh.message_range_m < mild.message_range_m
    assert harsh.max_latency_ticks >= mild.max_latency_ticks


def test_preset_latency_stays_within_contract_freshness():
    # A message older than max_message_age_s is dropped by the contract; a preset whose
    # latency always exceeded it would silently mean "no neighbours at all".
    for name in fault_profile_names():
        profile = load_fault_profile(name)
        assert profile.max_latency_ticks * CONTRACT_V1.tau_s <= CONTRACT_V1.max_message_age_s


def test_unknown_preset_name_lists_the_presets():
    with pytest.raises(UnknownNameError) as info:
        load_fault_profile("harsch")
    message = str(info.value)
    assert "harsch" in message and "harsh" in message and "mild" in message and "none" in message
    assert isinstance(info.value, KeyError) and isinstance(info.value, ConfigError)


def test_profile_loads_from_a_toml_path_named_by_its_stem(tmp_path):
    path = tmp_path / "lab_radio.toml"
    path.write_text("message_loss_prob = 0.2\nmessage_range_m = 0.8\n", encoding="utf-8")
    for ref in (path, str(path)):
        profile = load_fault_profile(ref)
        assert profile.name == "lab_radio"
        assert profile.message_loss_prob == 0.2 and profile.message_range_m == 0.8
        # Keys left out mean "no such fault".
        assert profile.reading_noise_std_m == 0.0 and profile.robot_failure_prob == 0.0


def test_name_key_in_toml_wins_over_the_stem(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text('name = "bench"\nreading_dropout_prob = 0.1\n', encoding="utf-8")
    assert FaultProfile.from_toml(path).name == "bench"


def test_broken_or_missing_toml_file_is_a_config_error_naming_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("message_loss_prob = = 0.2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_fault_profile(bad)
    with pytest.raises(ConfigError, match="missing.toml"):
        load_fault_profile(tmp_path / "missing.toml")


# ---- validation --------------------------------------------------------------------------------


def test_unknown_key_names_it_suggests_the_closest_and_lists_valid_keys():
    with pytest.raises(ConfigError) as info:
        FaultProfile.from_dict({"reading_noise_std": 0.01}, name="typo")
    message = str(info.value)
    assert "'reading_noise_std'" in message
    assert "did you mean 'reading_noise_std_m'" in message
    for key in FaultProfile.valid_keys():
        assert key in message


def test_unknown_key_in_a_toml_file_names_the_file_and_the_key(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text("message_los_prob = 0.2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"typo\.toml.*'message_los_prob'.*'message_loss_prob'"):
        load_fault_profile(path)


@pytest.mark.parametrize(
    "field",
    ["reading_dropout_prob", "sensor_failure_prob", "sensor_failure_stuck_fraction",
     "message_loss_prob", "robot_failure_prob"],
)
@pytest.mark.parametrize("value", [1.5, -0.1, math.nan])
def test_probability_outside_unit_interval_is_rejected_naming_field_and_range(field, value):
    with pytest.raises(ConfigError, match=rf"{field} must be in \[0, 1\]"):
        FaultProfile(**{field: value})


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"reading_noise_std_m": -0.001}, r"reading_noise_std_m must be finite and >= 0"),
        ({"reading_noise_std_m": math.inf}, r"reading_noise_std_m must be finite and >= 0"),
        ({"message_latency_ticks": -1}, r"message_latency_ticks must be an integer >= 0"),
        ({"message_latency_jitter_ticks": -2}, r"message_latency_jitter_ticks must be an integer >= 0"),
        ({"message_latency_ticks": 1.5}, r"message_latency_ticks must be an integer"),
        ({"message_range_m": 0.0}, r"message_range_m must be > 0"),
        ({"message_range_m": math.nan}, r"message_range_m must be > 0"),
        ({"robot_failure_tick_range": (30, 10)}, r"0 <= earliest <= latest, got \[30, 10\]"),
        ({"robot_failure_tick_range": (-1, 10)}, r"0 <= earliest <= latest"),
        ({"robot_failure_tick_range": (5,)}, r"robot_failure_tick_range must be \[earliest, latest\]"),
        ({"message_loss_prob": True}, r"message_loss_prob must be a number"),
        ({"message_loss_prob": "0.2"}, r"message_loss_prob must be a number"),
        ({"name": ""}, r"name must be a non-empty string"),
    ],
)
def test_invalid_values_are_rejected_with_the_field_and_valid_range(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        FaultProfile(**kwargs)


def test_profile_is_frozen():
    profile = load_fault_profile("mild")
    with pytest.raises(dataclasses.FrozenInstanceError):
        profile.message_loss_prob = 0.9  # type: ignore[misc]


# ---- serialisation -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["none", "mild", "harsh"])
def test_toml_round_trip_gives_an_equal_profile(name, tmp_path):
    profile = load_fault_profile(name)
    path = tmp_path / "round.toml"
    path.write_text(profile.to_toml(), encoding="utf-8")
    assert FaultProfile.from_toml(path) == profile


def test_odd_values_survive_the_toml_round_trip(tmp_path):
    profile = FaultProfile(name='odd "name"', reading_noise_std_m=1e-7, message_range_m=0.123456789,
                           robot_failure_prob=1.0, robot_failure_tick_range=(3, 3))
    path = tmp_path / "odd.toml"
    path.write_text(profile.to_toml(), encoding="utf-8")
    assert FaultProfile.from_toml(path) == profile


@pytest.mark.parametrize("name", ["none", "mild", "harsh"])
def test_to_dict_is_strict_json_and_rebuilds_the_profile(name):
    profile = load_fault_profile(name)
    text = json.dumps(profile.to_dict(), allow_nan=False)  # inf must not leak as Infinity
    assert FaultProfile.from_dict(json.loads(text)) == profile


# ---- the identity profile ----------------------------------------------------------------------


def test_none_profile_draws_nothing_and_returns_inputs_unchanged():
    n = 6
    model = FaultModel(load_fault_profile("none"), n)
    rng = np.random.default_rng(123)
    before = _state(rng)
    distances, positions = _random_world(n)
    reference = distances.copy()
    model.reset(rng)
    for tick in range(20):
        readings = model.apply_to_readings(distances, tick, rng)
        assert readings is distances
        delivered, latency = model.deliveries(positions, tick, rng)
        assert np.array_equal(delivered, ~np.eye(n, dtype=bool))
        assert latency.dtype == np.int64 and not latency.any()
        assert model.robot_alive(tick).all()
    assert _state(rng) == before
    assert np.array_equal(distances, reference)
    assert not model.episode.failed_sensors.any() and model.episode.failed_robot is None


def test_message_only_profile_leaves_readings_alone_without_drawing():
    model = FaultModel(FaultProfile(message_loss_prob=0.5, robot_failure_prob=1.0), 4)
    rng = np.random.default_rng(1)
    model.reset(rng)
    distances, _ = _random_world(4)
    before = _state(rng)
    assert model.apply_to_readings(distances, 0, rng) is distances
    assert _state(rng) == before


def test_fault_model_never_touches_the_global_rng():
    np.random.seed(99)
    before = np.random.get_state()
    model = FaultModel(load_fault_profile("harsh"), 5)
    rng = np.random.default_rng(5)
    model.reset(rng)
    _run_ticks(model, rng, *_random_world(5), ticks=5)
    after = np.random.get_state()
    assert all(np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b for a, b in zip(before, after))


# ---- determinism -------------------------------------------------------------------------------


def test_same_seed_gives_the_same_faults():
    n = 7
    distances, positions = _random_world(n)
    runs = []
    for _ in range(2):
        model = FaultModel(load_fault_profile("harsh"), n)
        rng = np.random.default_rng(2024)
        episode = model.reset(rng)
        runs.append((episode.to_dict(), _run_ticks(model, rng, distances, positions, ticks=30)))
    (ep_a, ticks_a), (ep_b, ticks_b) = runs
    assert ep_a == ep_b
    for tick_a, tick_b in zip(ticks_a, ticks_b):
        for a, b in zip(tick_a, tick_b):
            assert np.array_equal(a, b)


def test_different_seeds_give_different_faults():
    n = 7
    distances, positions = _random_world(n)
    outputs = []
    for seed in (1, 2):
        model = FaultModel(load_fault_profile("harsh"), n)
        rng = np.random.default_rng(seed)
        model.reset(rng)
        outputs.append(_run_ticks(model, rng, distances, positions, ticks=3))
    assert not np.array_equal(outputs[0][0][0], outputs[1][0][0])


def test_draw_count_does_not_depend_on_the_data():
    # The robots' trajectories must not shift the fault stream: the same seed, fed
    # different distances and positions, ends in the same generator state with the
    # same per-draw fault masks.
    n = 5
    profile = load_fault_profile("harsh")
    states, dropped, lost = [], [], []
    for world_seed in (1, 2):
        distances, positions = _random_world(n, seed=world_seed)
        distances = np.where(np.isinf(distances), 0.3, distances)  # so dropout is visible
        model = FaultModel(profile, n)
        rng = np.random.default_rng(77)
        model.reset(rng)
        readings = model.apply_to_readings(distances, 0, rng)
        delivered, _ = model.deliveries(np.zeros((n, 2)), 0, rng)  # all in range
        model.deliveries(positions, 1, rng)
        states.append(_state(rng))
        dropped.append(np.isinf(readings) & ~model.episode.failed_sensors)
        lost.append(~delivered)
    assert states[0] == states[1]
    assert np.array_equal(dropped[0], dropped[1])
    assert np.array_equal(lost[0], lost[1])


def test_draws_follow_the_documented_order():
    # Replaying the module docstring's draw list by hand must leave the generator in
    # the same state: the order is part of the API (recorded seeds stay valid).
    n = 4
    profile = load_fault_profile("harsh")
    model = FaultModel(profile, n)
    rng = np.random.default_rng(31)
    distances, positions = _random_world(n)
    model.reset(rng)
    model.apply_to_readings(distances, 0, rng)
    model.deliveries(positions, 0, rng)

    replay = np.random.default_rng(31)
    shape = (n, N_SENSORS)
    replay.random(shape)
    replay.random(shape)
    replay.uniform(CONTRACT_V1.range_min_m, CONTRACT_V1.range_max_m, shape)
    replay.random()
    replay.integers(n)
    replay.integers(profile.robot_failure_tick_range[0], profile.robot_failure_tick_range[1] + 1)
    replay.normal(0.0, profile.reading_noise_std_m, shape)
    replay.random(shape)
    replay.random((n, n))
    replay.integers(0, profile.message_latency_jitter_ticks + 1, (n, n))
    assert _state(rng) == _state(replay)


@pytest.mark.parametrize(
    ("profile", "draws"),
    [
        (FaultProfile(reading_noise_std_m=0.01), lambda r, n: r.normal(0.0, 0.01, (n, N_SENSORS))),
        (FaultProfile(reading_dropout_prob=0.1), lambda r, n: r.random((n, N_SENSORS))),
        (FaultProfile(message_loss_prob=0.1), lambda r, n: r.random((n, n))),
        (FaultProfile(message_latency_jitter_ticks=1), lambda r, n: r.integers(0, 2, (n, n))),
        (FaultProfile(sensor_failure_prob=0.1), lambda r, n: r.random((n, N_SENSORS))),
        (FaultProfile(message_range_m=1.0, message_latency_ticks=1), lambda r, n: None),
    ],
)
def test_a_disabled_fault_draws_nothing(profile, draws):
    n = 3
    model = FaultModel(profile, n)
    rng = np.random.default_rng(32)
    model.reset(rng)
    distances, positions = _random_world(n)
    model.apply_to_readings(distances, 0, rng)
    model.deliveries(positions, 0, rng)
    replay = np.random.default_rng(32)
    draws(replay, n)
    assert _state(rng) == _state(replay)


# ---- readings ----------------------------------------------------------------------------------


def test_dropout_rate_matches_its_probability():
    n, ticks, prob = 50, 400, 0.2
    model = FaultModel(FaultProfile(reading_dropout_prob=prob), n)
    rng = np.random.default_rng(3)
    model.reset(rng)
    distances = np.full((n, N_SENSORS), 0.25)
    dropped = sum(int(np.isinf(model.apply_to_readings(distances, t, rng)).sum()) for t in range(ticks))
    total = n * N_SENSORS * ticks  # binomial std of the rate ~ 0.001
    assert abs(dropped / total - prob) < 0.005


def test_noise_has_the_configured_std_and_zero_mean():
    n, ticks, std = 50, 200, 0.01
    model = FaultModel(FaultProfile(reading_noise_std_m=std), n)
    rng = np.random.default_rng(4)
    model.reset(rng)
    distances = np.full((n, N_SENSORS), 0.25)  # far from 0, so clipping never bites
    samples = np.stack([model.apply_to_readings(distances, t, rng) for t in range(ticks)]) - 0.25
    assert abs(samples.std() / std - 1.0) < 0.02
    assert abs(samples.mean()) < 0.0002


def test_noise_never_makes_a_distance_negative_and_inf_stays_inf():
    n = 20
    model = FaultModel(FaultProfile(reading_noise_std_m=0.05), n)
    rng = np.random.default_rng(5)
    model.reset(rng)
    distances = np.zeros((n, N_SENSORS))
    distances[:, ::2] = np.inf
    for tick in range(50):
        out = model.apply_to_readings(distances, tick, rng)
        assert (out >= 0.0).all()
        assert np.isinf(out[:, ::2]).all()
        assert np.isfinite(out[:, 1::2]).all()


def test_readings_keep_their_float_dtype_and_input_is_not_modified():
    model = FaultModel(load_fault_profile("harsh"), 3)
    rng = np.random.default_rng(6)
    model.reset(rng)
    distances = np.full((3, N_SENSORS), 0.2, dtype=np.float32)
    out = model.apply_to_readings(distances, 0, rng)
    assert out.dtype == np.float32
    assert (distances == np.float32(0.2)).all()


def test_sensor_failures_follow_their_probabilities_and_last_the_episode():
    n, prob, stuck_fraction = 40, 0.3, 0.5
    profile = FaultProfile(sensor_failure_prob=prob, sensor_failure_stuck_fraction=stuck_fraction,
                           reading_noise_std_m=0.01, reading_dropout_prob=0.5)
    model = FaultModel(profile, n)
    rng = np.random.default_rng(8)
    failed = stuck = 0
    for _ in range(50):
        episode = model.reset(rng)
        failed += int(episode.failed_sensors.sum())
        stuck += int(episode.stuck_sensors.sum())
        assert not (episode.stuck_sensors & ~episode.failed_sensors).any()
        stuck_d = episode.stuck_distance_m[episode.stuck_sensors]
        assert ((stuck_d >= CONTRACT_V1.range_min_m) & (stuck_d <= CONTRACT_V1.range_max_m)).all()
        assert np.isnan(episode.stuck_distance_m[~episode.stuck_sensors]).all()
        distances = rng.uniform(0.0, 0.4, (n, N_SENSORS))
        for tick in range(5):
            out = model.apply_to_readings(distances, tick, rng)
            # Neither noise nor dropout touches a failed sensor.
            assert np.isinf(out[episode.dead_sensors]).all()
            assert np.array_equal(out[episode.stuck_sensors], stuck_d)
    total = 50 * n * N_SENSORS
    assert abs(failed / total - prob) < 0.02
    assert abs(stuck / failed - stuck_fraction) < 0.04


# ---- robot failure -----------------------------------------------------------------------------


def test_robot_fails_at_the_sampled_tick_and_is_alive_before():
    n = 6
    model = FaultModel(FaultProfile(robot_failure_prob=1.0, robot_failure_tick_range=(10, 30)), n)
    rng = np.random.default_rng(9)
    seen_robots, seen_ticks = set(), set()
    for _ in range(200):
        episode = model.reset(rng)
        robot, tick = episode.failed_robot, episode.failure_tick
        assert robot is not None and 10 <= tick <= 30
        seen_robots.add(robot)
        seen_ticks.add(tick)
        assert model.robot_alive(tick - 1).all()
        for later in (tick, tick + 1, 10_000):
            alive = model.robot_alive(later)
            assert not alive[robot] and alive.sum() == n - 1
    assert seen_robots == set(range(n))
    assert {10, 30} <= seen_ticks  # both ends of the inclusive range happen


def test_robot_failure_frequency_matches_its_probability():
    model = FaultModel(FaultProfile(robot_failure_prob=0.5, robot_failure_tick_range=(0, 5)), 4)
    rng = np.random.default_rng(10)
    fails = sum(model.reset(rng).failed_robot is not None for _ in range(2000))
    assert abs(fails / 2000 - 0.5) < 0.05


def test_dead_robot_sends_and_receives_nothing():
    n = 5
    model = FaultModel(FaultProfile(robot_failure_prob=1.0, robot_failure_tick_range=(4, 4)), n)
    rng = np.random.default_rng(11)
    robot = model.reset(rng).failed_robot
    positions = np.zeros((n, 2))
    delivered, _ = model.deliveries(positions, 3, rng)
    assert np.array_equal(delivered, ~np.eye(n, dtype=bool))
    delivered, latency = model.deliveries(positions, 4, rng)
    assert not delivered[:, robot].any() and not delivered[robot, :].any()
    others = np.delete(np.delete(delivered, robot, axis=0), robot, axis=1)
    assert np.array_equal(others, ~np.eye(n - 1, dtype=bool))
    assert not latency[:, robot].any()


# ---- messages ----------------------------------------------------------------------------------


def test_message_loss_rate_matches_its_probability():
    n, ticks, prob = 20, 500, 0.3
    model = FaultModel(FaultProfile(message_loss_prob=prob), n)
    rng = np.random.default_rng(12)
    model.reset(rng)
    positions = np.zeros((n, 2))
    delivered = sum(int(model.deliveries(positions, t, rng)[0].sum()) for t in range(ticks))
    sent = n * (n - 1) * ticks  # binomial std of the rate ~ 0.001
    assert abs(1.0 - delivered / sent - prob) < 0.005


def test_range_cut_off_is_exact():
    model = FaultModel(FaultProfile(message_range_m=1.5), 4)
    rng = np.random.default_rng(13)
    model.reset(rng)
    positions = np.array([[0.0, 0.0], [1.5, 0.0], [1.5, 1.5 + 1e-9], [-1.5, 0.0]])
    delivered, _ = model.deliveries(positions, 0, rng)
    expected = np.array([
        [False, True, False, True],   # 0 hears 1 (exactly 1.5 m) and 3 (1.5 m)
        [True, False, False, False],  # 1 is 1.5 m + 1 nm from 2, 3 m from 3
        [False, False, False, False],
        [True, False, False, False],
    ])
    assert np.array_equal(delivered, expected)
    assert np.array_equal(delivered, delivered.T)


def test_latency_is_base_plus_uniform_jitter_and_zero_where_not_delivered():
    n, ticks = 10, 300
    model = FaultModel(FaultProfile(message_latency_ticks=1, message_latency_jitter_ticks=2,
                                    message_loss_prob=0.2), n)
    assert model.profile.max_latency_ticks == 3
    rng = np.random.default_rng(14)
    model.reset(rng)
    counts = np.zeros(4)
    for tick in range(ticks):
        delivered, latency = model.deliveries(np.zeros((n, 2)), tick, rng)
        assert not latency[~delivered].any()
        counts += np.bincount(latency[delivered], minlength=4)
    assert counts[0] == 0
    shares = counts[1:] / counts[1:].sum()
    assert np.allclose(shares, 1 / 3, atol=0.02)


def test_constant_latency_draws_nothing():
    model = FaultModel(FaultProfile(message_latency_ticks=2), 3)
    rng = np.random.default_rng(15)
    model.reset(rng)
    before = _state(rng)
    delivered, latency = model.deliveries(np.zeros((3, 2)), 0, rng)
    assert _state(rng) == before
    assert (latency[delivered] == 2).all()


# ---- misuse ------------------------------------------------------------------------------------


def test_using_the_model_before_reset_is_an_error():
    model = FaultModel(load_fault_profile("mild"), 3)
    with pytest.raises(SimulationError, match="reset"):
        model.robot_alive(0)


def test_wrong_shapes_are_contract_errors():
    model = FaultModel(load_fault_profile("mild"), 3)
    rng = np.random.default_rng(16)
    model.reset(rng)
    with pytest.raises(ContractError, match=r"\(3, 8\)"):
        model.apply_to_readings(np.zeros((3, 7)), 0, rng)
    with pytest.raises(ContractError, match=r"\(3, 2\)"):
        model.deliveries(np.zeros((2, 2)), 0, rng)
    with pytest.raises(ConfigError, match="n_robots"):
        FaultModel(load_fault_profile("mild"), 0)


def test_episode_summary_is_json():
    model = FaultModel(FaultProfile(sensor_failure_prob=0.5, sensor_failure_stuck_fraction=0.5,
                                    robot_failure_prob=1.0, robot_failure_tick_range=(2, 2)), 3)
    summary = model.reset(np.random.default_rng(17)).to_dict()
    decoded = json.loads(json.dumps(summary, allow_nan=False))
    assert decoded["failure_tick"] == 2 and 0 <= decoded["failed_robot"] < 3
    assert len(decoded["dead_sensors"]) + len(decoded["stuck_sensors"]) == int(
        model.episode.failed_sensors.sum()
    )


def test_importing_the_fault_models_does_not_import_pybullet():
    code = "import sys, sim_bridge.world.faults; sys.exit('pybullet' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0

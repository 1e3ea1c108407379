"""The experts' labels on hand-checked configurations, and how --expert refuses bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from runtime.contract import CONTRACT_V1, Action
from runtime.errors import ConfigError, UnknownNameError
from runtime.rules import load_rule
from training.cli import train_main
from training.experts import GlobalExpert, RuleExpert, global_targets, load_expert
from sim_bridge.world.tasks import get_task

NO_READINGS = np.zeros((1, CONTRACT_V1.n_sensors))


def _actions(task: str, poses: list[tuple[float, float, float]]) -> np.ndarray:
    poses_arr = np.array(poses, dtype=np.float64)
    return GlobalExpert(task).actions_for(poses_arr, np.zeros((len(poses), CONTRACT_V1.n_sensors)))


# ---- dispersion: two robots too close move apart; at the distance, they hold -------------------------
def test_dispersion_expert_moves_two_close_robots_apart():
    # 0.1 m apart, each facing away from the other: both drive forward (away)
    assert _actions("dispersion", [(0.0, 0.0, math.pi), (0.1, 0.0, 0.0)]).tolist() == [Action.FORWARD] * 2
    # facing each other: both back off
    assert _actions("dispersion", [(0.0, 0.0, 0.0), (0.1, 0.0, math.pi)]).tolist() == [Action.BACKWARD] * 2
    # target 0.35 m from the other, on the line through me
    plan = global_targets(get_task("dispersion"), np.array([[0.0, 0.0], [0.1, 0.0]]))
    np.testing.assert_allclose(plan.target, [[-0.25, 0.0], [0.35, 0.0]], atol=1e-12)


def test_dispersion_expert_holds_at_the_task_distance_and_turns_toward_a_far_target():
    assert _actions("dispersion", [(0.0, 0.0, 0.3), (0.35, 0.0, 1.0)]).tolist() == [Action.STOP] * 2
    # 0.9 m apart, robot 0 facing +y (its target is ahead-right, 90 degrees off): it turns clockwise
    acts = _actions("dispersion", [(0.0, 0.0, math.pi / 2 - 0.3), (0.9, 0.0, 0.0)])
    assert acts[0] == Action.ROTATE_CW


def test_dispersion_expert_prefers_the_point_that_lowers_the_global_discrepancy():
    # robots 0 and 1 sit 0.35 m apart (done); robot 2 is alone 1 m beyond robot 1.  Robot 2 goes
    # 0.35 m from robot 1 (its nearest): the global D_T is then 0.  Robots 0 and 1 hold.
    pos = np.array([[0.0, 0.0], [0.35, 0.0], [1.35, 0.0]])
    plan = global_targets(get_task("dispersion"), pos)
    assert plan.stop.tolist() == [True, True, False]
    np.testing.assert_allclose(plan.target[2], [0.70, 0.0], atol=1e-12)


# ---- square lattice: a 4-robot square with one robot off its slot ----------------------------------
def test_square_lattice_expert_steers_the_displaced_robot_to_its_slot():
    l = get_task("square_lattice").params.side_m
    square = [(0.0, 0.0), (l, 0.0), (0.0, l), (l + 0.10, l)]  # robot 3 is 10 cm right of its corner
    pos = np.array(square)
    plan = global_targets(get_task("square_lattice"), pos)
    # the robust fit keeps the three robots in place on their slots; robot 3's is its corner
    np.testing.assert_allclose(plan.target, [(0.0, 0.0), (l, 0.0), (0.0, l), (l, l)], atol=2e-3)
    facing_slot = [(x, y, math.pi) for x, y in square]  # everyone faces -x: robot 3 drives forward to it
    assert _actions("square_lattice", facing_slot)[3] == Action.FORWARD
    facing_away = [(x, y, 0.0) for x, y in square]
    assert _actions("square_lattice", facing_away)[3] == Action.BACKWARD


def test_square_lattice_expert_holds_a_perfect_lattice():
    l = get_task("square_lattice").params.side_m
    poses = [(c * l, r * l, 0.7) for r in range(2) for c in range(3)]
    assert _actions("square_lattice", poses).tolist() == [Action.STOP] * 6


# ---- chain: robots in a line, the last one too far out --------------------------------------------
def test_chain_expert_pulls_the_far_end_in_and_holds_a_straight_chain():
    pos = np.array([[0.0, 0.0], [0.28, 0.0], [0.70, 0.0]])
    plan = global_targets(get_task("chain"), pos)
    # the two robots already l apart keep their places (within 3 mm); the far one comes to 0.56 m
    np.testing.assert_allclose(plan.target, [(0.0, 0.0), (0.28, 0.0), (0.56, 0.0)], atol=3e-3)
    assert _actions("chain", [(0.0, 0.0, 0.0), (0.28, 0.0, 0.0), (0.70, 0.0, math.pi)])[2] == Action.FORWARD
    straight = [(k * 0.28, 0.0, 0.2) for k in range(4)]
    assert _actions("chain", straight).tolist() == [Action.STOP] * 4


# ---- aggregation: a straggler drives to the cluster --------------------------------------------------
def test_aggregation_expert_brings_a_straggler_to_the_cluster():
    cluster = [(0.0, 0.0, 0.0), (0.08, 0.0, 0.0), (0.0, 0.08, 0.0)]
    assert _actions("aggregation", cluster + [(1.0, 0.0, math.pi)])[3] == Action.FORWARD
    assert _actions("aggregation", cluster + [(1.0, 0.0, 0.0)])[3] == Action.BACKWARD


# ---- the rule as an expert, and the names ------------------------------------------------------------
def test_rule_expert_is_the_rule_on_the_students_own_window():
    rng = np.random.default_rng(0)
    windows = rng.random((6, *CONTRACT_V1.window_shape)).astype(np.float32)
    expert = load_expert("rule", "chain")
    assert isinstance(expert, RuleExpert) and expert.name == "rule:chain"
    np.testing.assert_array_equal(expert.actions(None, windows), load_rule("rule:chain").act_batch(windows))


def test_unknown_expert_and_another_tasks_expert_are_refused_with_the_valid_names():
    with pytest.raises(UnknownNameError, match="unknown expert 'oracle'; valid: global, rule, global:dispersion, rule:dispersion"):
        load_expert("oracle", "dispersion")
    with pytest.raises(ConfigError, match="is the chain rule; this run trains 'dispersion'"):
        load_expert("rule:chain", "dispersion")
    with pytest.raises(ConfigError, match="is the chain expert"):
        load_expert("global:chain", "dispersion")


@pytest.mark.parametrize("argv, message", [
    (["--task", "dispersion", "--preset", "tiny", "--expert", "oracle"], "unknown expert 'oracle'; valid: global, rule"),
    (["--task", "dispersion", "--preset", "tiny", "--expert", "rule:chain"], "is the chain rule"),
    (["--task", "dispersion", "--preset", "tiny", "--expert", "global", "--workers", "1"], "one process only"),
])
def test_swarm_train_refuses_a_bad_expert_in_one_line(argv, message, tmp_path, capsys):
    assert train_main([*argv, "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("swarm-train: error: ") and message in err
    assert not (tmp_path / "run").exists()  # nothing written


IMITATION_ONLY = """\
task = "dispersion"
[learner]
optimizer = "adam"
batch_size = 16
[replay]
capacity = 2000
[expert]
name = "global"
dagger_episodes = 2
dagger_steps = 12
"""


def test_expert_flag_with_a_config_that_has_no_rl_stage_is_refused(tmp_path, capsys):
    config = tmp_path / "imitation.toml"
    config.write_text(IMITATION_ONLY)
    assert train_main(["--config", str(config), "--expert", "global", "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "has no RL stage" in err


TINY_EXPERT = IMITATION_ONLY.replace('task = "dispersion"\n', '''task = "dispersion"
[[stages]]
robots = 3
episodes = 1
steps_per_episode = 12
initial_temperature = 0.5
learning_rate = 1e-3
''') + "dagger_robots = [3, 4]\nrl_margin_weight = 0.5\n"


def test_an_expert_seeded_run_is_reproducible_per_seed_and_records_its_phases(tmp_path, capsys):
    config = tmp_path / "expert.toml"
    config.write_text(TINY_EXPERT)
    weights = []
    for name in ("a", "b"):
        assert train_main(["--config", str(config), "--out", str(tmp_path / name), "--quiet"]) == 0
        model = torch.load(tmp_path / name / "model.pt", weights_only=True)
        weights.append(model["weights"])
        assert model["episodes_done"] == 3 and not model["partial"]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    rows = (tmp_path / "a" / "metrics.csv").read_text().splitlines()[1:]
    assert [r.split(",")[:3] for r in rows] == [["0", "1", "3"], ["0", "2", "4"], ["1", "1", "3"]]


@pytest.mark.parametrize("task", ["dispersion", "chain"])
def test_the_expert_presets_load_with_an_expert_of_their_task(task):
    from training.config import load_preset

    config = load_preset("expert", task)
    assert config.expert is not None and config.expert.dagger_episodes > 0 and config.stages
    assert load_expert(config.expert.name, task).task == task

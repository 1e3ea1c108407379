"""The tail tool: tail robots picked and classified from hand-built trajectories; a recorded grid equals the evaluation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action
from training.evaluate import GridConfig, evaluate_grid
from training.tail import (
    SPIN_MIN_TURN_RAD,
    STILL_PATH_M,
    TAIL_WINDOW_TICKS,
    classify_robot,
    main,
    run_tail,
    tail_robots,
)


def _still(ticks: int = TAIL_WINDOW_TICKS, xy=(0.0, 0.0), theta=0.0) -> np.ndarray:
    return np.tile([xy[0], xy[1], theta], (ticks + 1, 1)).astype(float)


def test_each_motion_class_is_what_its_definition_says():
    still = _still()
    assert classify_robot(still, False, runaway=False, split=False)[0] == "stopped"
    creep = still.copy()
    creep[:, 0] = np.linspace(0.0, 0.5 * STILL_PATH_M, creep.shape[0])
    assert classify_robot(creep, False, runaway=False, split=False)[0] == "stopped"
    spin = still.copy()
    spin[:, 2] = np.linspace(0.0, 2.0 * SPIN_MIN_TURN_RAD, spin.shape[0])  # one way, on the spot
    assert classify_robot(spin, False, runaway=False, split=False)[0] == "spinning"
    dither = still.copy()
    dither[:, 2] = np.where(np.arange(dither.shape[0]) % 2, 0.3, 0.0)  # cw, ccw, cw, ...: turns a lot, nets nothing
    assert classify_robot(dither, False, runaway=False, split=False)[0] == "oscillating"
    shuttle = still.copy()
    shuttle[:, 0] = np.where(np.arange(shuttle.shape[0]) % 2, 0.008, 0.0)  # forward, backward, ...
    assert classify_robot(shuttle, False, runaway=False, split=False)[0] == "oscillating"
    arrive = still.copy()
    arrive[:, 0] = np.minimum(np.arange(arrive.shape[0]) * 0.008, 0.08)  # drove 8 cm, then held still for 15 ticks
    assert classify_robot(arrive, False, runaway=False, split=False)[0] == "stopped"
    drive = still.copy()
    drive[:, 0] = np.linspace(0.0, 0.2, drive.shape[0])  # still on its way
    assert classify_robot(drive, False, runaway=False, split=False)[0] == "moving"
    # the trajectory-level classes come first, in their order
    assert classify_robot(drive, True, runaway=False, split=False)[0] == "collision"
    assert classify_robot(drive, True, runaway=False, split=True)[0] == "split"
    assert classify_robot(drive, True, runaway=True, split=True)[0] == "runaway"


def _arrays(final_xy: np.ndarray, start_xy: np.ndarray, discrepancy: np.ndarray, ticks: int = 30) -> dict:
    """A recording that holds still at ``start_xy`` and jumps to ``final_xy`` at the last tick."""
    n = final_xy.shape[0]
    poses = np.zeros((ticks + 1, n, 3))
    poses[:, :, :2] = start_xy
    poses[-1, :, :2] = final_xy
    disc = np.tile(discrepancy, (ticks + 1, 1)).astype(float)
    windows = np.zeros((ticks, n, *CONTRACT_V1.window_shape), dtype=np.float32)
    slices = CONTRACT_V1.feature_slices()
    for j in range(CONTRACT_V1.n_neighbours):  # nobody heard: the contract's absent encoding
        windows[..., slices[f"neighbour{j + 1}_distance"].start] = CONTRACT_V1.absent_neighbour_distance
        windows[..., slices[f"neighbour{j + 1}_bearing"].start] = CONTRACT_V1.absent_neighbour_bearing
    return {"poses": poses, "discrepancy": disc, "windows": windows, "chosen": np.zeros((ticks, n), dtype=np.int64),
            "executed": np.zeros((ticks, n), dtype=np.int64), "alive": np.ones(n, dtype=bool)}


def test_tail_robots_are_the_runaways_and_the_robots_far_above_the_median():
    # four robots at the task's spacing, one 0.9 m out (D_i 3000 (0.9-0.35)^2 = 907), one 3 m out
    xy = np.array([[0.0, 0.0], [0.35, 0.0], [0.0, 0.35], [0.35, 0.35], [1.25, 0.35], [-3.0, 0.0]])
    disc = np.array([0.1, 0.1, 0.1, 0.1, 907.5, 20000.0])
    start = xy.copy()
    start[5] = [-0.35, 0.0]
    robots = tail_robots("dispersion", _arrays(xy, start, disc), CONTRACT_V1, policy="policy", faults="none",
                         guarded=False, run_seed=1, test=0)
    assert [(t.robot, t.failure) for t in robots] == [(4, "stopped"), (5, "runaway")]
    assert robots[0].final_nearest_m == pytest.approx(0.9)
    assert robots[0].window_nearest_m is None  # the hand-built windows hear nobody
    # a failed robot is never a tail robot
    arrays = _arrays(xy, start, disc)
    arrays["alive"][4] = False
    assert [t.robot for t in tail_robots("dispersion", arrays, CONTRACT_V1, policy="p", faults="none", guarded=False,
                                          run_seed=1, test=0)] == [5]


def test_a_group_away_from_the_largest_one_is_a_split():
    # aggregation: five packed robots, two packed robots 1.5 m away (both far above the median's D_i)
    xy = np.array([[0.0, 0.0], [0.08, 0.0], [0.0, 0.08], [0.08, 0.08], [0.04, 0.16], [1.5, 0.0], [1.58, 0.0]])
    disc = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 70.0, 70.0])
    robots = tail_robots("aggregation", _arrays(xy, xy, disc), CONTRACT_V1, policy="p", faults="none", guarded=False,
                         run_seed=1, test=0)
    assert [(t.robot, t.failure) for t in robots] == [(5, "split"), (6, "split")]


def test_the_rule_counterfactual_reads_the_same_window():
    # robot 2 hears its nearest 0.9 m dead ahead: rule:dispersion drives forward, a held stop does not
    xy = np.array([[0.0, 0.0], [0.35, 0.0], [1.25, 0.0]])
    arrays = _arrays(xy, xy, np.array([0.0, 0.0, 907.5]))
    slices = CONTRACT_V1.feature_slices()
    arrays["windows"][:, 2, :, slices["neighbour1_distance"].start] = 0.9 / CONTRACT_V1.distance_scale_m
    arrays["windows"][:, 2, :, slices["neighbour1_bearing"].start] = 0.0
    (robot,) = tail_robots("dispersion", arrays, CONTRACT_V1, policy="p", faults="none", guarded=False, run_seed=1, test=0)
    assert robot.robot == 2 and robot.window_nearest_m == pytest.approx(0.9, abs=1e-6)
    assert robot.rule_final_action == Action.FORWARD and robot.rule_moves_fraction == 1.0
    assert robot.final_action == Action.STOP and robot.chosen_last == {"stop": TAIL_WINDOW_TICKS}


def test_the_recorded_grid_gives_the_evaluations_figures(tmp_path):
    grid = GridConfig(task="dispersion", seeds=(3,), robots=(3, 4), tests=1, max_steps=80)
    specs = {"policy": "runtime/models/dispersion.onnx", "rule": "rule:dispersion"}
    plain = evaluate_grid(specs, grid)
    recorded, robots = run_tail(specs, grid)
    assert [r.final_discrepancy_per_robot for r in recorded] == [r.final_discrepancy_per_robot for r in plain]
    assert [r.steps_to_end for r in recorded] == [r.steps_to_end for r in plain]
    assert all(t.policy in specs and not math.isnan(t.final_discrepancy) for t in robots)


def test_the_command_prints_the_table_and_writes_the_worst_tests(tmp_path, capsys):
    assert main(["--model", "runtime/models/chain.onnx", "--seeds", "5", "--robots", "3", "--tests", "2",
                 "--worst", "1", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "failure classes: chain" in out and "rule:chain" in out
    data = json.loads((tmp_path / "chain.tail.json").read_text())
    assert {row["policy"] for row in data["table"]} == {"policy", "rule"}
    assert sum(row["tests"] for row in data["table"]) == 4
    worst = data["worst_tests"]
    assert len(worst) == 2  # one per cell: policy and rule at n = 3
    record = json.loads((tmp_path / "worst" / f"{worst[0]}.json").read_text())
    with np.load(tmp_path / "worst" / f"{worst[0]}.npz") as arrays:
        T = arrays["chosen"].shape[0]
        assert arrays["poses"].shape == (T + 1, 3, 3) and arrays["windows"].shape == (T, 3, *CONTRACT_V1.window_shape)
        assert arrays["rule_actions"].shape == (T, 3)
        if record["label"] == "policy":
            assert arrays["scores"].shape == (T, 3, CONTRACT_V1.n_actions)
    for robot in record["tail_robots"]:
        assert len(robot["trajectory"]) == T + 1 and len(robot["chosen"]) == T


def test_swarm_eval_tail_prints_the_eval_table_and_the_failure_classes(tmp_path, capsys):
    from training.cli import eval_main

    assert eval_main(["--model", "rule:dispersion", "--seed", "2", "--robots", "3", "--tests", "1", "--max-steps", "60",
                      "--tail", str(tmp_path / "tail"), "--tail-worst", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "swarm-eval: dispersion" in out and "failure classes: dispersion" in out
    data = json.loads((tmp_path / "tail" / "dispersion.tail.json").read_text())
    assert data["table"][0]["tests"] == 1 and len(data["worst_tests"]) == 1


def test_a_tail_robot_that_sees_what_a_well_placed_robot_sees_has_a_twin():
    from training.tail import TWIN_DISTANCE, add_twin_distances, well_placed_blocks

    xy = np.array([[0.0, 0.0], [0.35, 0.0], [1.25, 0.0]])
    arrays = _arrays(xy, xy, np.array([0.0, 0.0, 907.5]))
    slices = CONTRACT_V1.feature_slices()
    d = slices["neighbour1_distance"].start
    arrays["windows"][-1, :, -1, d] = 0.175  # everybody's final window: the nearest 0.35 m away
    robots = tail_robots("dispersion", arrays, CONTRACT_V1, policy="p", faults="none", guarded=False, run_seed=1, test=0)
    good = well_placed_blocks("dispersion", arrays, CONTRACT_V1, robots)
    assert good.shape[0] == 2  # robots 0 and 1; the tail robot is not its own twin
    add_twin_distances(robots, good, CONTRACT_V1)
    assert robots[0].twin_distance == 0.0 < TWIN_DISTANCE
    arrays["windows"][-1, 2, -1, d] = 0.45  # the tail robot hears its nearest at 0.9 m: no twin
    robots = tail_robots("dispersion", arrays, CONTRACT_V1, policy="p", faults="none", guarded=False, run_seed=1, test=0)
    add_twin_distances(robots, good, CONTRACT_V1)
    assert robots[0].twin_distance == pytest.approx(0.275, abs=1e-6)


def test_in_aggregation_a_robot_that_stopped_short_of_the_cluster_is_a_tail_robot_whatever_its_saturated_d_i():
    from training.tail import AGGREGATION_TAIL_NEAREST_M

    # four touching robots and one 0.25 m from its nearest: every D_i alike (the density measure saturates)
    xy = np.array([[0.0, 0.0], [0.08, 0.0], [0.0, 0.08], [0.08, 0.08], [0.33, 0.08]])
    robots = tail_robots("aggregation", _arrays(xy, xy, np.full(5, 72.8)), CONTRACT_V1, policy="p", faults="none",
                         guarded=False, run_seed=1, test=0)
    assert 0.25 > AGGREGATION_TAIL_NEAREST_M
    assert [(t.robot, t.failure) for t in robots] == [(4, "stopped")]


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--model", "rule:chain", "--out", "x", "--guard", "maybe"], "--guard must be off, on, fallback, both, all"),
        (["--model", "rule:chain", "--out", "x", "--worst", "-1"], "--worst must be >= 0"),
        (["--model", "no-such.onnx", "--out", "x"], "does not exist"),
        (["--model", "rule:chain"], "the following arguments are required: --out"),
    ],
)
def test_bad_tail_input_is_one_line_exit_2(argv, says, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("python -m training.tail: error: ") and says in err

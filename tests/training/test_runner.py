"""swarm-train: smoke runs per task, resume, outputs, bad input."""

from __future__ import annotations

import csv
import json
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.errors import ConfigError, UnknownNameError
from training.cli import train_main
from training.config import (
    ReplayConfig,
    RunnerConfig,
    StageConfig,
    TrainConfig,
    config_from_mapping,
    config_to_dict,
    load_preset,
    preset_names,
)
from training.algorithm import DQNConfig
from training.runner import METRIC_FIELDS, Trainer, reward_task
from sim_bridge.world.tasks import get_task

TASK_SIZES = {"dispersion": (2, 3), "square_lattice": (4, 6), "aggregation": (2, 3), "chain": (3, 4)}


def tiny_config(task: str = "dispersion", *, episodes: int = 2, steps: int = 12, checkpoint_every: int = 1) -> TrainConfig:
    small, big = TASK_SIZES[task]
    return TrainConfig(
        task=task,
        seed=3,
        stages=(
            StageConfig(robots=small, episodes=episodes, steps_per_episode=steps, initial_temperature=2.0, learning_rate=1e-3),
            StageConfig(robots=big, episodes=episodes, steps_per_episode=steps, initial_temperature=1.0, learning_rate=5e-4),
        ),
        learner=DQNConfig(batch_size=16, optimizer="adam"),
        replay=ReplayConfig(capacity=2000),
        runner=RunnerConfig(checkpoint_every_episodes=checkpoint_every, end_on_collision=False),
    )


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TASK_SIZES))
def test_smoke_run_writes_metrics_model_and_plot(task, tmp_path):
    out = tmp_path / task
    trainer = Trainer(tiny_config(task), out)
    model_path = trainer.run()
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows) == 4 and list(rows[0]) == list(METRIC_FIELDS)
    assert [int(r["stage"]) for r in rows] == [1, 1, 2, 2]
    assert all(r["end_reason"] in ("completed", "diverged", "collision", "step_limit") for r in rows)
    state = torch.load(model_path, weights_only=True)
    assert state["task"] == task and state["kind"] == "swarm-model"
    assert "lstm.weight_ih_l0" in "".join(state["weights"])
    assert (out / "training.png").stat().st_size > 10_000


def test_stage_starts_from_previous_target_and_keeps_the_replay(tmp_path):
    trainer = Trainer(tiny_config(episodes=2), tmp_path / "run")
    trainer.run(max_episodes=2)  # end of stage 1
    stored = len(trainer.replay)
    target = {k: v.clone() for k, v in trainer.algo.target.state_dict().items()}
    trainer._begin_stage(1)
    for k, v in trainer.algo.online.state_dict().items():
        assert torch.equal(v, target[k])
    assert len(trainer.replay) == stored > 0
    assert trainer.algo.learning_rate == 5e-4


def _rows_without_wall(path: Path) -> list[dict]:
    rows = list(csv.DictReader(path.open()))
    for r in rows:
        r.pop("wall_s")
    return rows


@pytest.mark.slow
def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    full = Trainer(tiny_config(episodes=3), tmp_path / "full")
    full.run()
    part = Trainer(tiny_config(episodes=3), tmp_path / "part")
    assert part.run(max_episodes=2) is None  # stops after a checkpoint
    resumed = Trainer(tiny_config(episodes=3), tmp_path / "part", resume=True)
    assert resumed.next_episode == 2
    resumed.run()
    assert _rows_without_wall(tmp_path / "full" / "metrics.csv") == _rows_without_wall(tmp_path / "part" / "metrics.csv")
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=True)["weights"]
    b = torch.load(tmp_path / "part" / "model.pt", weights_only=True)["weights"]
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_resume_after_kill_9_loses_at_most_the_episode_in_flight(tmp_path):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        "\n".join(
            [
                'task = "dispersion"', "seed = 1",
                "[[stages]]", "robots = 3", "episodes = 40", "steps_per_episode = 30",
                "initial_temperature = 1.0", "learning_rate = 0.001",
                "[learner]", "batch_size = 32", 'optimizer = "adam"',
                "[replay]", "capacity = 20000",
                "[runner]", "checkpoint_every_episodes = 1",
            ]
        )
    )
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "training.cli", "--config", str(cfg), "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if (out / "metrics.csv").exists() and len((out / "metrics.csv").read_text().splitlines()) >= 4:
                break
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    done_before = len((out / "metrics.csv").read_text().splitlines()) - 1
    resumed = Trainer(config_from_mapping(__import__("tomllib").loads(cfg.read_text())), out, resume=True)
    assert resumed.next_episode >= done_before >= 3  # the checkpoint is at most one episode behind
    assert resumed.run(max_episodes=1) is None
    assert len(resumed.metrics) == resumed.next_episode


def test_output_folder_holding_a_run_is_refused_without_resume_or_force(tmp_path):
    out = tmp_path / "run"
    Trainer(tiny_config(episodes=1), out).run(max_episodes=1)
    with pytest.raises(ConfigError, match="already holds a training run.*--resume.*--force"):
        Trainer(tiny_config(episodes=1), out)
    Trainer(tiny_config(episodes=1), out, force=True)  # allowed


def test_resume_of_another_task_is_refused(tmp_path):
    out = tmp_path / "run"
    Trainer(tiny_config("dispersion", episodes=1), out).run(max_episodes=1)
    with pytest.raises(ConfigError, match="holds a 'dispersion' run, not 'chain'"):
        Trainer(tiny_config("chain", episodes=1), out, resume=True)


@pytest.mark.parametrize("damage", ["truncated", "empty", "missing"])
def test_resume_with_a_damaged_replay_file_is_one_line_and_exit_2(tmp_path, capsys, damage):
    out = tmp_path / "run"
    Trainer(tiny_config(episodes=2), out).run(max_episodes=1)
    (replay,) = out.glob("replay-*.npz")
    if damage == "missing":
        replay.unlink()
    else:
        replay.write_bytes(replay.read_bytes()[: replay.stat().st_size // 2] if damage == "truncated" else b"")
    with pytest.raises(ConfigError, match=f"--resume: .*{replay.name}"):
        Trainer(tiny_config(episodes=2), out, resume=True)
    code = train_main(["--task", "dispersion", "--out", str(out), "--resume", "--quiet"])
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert code == 2 and len(err) == 1 and err[0].startswith("swarm-train: error: --resume: ") and replay.name in err[0]


def test_presets_exist_for_every_task_and_load():
    assert set(preset_names()) >= {"paper", "fast"}
    for preset in ("paper", "fast"):
        for task in TASK_SIZES:
            cfg = load_preset(preset, task)
            assert cfg.task == task and cfg.stages
    raw = load_preset("paper-raw", "dispersion")  # the thesis' recipe as printed
    assert [(s.robots, s.episodes, s.steps_per_episode) for s in raw.stages] == [(3, 100, 200), (5, 70, 300), (7, 50, 400)]
    assert raw.learner.batch_size == 2000 and raw.learner.optimizer == "sgd" and raw.learner.target_copy_steps == 20
    assert not raw.learner.step_per_action and raw.replay.capacity == 500_000
    assert load_preset("paper-raw", "chain").stages[2].learning_rate == 8e-4  # the table's 8e-3, read as a typo


def test_config_round_trips_through_a_mapping():
    cfg = load_preset("fast", "chain")
    again = config_from_mapping(config_to_dict(cfg), preset="fast")
    assert again == cfg


def test_bad_presets_tasks_and_keys_are_named():
    with pytest.raises(UnknownNameError, match="valid presets: .*fast.*paper"):
        load_preset("quick", "dispersion")
    with pytest.raises(UnknownNameError, match="valid tasks: aggregation, chain, dispersion, square_lattice"):
        load_preset("fast", "flocking")
    data = config_to_dict(load_preset("fast", "dispersion"))
    data["learner"]["batch_sise"] = 10
    with pytest.raises(ConfigError, match="'batch_sise'.*did you mean 'batch_size'"):
        config_from_mapping(data)
    data = config_to_dict(load_preset("fast", "dispersion"))
    data["stages"][0]["robot"] = 3
    with pytest.raises(ConfigError, match="'robot'.*'robots'"):
        config_from_mapping(data)


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    assert train_main(["--task", "flocking", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown task 'flocking'" in err[0]
    assert train_main(["--task", "dispersion", "--preset", "nope", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "valid presets" in capsys.readouterr().err


def test_square_lattice_refuses_an_unusable_stage_size(tmp_path):
    cfg = dataclasses.replace(
        tiny_config("square_lattice"),
        stages=(StageConfig(robots=7, episodes=1, steps_per_episode=5, initial_temperature=1.0, learning_rate=1e-3),),
    )
    with pytest.raises(ConfigError, match="7"):
        Trainer(cfg, tmp_path / "sq")


def test_reward_task_params_reread_the_discrepancy_only_beyond_the_thesis_range():
    # aggregation with x = 100 m: every robot counts and min(x, d_max) = d_max, so moving
    # toward the swarm pays even when the farthest robot is out of the thesis' 0.5 m
    thesis = get_task("aggregation")
    wide = reward_task(thesis, {"sensing_range_m": 100.0})
    assert reward_task(thesis, {}) is None
    close = np.array([[0.0, 0.0], [0.12, 0.0], [0.0, 0.2], [0.15, 0.15]])  # all within 0.5 m
    np.testing.assert_array_equal(wide.discrepancy(close), thesis.discrepancy(close))
    spread = np.array([[0.0, 0.0], [0.3, 0.0], [1.2, 0.0]])
    toward = spread.copy()
    toward[0, 0] += 0.008  # robot 0 drives 8 mm toward the others
    gain_thesis = thesis.discrepancy(spread)[0] - thesis.discrepancy_only_moved(spread, toward)[0]
    gain_wide = wide.discrepancy(spread)[0] - wide.discrepancy_only_moved(spread, toward)[0]
    assert gain_thesis == 0.0 and gain_wide > 0.0  # flat for the thesis' x, a signal for the wide one


def test_reward_task_params_change_the_reward_not_the_episode(tmp_path):
    base = dataclasses.replace(
        tiny_config("aggregation", episodes=1, steps=30),
        stages=(StageConfig(robots=3, episodes=1, steps_per_episode=30, initial_temperature=5.0, learning_rate=1e-3),),
        runner=RunnerConfig(end_on_collision=False, min_replay_before_learning=10_000),  # no update: same actions
    )
    plain = Trainer(base, tmp_path / "plain")
    plain.run()
    wide = Trainer(dataclasses.replace(base, reward_task_params={"sensing_range_m": 100.0}), tmp_path / "wide")
    wide.run()
    rows_plain, rows_wide = _rows_without_wall(tmp_path / "plain" / "metrics.csv"), _rows_without_wall(tmp_path / "wide" / "metrics.csv")
    for key in ("mean_discrepancy_per_robot", "min_discrepancy_per_robot", "max_discrepancy_per_robot", "steps", "end_reason"):
        assert rows_plain[0][key] == rows_wide[0][key]
    n = len(plain.replay)
    assert n == len(wide.replay) == 90
    np.testing.assert_array_equal(plain.replay._action[:n], wide.replay._action[:n])
    assert not np.array_equal(plain.replay._reward[:n], wide.replay._reward[:n])
    saved = torch.load(tmp_path / "wide" / "model.pt", weights_only=True)
    assert json.loads(saved["config_json"])["reward_task_params"] == {"sensing_range_m": 100.0}


def test_unknown_reward_task_params_are_named(tmp_path):
    cfg = dataclasses.replace(tiny_config("aggregation"), reward_task_params={"sensing_range": 1.0})
    with pytest.raises(ConfigError, match="'sensing_range'.*did you mean 'sensing_range_m'"):
        Trainer(cfg, tmp_path / "x")
    with pytest.raises(ConfigError, match="reward_task_params.sensing_range_m must be a number"):
        dataclasses.replace(tiny_config("aggregation"), reward_task_params={"sensing_range_m": "far"})


def test_max_episodes_between_checkpoints_still_checkpoints_what_ran(tmp_path):
    cfg = tiny_config("dispersion", episodes=4, checkpoint_every=5)
    out = tmp_path / "run"
    assert Trainer(cfg, out).run(max_episodes=3) is None
    assert len(list(csv.DictReader((out / "metrics.csv").open()))) == 3
    resumed = Trainer(cfg, out, resume=True)
    assert (resumed.next_stage, resumed.next_episode) == (0, 3)


def test_a_stage_can_mix_start_spreads_per_episode_and_the_model_records_its_commit(tmp_path):
    base = tiny_config("dispersion", episodes=6, steps=3)
    spreads = (1.5, 8.0)
    stage = dataclasses.replace(base.stages[0], robots=4, start_spread_factors=spreads)
    trainer = Trainer(dataclasses.replace(base, stages=(stage,)), tmp_path / "run")
    starts = []
    original = trainer._env

    def spy(stage_idx, profile, spread):
        env = original(stage_idx, profile, spread)
        starts.append(spread)
        return env

    trainer._env = spy
    model = trainer.run()
    assert set(starts) == set(spreads), "both start scales were drawn"
    state = torch.load(model, weights_only=True)
    assert state["commit"] == "unknown" or len(state["commit"].removesuffix("+dirty")) == 40
    with pytest.raises(ConfigError, match="start_spread_factors must all be > 0"):
        StageConfig(robots=3, episodes=1, steps_per_episode=1, initial_temperature=1.0, learning_rate=1e-3, start_spread_factors=(0.0,))
    with pytest.raises(ConfigError, match="not both"):
        StageConfig(robots=3, episodes=1, steps_per_episode=1, initial_temperature=1.0, learning_rate=1e-3,
                    start_spread_factor=2.0, start_spread_factors=(3.0,))

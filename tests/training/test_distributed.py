"""swarm-train --workers / --ray: actors play as the runner does, the learner keeps the multi-stage
structure, the replay ratio and the checkpoint; --workers 0 is the single-process runner; bad input."""

from __future__ import annotations

import csv
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.cli_args import EXIT_REFUSED
from runtime.errors import ConfigError
from tests.support.network import free_udp_port
from tests.training.test_runner import tiny_config
from training.actors import EpisodeActor, EpisodeTicket, flat_weights
from training.algorithm import DoubleDQN
from training.cli import train_main
from training.config import RunnerConfig, StageConfig, load_preset
from training.distributed import DistributedTrainer, ReplayRatio, WorkerConfig
from training.model_io import load_model
from training.replay import Batch
from training.runner import METRIC_FIELDS, Trainer, episode_seed

ROOT = Path(__file__).resolve().parents[2]


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open()))


def _greedy_one_episode(task: str, robots: int, steps: int, **changes):
    """A one-episode run played greedily (T = 0) that never learns: the actor must play it identically."""
    base = tiny_config(task, episodes=1, steps=steps)
    stage = StageConfig(robots=robots, episodes=1, steps_per_episode=steps, initial_temperature=0.0, learning_rate=1e-3)
    runner = RunnerConfig(end_on_collision=False, min_replay_before_learning=10**6)
    return dataclasses.replace(base, stages=(stage,), runner=runner, **changes)


@pytest.mark.parametrize("task, changes", [("dispersion", {}), ("aggregation", {"reward_task_params": {"sensing_range_m": 100.0}})])
def test_an_actor_plays_an_episode_exactly_as_the_runner_does(tmp_path, task, changes):
    config = _greedy_one_episode(task, robots=3, steps=20, **changes)
    trainer = Trainer(config, tmp_path / "run")
    trainer.run()
    row = trainer.metrics[0]
    actor = EpisodeActor(config, trainer.contract, worker=1, chunk_env_steps=7)
    actor.set_weights(0, flat_weights(DoubleDQN(config.learner, seed=config.seed)))  # the runner's initial weights
    actor.assign(EpisodeTicket(stage_index=0, episode_index=0, temperature=0.0, fault_profile="none",
                               start_spread_factor=None, env_seed=episode_seed(config.seed, 0, 0), weights_version=0))
    chunks = []
    while actor.has_work:
        chunks.append(actor.play_chunk())
    actor.close()
    assert [c.env_steps for c in chunks][:2] == [7, 7] and sum(c.env_steps for c in chunks) == row.steps
    assert all(c.outcome is None for c in chunks[:-1]) and chunks[-1].outcome is not None
    n = len(trainer.replay)
    for name in ("obs", "action", "reward", "next_obs", "terminated"):
        np.testing.assert_array_equal(np.concatenate([getattr(c, name) for c in chunks]), getattr(trainer.replay, f"_{name}")[:n])
    outcome = chunks[-1].outcome
    for field in ("mean_joint_reward", "mean_discrepancy_per_robot", "min_discrepancy_per_robot", "max_discrepancy_per_robot",
                  "steps", "collisions", "end_reason"):
        assert getattr(outcome, field) == getattr(row, field), field


def test_an_actors_priorities_are_the_learners_td_errors_under_the_same_weights(tmp_path):
    config = _greedy_one_episode("dispersion", robots=4, steps=12)
    algo = DoubleDQN(config.learner, seed=5)
    actor = EpisodeActor(config, Trainer(config, tmp_path / "run").contract, worker=2, chunk_env_steps=12)
    actor.set_weights(3, flat_weights(algo))
    actor.assign(EpisodeTicket(0, 0, 1.5, "none", None, 11, weights_version=3))
    chunk = actor.play_chunk()
    actor.close()
    batch = Batch(indices=np.arange(chunk.action.size), obs=chunk.obs, action=chunk.action, reward=chunk.reward,
                  next_obs=chunk.next_obs, terminated=chunk.terminated, weights=np.ones(chunk.action.size, np.float32))
    np.testing.assert_allclose(chunk.td_errors, algo.update(batch)["td_errors"], rtol=1e-5, atol=1e-6)
    assert chunk.worker == 2 and chunk.td_errors.shape == (4 * 12,)


def test_an_actor_waits_for_the_weights_its_ticket_names(tmp_path):
    config = _greedy_one_episode("dispersion", robots=3, steps=5)
    actor = EpisodeActor(config, Trainer(config, tmp_path / "run").contract, worker=1, chunk_env_steps=8)
    actor.set_weights(1, flat_weights(DoubleDQN(config.learner, seed=0)))
    actor.assign(EpisodeTicket(0, 0, 1.0, "none", None, 3, weights_version=2))  # a new stage's weights
    assert actor.waiting_for_weights and actor.play_chunk() is None
    actor.set_weights(2, flat_weights(DoubleDQN(config.learner, seed=0)))
    assert actor.play_chunk().outcome.steps == 5
    actor.close()


def test_the_replay_ratio_rule():
    ratio = ReplayRatio(updates_per_step=2, max_lag=10)
    assert not ratio.may_update and ratio.may_ingest  # the learner never runs ahead of the data
    ratio.credit(6)  # 6 env steps earn 12 updates: more than the lag allows, so the actors wait
    assert ratio.owed == 12 and ratio.may_update and not ratio.may_ingest
    for _ in range(2):
        ratio.record_update()
    assert ratio.owed == 10 and ratio.may_ingest


def test_workers_train_every_stage_in_order_into_one_replay_at_the_presets_ratio(tmp_path):
    base = tiny_config("dispersion", episodes=3, steps=20, checkpoint_every=2)
    config = dataclasses.replace(base, runner=dataclasses.replace(base.runner, updates_per_step=2))
    workers = WorkerConfig(workers=2, chunk_env_steps=8)
    trainer = DistributedTrainer(config, tmp_path / "run", workers=workers)
    model = trainer.run()
    rows = _rows(tmp_path / "run" / "metrics.csv")
    assert list(rows[0]) == [*METRIC_FIELDS, "worker"]
    assert [(int(r["stage"]), int(r["episode"])) for r in rows] == [(1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (2, 3)]
    assert {r["worker"] for r in rows} <= {"1", "2"} and all(int(r["robots"]) == (2, 3)[int(r["stage"]) - 1] for r in rows)
    # every transition of every episode of both stages is in the one replay (no faults: every robot is live)
    env_steps = sum(int(r["steps"]) for r in rows)
    assert len(trainer.replay) == sum(int(r["steps"]) * int(r["robots"]) for r in rows) == trainer.replay._size
    assert trainer.env_steps_received == env_steps
    # two updates per env step, less those of the steps before the replay held a batch
    assert 2 * (env_steps - workers.chunk_env_steps) <= trainer.algo.learner_steps <= 2 * env_steps
    state = torch.load(model, weights_only=True)
    assert state["kind"] == "swarm-model" and (tmp_path / "run" / "training.png").exists()
    loaded = load_model(model)
    q = loaded.network(torch.zeros(3, *trainer.contract.window_shape))
    assert q.shape == (3, trainer.contract.n_actions) and torch.isfinite(q).all()


def test_a_killed_actor_is_started_again_and_its_episodes_are_played(tmp_path):
    base = tiny_config("dispersion", episodes=6, steps=25)
    config = dataclasses.replace(base, stages=base.stages[:1])
    trainer = DistributedTrainer(config, tmp_path / "run", workers=WorkerConfig(workers=2, chunk_env_steps=5))
    killed = []

    def kill_worker_1_once_it_played():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            pool = trainer._pool
            if pool is not None and trainer.env_steps_received >= 10 and 1 in pool._processes:
                os.kill(pool._processes[1].pid, signal.SIGKILL)
                killed.append(pool._processes[1].pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_worker_1_once_it_played, daemon=True)
    killer.start()
    trainer.run()
    killer.join(timeout=5)
    assert killed and trainer.restarts >= 1
    assert len(trainer.metrics) == 6 and [m.episode for m in trainer.metrics] == [1, 2, 3, 4, 5, 6]


def test_an_episode_an_actor_cannot_play_stops_the_run_as_one_process_would(tmp_path):
    base = tiny_config("dispersion", episodes=2, steps=5)
    config = dataclasses.replace(base, runner=dataclasses.replace(base.runner, fault_profiles=("no_such_profile",)))
    with pytest.raises(ConfigError, match="no_such_profile") as single:
        Trainer(config, tmp_path / "one").run()
    trainer = DistributedTrainer(config, tmp_path / "two", workers=WorkerConfig(workers=2))
    with pytest.raises(ConfigError, match=r"worker [12]: UnknownNameError: .*no_such_profile"):
        trainer.run()
    assert isinstance(single.value, ConfigError) and trainer._pool is None  # the actors are stopped


def _live_processes_in_group(pgid: int) -> list[int]:
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process groups from /proc")
def test_a_worker_run_killed_with_sigkill_leaves_no_actor_and_resumes(tmp_path):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("\n".join([
        'task = "dispersion"', "seed = 1",
        "[[stages]]", "robots = 3", "episodes = 40", "steps_per_episode = 30", "initial_temperature = 1.0", "learning_rate = 0.001",
        "[learner]", "batch_size = 32", 'optimizer = "adam"',
        "[replay]", "capacity = 20000",
        "[runner]", "checkpoint_every_episodes = 1",
    ]))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "training.cli", "--config", str(cfg), "--out", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if (out / "metrics.csv").exists() and len((out / "metrics.csv").read_text().splitlines()) >= 4:
                break
            time.sleep(0.2)
        assert len(_live_processes_in_group(proc.pid)) >= 3, "the learner and its two actors"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while _live_processes_in_group(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _live_processes_in_group(proc.pid) == [], "actors end when their learner is killed"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    done_before = len(_rows(out / "metrics.csv"))
    resumed = DistributedTrainer(load_preset_like(cfg), out, workers=WorkerConfig(workers=2), resume=True)
    # the checkpoint may be a step ahead of metrics.csv (killed between the two writes): it is the truth
    assert resumed.next_episode >= done_before >= 3
    start = resumed.next_episode
    assert resumed.run(max_episodes=2) is None
    rows = _rows(out / "metrics.csv")
    assert len(rows) == resumed.next_episode == start + 2 and rows[-1]["worker"] in ("1", "2")


def load_preset_like(path: Path):
    import tomllib

    from training.config import config_from_mapping

    return config_from_mapping(tomllib.loads(path.read_text()))


def _weights_and_rows(out: Path) -> tuple[dict, list[dict]]:
    rows = _rows(out / "metrics.csv")
    for r in rows:
        r.pop("wall_s")
    return torch.load(out / "model.pt", weights_only=True)["weights"], rows


def test_workers_0_is_the_single_process_runner_bit_for_bit(tmp_path):
    argv = ["--task", "dispersion", "--preset", "tiny", "--quiet"]
    assert train_main([*argv, "--out", str(tmp_path / "plain")]) == 0
    assert train_main([*argv, "--out", str(tmp_path / "zero"), "--workers", "0"]) == 0
    plain_weights, plain_rows = _weights_and_rows(tmp_path / "plain")
    zero_weights, zero_rows = _weights_and_rows(tmp_path / "zero")
    assert plain_rows == zero_rows and list(plain_rows[0]) == [f for f in METRIC_FIELDS if f != "wall_s"]
    assert all(torch.equal(plain_weights[k], zero_weights[k]) for k in plain_weights)
    # the same run through the API: the CLI adds nothing
    api = Trainer(load_preset("tiny", "dispersion"), tmp_path / "api")
    api.run()
    api_weights, api_rows = _weights_and_rows(tmp_path / "api")
    assert api_rows == plain_rows and all(torch.equal(plain_weights[k], api_weights[k]) for k in plain_weights)


def _one_line_refusal(capsys, argv: list[str], *words: str) -> str:
    assert train_main(argv) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("swarm-train: error: "), err
    for word in words:
        assert word in err, (word, err)
    return err


def test_bad_worker_counts_are_refused_in_one_line_and_too_many_are_warned(tmp_path, capsys):
    out = ["--task", "dispersion", "--preset", "tiny", "--out", str(tmp_path / "x")]
    _one_line_refusal(capsys, [*out, "--workers", "-1"], "--workers: must be an integer >= 0", "-1")
    _one_line_refusal(capsys, [*out, "--workers", "two"], "--workers", "'two'")
    _one_line_refusal(capsys, [*out, "--workers", "0", "--ray"], "--ray needs actors")
    assert not (tmp_path / "x").exists()
    many = (os.cpu_count() or 1) + 1
    assert train_main(["--task", "flocking", "--out", str(tmp_path / "x"), "--workers", str(many)]) == EXIT_REFUSED
    err = capsys.readouterr().err.strip().splitlines()
    assert any("WARNING" in line and f"--workers {many} is more than this machine's" in line for line in err)
    assert err[-1].startswith("swarm-train: error: unknown task 'flocking'")


def test_an_unreachable_ray_address_is_refused_within_ten_seconds(tmp_path, capsys):
    started = time.monotonic()
    _one_line_refusal(capsys, ["--task", "dispersion", "--preset", "tiny", "--out", str(tmp_path / "r"), "--quiet",
                               "--ray", f"127.0.0.1:{free_udp_port()}"], "cannot reach a Ray cluster", "ray start --head")
    assert time.monotonic() - started < 10
    assert "ray" not in sys.modules or not sys.modules["ray"].is_initialized()


def test_the_help_says_what_workers_give_up(capsys):
    with pytest.raises(SystemExit):
        train_main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--workers N" in text and "NOT bit-reproducible" in text and "--ray [ADDRESS]" in text


def test_ray_actors_on_a_local_ray_with_two_cpus_train_a_tiny_preset(tmp_path, monkeypatch, capsys):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ADDRESS", "local")  # a Ray of this test's own, never one already running here
    out = tmp_path / "ray"
    assert train_main(["--task", "dispersion", "--preset", "tiny", "--out", str(out), "--ray", "--workers", "2", "--quiet"]) == 0
    rows = _rows(out / "metrics.csv")
    assert len(rows) == load_preset("tiny", "dispersion").stages[0].episodes and {r["worker"] for r in rows} <= {"1", "2"}
    assert load_model(out / "model.pt").task == "dispersion"
    assert not sys.modules["ray"].is_initialized(), "the run shuts down the Ray it started"


@pytest.mark.parametrize("actor_priorities", [True, False])
def test_new_transitions_enter_at_the_actors_priorities_or_at_p_max(tmp_path, actor_priorities):
    config = tiny_config("dispersion", episodes=2, steps=20)
    trainer = DistributedTrainer(config, tmp_path / "run",
                                 workers=WorkerConfig(workers=1, chunk_env_steps=8, actor_priorities=actor_priorities))
    calls = []
    real_update = trainer.replay.update_priorities

    def spy(rows, td_errors):
        calls.append(len(rows))
        return real_update(rows, td_errors)

    trainer.replay.update_priorities = spy
    trainer.run()
    learner_calls = trainer.algo.learner_steps  # one re-prioritisation of each sampled batch
    if actor_priorities:
        assert len(calls) > learner_calls  # plus one per chunk received, at the actor's |delta| + xi
    else:
        assert len(calls) == learner_calls  # new transitions keep p_MAX, as one process stores them

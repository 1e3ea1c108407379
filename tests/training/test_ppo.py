"""swarm-train --algo ppo: the command line, the presets, determinism per seed, GAE, the model it writes."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.errors import ConfigError
from tests.support.ppo import tiny_ppo_config, train_tiny_ppo
from training.cli import train_main
from training.config import load_preset
from training.ppo.config import load_ppo_preset, ppo_config_from_mapping, ppo_config_to_dict
from training.ppo.learner import gae
from training.ppo.runner import PPOTrainer


PPO_TASKS = ("dispersion", "chain", "square_lattice", "aggregation")


def _weights(path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["weights"]


def test_an_unknown_algo_is_one_line_naming_the_valid_ones(tmp_path, capsys):
    code = train_main(["--algo", "sarsa", "--task", "dispersion", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["swarm-train: error: unknown --algo 'sarsa'; valid: ddqn, ppo"]
    assert not (tmp_path / "run").exists()


def test_each_loader_refuses_the_other_learners_preset_naming_the_algo(tmp_path, capsys):
    with pytest.raises(ConfigError, match="algo = 'ppo' config; train it with swarm-train --algo ppo"):
        load_preset("ppo", "dispersion")
    code = train_main(["--algo", "ppo", "--task", "dispersion", "--preset", "fast", "--out", str(tmp_path / "r")])
    assert code == 2 and "--preset fast is a DDQN preset" in capsys.readouterr().err
    code = train_main(["--algo", "ppo", "--task", "dispersion", "--workers", "2", "--out", str(tmp_path / "r")])
    assert code == 2 and "--workers and --ray are for --algo ddqn" in capsys.readouterr().err


@pytest.mark.parametrize("task", PPO_TASKS)
def test_the_ppo_presets_load_with_the_thesis_curriculum_sizes(task):
    cfg = load_ppo_preset(task)
    thesis = load_preset("paper", task)
    assert cfg.task == task and cfg.algo == "ppo"
    assert [(s.robots, s.steps_per_episode) for s in cfg.stages] == [(s.robots, s.steps_per_episode) for s in thesis.stages]
    assert ppo_config_from_mapping(ppo_config_to_dict(cfg), preset="ppo") == cfg


def test_a_misspelt_ppo_key_names_the_closest_valid_one():
    data = ppo_config_to_dict(load_ppo_preset("dispersion"))
    data["ppo"]["entropy_coeff"] = 0.1
    with pytest.raises(ConfigError, match="'entropy_coeff'.*did you mean 'entropy_coef'"):
        ppo_config_from_mapping(data)


def test_gae_matches_a_hand_computation_and_stops_at_episode_ends():
    # one swarm of one robot, 3 ticks; the episode ends after tick 1 (a new one starts at tick 2)
    rewards = np.array([1.0, 2.0, 3.0]).reshape(3, 1, 1)
    values = np.array([0.5, 1.0, 1.5]).reshape(3, 1, 1)
    ends = np.array([False, True, False]).reshape(3, 1)
    next_values = np.array([[2.0]])
    adv, ret = gae(rewards, values, ends, next_values, gamma=0.9, lam=0.5)
    d2 = 3.0 + 0.9 * 2.0 - 1.5  # the new episode bootstraps from the value after the rollout
    d1 = 2.0 - 1.0  # terminal: no bootstrap, and no credit from the next episode
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    np.testing.assert_allclose(adv.ravel(), [d0 + 0.45 * d1, d1, d2], rtol=1e-6)
    np.testing.assert_allclose(ret.ravel(), adv.ravel() + values.ravel(), rtol=1e-6)


def test_two_runs_of_one_seed_give_identical_weights_and_another_seed_does_not(tmp_path):
    a = _weights(train_tiny_ppo(tmp_path / "a", seed=5))
    b = _weights(train_tiny_ppo(tmp_path / "b", seed=5))
    c = _weights(train_tiny_ppo(tmp_path / "c", seed=6))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
    assert (tmp_path / "a" / "metrics.csv").read_text().splitlines()[0].startswith("stage,update,robots,episodes")


def test_a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one(tmp_path):
    whole = _weights(train_tiny_ppo(tmp_path / "whole", seed=2, updates=3))
    cfg = tiny_ppo_config(2, updates=3)
    assert PPOTrainer(cfg, tmp_path / "cut", force=True).run(max_episodes=2) is None  # one update of 2 swarms
    resumed = PPOTrainer(cfg, tmp_path / "cut", resume=True).run()
    again = _weights(resumed)
    assert all(torch.equal(whole[k], again[k]) for k in whole)


def test_the_model_is_a_ppo_actor_that_the_evaluation_and_onnx_export_take(tmp_path):
    from export.onnx_export import check_parity, export_onnx
    from runtime.policy import OnnxPolicy
    from training.evaluate import EvalConfig, load_policy, run_test
    from training.model_io import load_model

    path = train_tiny_ppo(tmp_path / "run", seed=1)
    model = load_model(path)
    assert (model.algo, model.outputs) == ("ppo", "logits")
    assert model.metrics_summary["algo"] == "ppo" and not model.metrics_summary["partial"]
    onnx_path = export_onnx(model, tmp_path / "ppo.onnx")
    policy = OnnxPolicy(onnx_path)
    assert (policy.algo, policy.outputs, policy.training_summary["algo"]) == ("ppo", "logits", "ppo")
    report = check_parity(model, onnx_path, rollout=600, random=400)
    assert report.ok, report.text()
    # greedy = argmax of the logits, the same in torch and ONNX over one evaluation test
    torch_policy, _ = load_policy(path)
    cfg = EvalConfig(task="dispersion", seed=3, max_steps=40)
    assert run_test(torch_policy, cfg, 3, 0, record=True).actions == run_test(policy, cfg, 3, 0, record=True).actions


def test_a_ddqn_export_carries_no_learner_keys(tmp_path):
    from runtime.policy import ALGO_KEY, OUTPUTS_KEY, OnnxPolicy
    from tests.support.policies import make_test_model

    policy = OnnxPolicy(make_test_model(tmp_path / "ddqn.onnx"))
    assert ALGO_KEY not in policy.metadata and OUTPUTS_KEY not in policy.metadata
    assert (policy.algo, policy.outputs) == ("ddqn", "q_values")


def test_the_cli_trains_a_ppo_config_file(tmp_path, capsys):
    cfg = dataclasses.replace(tiny_ppo_config(0, updates=1))
    toml = tmp_path / "tiny.toml"
    data = ppo_config_to_dict(cfg)
    lines = ['algo = "ppo"', f'task = "{data["task"]}"', f"seed = {data['seed']}"]
    for stage in data["stages"]:
        lines += ["[[stages]]", *(f"{k} = {json.dumps(v)}" for k, v in stage.items())]
    lines += ["[ppo]", f"swarms = {data['ppo']['swarms']}", f"minibatch_size = {data['ppo']['minibatch_size']}"]
    toml.write_text("\n".join(lines) + "\n")
    assert train_main(["--algo", "ppo", "--config", str(toml), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    assert "PPO updates" in capsys.readouterr().out
    assert torch.load(tmp_path / "run" / "model.pt", weights_only=True)["algo"] == "ppo"


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[2] / "training" / "presets" / "ppo" / "candidates").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_the_committed_ppo_candidates_load_with_the_thesis_curriculum_sizes(path):
    from training.ppo.config import load_ppo_config_file

    cfg = load_ppo_config_file(path)
    thesis = load_preset("paper", cfg.task)
    assert [(s.robots, s.steps_per_episode) for s in cfg.stages] == [(s.robots, s.steps_per_episode) for s in thesis.stages]


def test_the_potential_term_is_gamma_phi_next_minus_phi_and_off_by_default():
    from runtime.contract import CONTRACT_V1
    from training.ppo.swarms import SwarmSet

    before, after = {"discrepancy": np.array([9.0, 0.0])}, {"discrepancy": np.array([3.0, 0.0])}
    off = SwarmSet(tiny_ppo_config(0), CONTRACT_V1, 0, np.random.default_rng(0), None)
    assert np.all(off._shaping(before, after, terminated=False) == 0.0)
    cfg = tiny_ppo_config(0)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, potential_coef=2.0))
    on = SwarmSet(cfg, CONTRACT_V1, 0, np.random.default_rng(0), None)
    phi = lambda d: -2.0 * np.log1p(d)  # noqa: E731
    np.testing.assert_allclose(on._shaping(before, after, terminated=False), 0.9 * phi(after["discrepancy"]) - phi(before["discrepancy"]))
    # a terminal state's potential is 0, so the shaping cannot change which policy is optimal
    np.testing.assert_allclose(on._shaping(before, after, terminated=True), -phi(before["discrepancy"]))

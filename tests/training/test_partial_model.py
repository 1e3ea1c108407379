"""A run that stops early still leaves a model.pt every command takes, and says it is partial."""

from __future__ import annotations

import dataclasses

import torch

from runtime.cli_args import EXIT_INTERRUPTED
from training import runner as runner_module
from training.cli import train_main
from training.config import RunnerConfig
from training.evaluate import load_policy
from training.model_io import load_model
from training.partial import partial_note, training_summary_of
from training.runner import Trainer

from tests.training.test_runner import tiny_config


def _state(path):
    return torch.load(path, weights_only=True)


def test_max_episodes_leaves_a_partial_model_that_loads_and_says_so(tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(tiny_config(episodes=2), out)
    assert trainer.run(max_episodes=3) is None
    state = _state(out / "model.pt")
    assert (state["partial"], state["episodes_done"], state["episodes_planned"]) == (True, 3, 4)
    # the weights are the target network the run stopped with (and checkpointed)
    target = trainer.algo.target.state_dict()
    assert set(state["weights"]) == set(target) and all(torch.equal(state["weights"][k], target[k]) for k in target)
    model = load_model(out / "model.pt")
    assert model.task == "dispersion" and model.metrics_summary["partial"] is True
    policy, info = load_policy(out / "model.pt")
    note = partial_note(training_summary_of(policy), out / "model.pt")
    assert note is not None and "3 of 4 episodes" in note


def test_a_finished_run_replaces_the_partial_model_with_the_complete_one(tmp_path):
    out = tmp_path / "run"
    part = Trainer(tiny_config(episodes=2), out)
    part.run(max_episodes=1)
    assert _state(out / "model.pt")["partial"] is True
    Trainer(tiny_config(episodes=2), out, resume=True).run()
    state = _state(out / "model.pt")
    assert (state["partial"], state["episodes_done"]) == (False, 4)
    assert partial_note(load_model(out / "model.pt").metrics_summary, "m") is None


def test_models_written_before_the_partial_flag_count_as_finished():
    assert partial_note({"episodes": 170}, "models/chain.pt") is None
    assert training_summary_of(object()) == {}


def test_checkpoints_and_partial_models_draw_no_random_number(tmp_path):
    """Writing a partial model at every checkpoint leaves a seeded run's weights bit for bit unchanged."""
    often = tiny_config(episodes=2, checkpoint_every=1)
    rarely = dataclasses.replace(often, runner=dataclasses.replace(often.runner, checkpoint_every_episodes=100))
    assert isinstance(rarely.runner, RunnerConfig)
    a = _state(Trainer(often, tmp_path / "often").run())["weights"]
    b = _state(Trainer(rarely, tmp_path / "rarely").run())["weights"]
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_swarm_train_creates_missing_parent_folders(tmp_path, capsys):
    out = tmp_path / "runs" / "deeper" / "chain"
    assert train_main(["--task", "chain", "--preset", "tiny", "--out", str(out), "--max-episodes", "1", "-q"]) == 0
    stdout = capsys.readouterr().out
    assert (out / "model.pt").is_file()
    assert f"partial model: {out / 'model.pt'} (1 of 3 episodes)" in stdout


def test_ctrl_c_leaves_the_last_checkpoints_partial_model(tmp_path, capsys, monkeypatch):
    played = []
    original = runner_module.Trainer._run_episode

    def interrupted_on_the_third(self, stage_idx, episode, started):
        if len(played) == 2:
            raise KeyboardInterrupt
        played.append(episode)
        return original(self, stage_idx, episode, started)

    monkeypatch.setattr(runner_module.Trainer, "_run_episode", interrupted_on_the_third)
    out = tmp_path / "run"
    code = train_main(["--task", "chain", "--preset", "tiny", "--out", str(out), "-q"])
    err = capsys.readouterr().err
    assert code == EXIT_INTERRUPTED
    assert f"interrupted; partial model: {out / 'model.pt'} (2 of 3 episodes); continue with --resume" in err
    state = _state(out / "model.pt")
    assert (state["partial"], state["episodes_done"]) == (True, 2)
    load_model(out / "model.pt")  # usable


def test_an_interrupt_before_the_first_episode_leaves_no_model(tmp_path, capsys, monkeypatch):
    def at_once(self, stage_idx, episode, started):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner_module.Trainer, "_run_episode", at_once)
    out = tmp_path / "run"
    assert train_main(["--task", "chain", "--preset", "tiny", "--out", str(out), "-q"]) == EXIT_INTERRUPTED
    assert not (out / "model.pt").exists()
    assert "interrupted; nothing was checkpointed yet, so there is nothing to resume" in capsys.readouterr().err

"""The `paper` preset is the thesis' recipe (`paper-raw`) with exactly its documented departures."""

from __future__ import annotations

import pytest

from sim_bridge.world.tasks import task_names
from training.config import config_to_dict, load_preset

# every key in which `paper` may differ from `paper-raw`, with its value; anything else that
# differs is an undocumented departure (docs/paper_recipe.md explains each one)
PAPER_DEPARTURES = {
    ("learner", "optimizer"): "adam",  # thesis 5.6: "the optimization algorithm can be freely chosen"
    ("learner", "step_per_action"): True,  # what the thesis' code did (not a departure from the thesis)
}


def _flat(data: dict, prefix: tuple = ()) -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, prefix + (key,)))
        else:
            out[prefix + (key,)] = value
    return out


@pytest.mark.parametrize("task", sorted(task_names()))
def test_paper_differs_from_the_thesis_recipe_only_by_the_documented_departures(task: str) -> None:
    raw = _flat(config_to_dict(load_preset("paper-raw", task)))
    paper = _flat(config_to_dict(load_preset("paper", task)))
    differing = {k for k in raw.keys() | paper.keys() if raw.get(k) != paper.get(k)}
    assert differing == set(PAPER_DEPARTURES)
    assert {k: paper[k] for k in differing} == PAPER_DEPARTURES


@pytest.mark.parametrize("task", sorted(task_names()))
def test_the_thesis_recipe_keeps_the_thesis_learner(task: str) -> None:
    learner = load_preset("paper-raw", task).learner
    assert (learner.optimizer, learner.batch_size, learner.target_copy_steps, learner.gamma) == ("sgd", 2000, 20, 0.9)
    assert learner.grad_clip_norm is None and not learner.step_per_action

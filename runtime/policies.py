"""One door for policies: every ``--model`` value opens through :func:`open_policy`.

A ``--model`` is one of (:data:`MODEL_FORMS`, the one refusal text names them all):

* an ONNX file (``swarm-export``): :class:`runtime.policy.OnnxPolicy`;
* a C export folder (``swarm-export --target c99``): :class:`runtime.policy_c.CPolicy`;
* ``rule:<task>[:key=value,...]``: :class:`runtime.rules.RulePolicy`;
* a training checkpoint ``.pt`` where training is installed: ``training.model_io`` registers
  the loader (:func:`register_format`) when it is imported, so the robot's package never
  imports training;
* nothing: the policy shipped for ``task``.

Every policy answers the :class:`Policy` Protocol: ``act``, ``act_batch``, ``describe`` (what
evaluation tables and logs record of it) and ``requires`` (what must be installed to run it).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError

__all__ = ["MODEL_FORMS", "Policy", "open_policy", "register_format"]

#: what ``--model`` takes, for every command's help and refusal
MODEL_FORMS = ("an ONNX file, a C export folder (swarm-export --target c99), rule:<task>[:key=value,...], "
               "or a training checkpoint .pt (training installed)")


class Policy(Protocol):
    """What every ``--model`` opens to (see the module docstring)."""

    task: str  # the task it was made for ("" when it does not say)
    requires: tuple[str, ...]  # what must be installed to run it (packages or tools)

    def act(self, window: np.ndarray) -> int: ...  # the greedy action for one window [4, 33]

    def act_batch(self, windows: np.ndarray) -> np.ndarray: ...  # actions [B] for windows [B, 4, 33]

    def describe(self) -> dict[str, Any]: ...  # path, task, format and what else identifies it (JSON-ready)


#: file suffix -> loader(path, contract, task) for formats other packages add (``.pt``: training)
_FORMATS: dict[str, Callable[[Path, Contract, str | None], Policy]] = {}


def register_format(suffix: str, loader: Callable[[Path, Contract, str | None], Policy]) -> None:
    """Open files ending in ``suffix`` with ``loader`` (a package that is not the robot's adds its own)."""
    _FORMATS[suffix] = loader


def open_policy(spec: str | Path | None, contract: Contract = CONTRACT_V1, *, task: str | None = None,
                expected_sha256: str | None = None, swarm_key: bytes | None = None) -> Policy:
    """The policy ``spec`` names (see the module docstring); a one-line error for anything else.

    ``task``: the shipped policy's task when ``spec`` is None (a checkpoint loader may check it).
    ``expected_sha256`` and ``swarm_key``: the integrity checks of a model file or a C export
    (:mod:`runtime.model_integrity`).
    """
    from runtime.rules import is_rule_spec, load_rule, rule_names

    if is_rule_spec(spec):
        if expected_sha256 is not None:
            raise ConfigError(f"--model-sha256 pins a model file; {spec} is a rule policy, which has none")
        return load_rule(str(spec), contract)
    from runtime.policy import OnnxPolicy, shipped_model_path

    if spec is None:
        if task is None:
            raise ConfigError(f"give --task (to use the shipped policy) or --model: {MODEL_FORMS}")
        return OnnxPolicy(shipped_model_path(task), contract, expected_sha256=expected_sha256, swarm_key=swarm_key)
    path = Path(spec)
    if path.is_dir():
        from runtime.policy_c import CPolicy

        return CPolicy(path, contract, expected_sha256=expected_sha256, swarm_key=swarm_key)
    if not path.exists():
        raise ConfigError(f"--model {spec} does not exist; give {MODEL_FORMS} (rules: {', '.join(rule_names())})")
    if path.suffix in _FORMATS:
        return _FORMATS[path.suffix](path, contract, task)
    if path.suffix == ".pt":
        raise ConfigError(f"--model {spec} is a training checkpoint: it runs where training is installed "
                          "(swarm-eval); for a robot, export it first (swarm-export)")
    return OnnxPolicy(path, contract, expected_sha256=expected_sha256, swarm_key=swarm_key)  # refuses a non-ONNX

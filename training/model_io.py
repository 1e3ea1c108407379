"""Reading ``model.pt`` files written by :meth:`training.runner.Trainer.save_model`.

A model file is a plain dict of tensors, strings and ints, loadable with
``torch.load(weights_only=True)``: ``format``, ``kind`` ("swarm-model"), ``task``,
``preset``, ``seed``, ``config_json``, ``network_json``, ``contract_fingerprint``,
``contract_json``, ``weights`` (the final stage's target network) and
``metrics_summary_json``.  A PPO model (``swarm-train --algo ppo``) has the same keys, its
``weights`` being the actor's, plus ``algo`` ("ppo") and ``outputs`` ("logits"); DDQN models
have neither (read as "ddqn", "q_values").
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract, contract_diff
from runtime.errors import ConfigError, ContractError
from runtime.policies import register_format

__all__ = ["LoadedModel", "load_model", "TorchPolicy"]


@dataclass
class LoadedModel:
    path: Path
    task: str
    preset: str
    seed: int
    network: Any  # training.modules.LSTMQNetwork, eval mode
    config: dict[str, Any]
    contract: dict[str, Any]
    metrics_summary: dict[str, Any]
    raw: dict[str, Any]
    algo: str = "ddqn"  # the learner; "ppo": the network is a PPO actor
    outputs: str = "q_values"  # what its 5 outputs are ("logits" of a PPO actor); greedy = argmax either way


def load_model(path: str | Path, *, task: str | None = None, contract: Contract = CONTRACT_V1) -> LoadedModel:
    """Load and check a model.pt; every problem is a one-line ConfigError/ContractError."""
    import torch

    from training.modules import LSTMQNetwork, QNetworkConfig
    from training.runner import MODEL_FORMAT

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"model file {p} does not exist")
    if p.is_dir():
        raise ConfigError(f"{p} is a folder; give the model.pt file inside it")
    if not zipfile.is_zipfile(p):
        raise ConfigError(f"{p} is not a model checkpoint (not a torch zip archive)")
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ConfigError(f"{p} is not a readable model checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("kind") != "swarm-model":
        kind = state.get("kind") if isinstance(state, dict) else type(state).__name__
        raise ConfigError(f"{p} is not a swarm model (kind {kind!r}); give the model.pt that swarm-train wrote")
    fmt = state.get("format")
    if not isinstance(fmt, int) or fmt > MODEL_FORMAT:
        raise ConfigError(f"{p} has model format {fmt!r}; this toolkit reads formats up to {MODEL_FORMAT} (upgrade it)")
    if task is not None and state["task"] != task:
        raise ConfigError(f"{p} is a {state['task']!r} model, not {task!r}")
    if state.get("contract_fingerprint") != contract.fingerprint():
        differ = contract_diff(contract.to_dict(), json.loads(state.get("contract_json", "{}")))
        raise ContractError(f"{p} was trained with another observation contract (fields differ: {', '.join(differ)})")
    net_cfg = QNetworkConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(state["network_json"]).items()})
    network = LSTMQNetwork(net_cfg)
    network.load_state_dict(state["weights"])
    network.eval()
    return LoadedModel(
        path=p,
        task=state["task"],
        preset=state.get("preset", ""),
        seed=int(state.get("seed", 0)),
        network=network,
        config=json.loads(state["config_json"]),
        contract=json.loads(state["contract_json"]),
        metrics_summary=json.loads(state.get("metrics_summary_json", "{}")),
        raw=state,
        algo=str(state.get("algo", "ddqn")),
        outputs=str(state.get("outputs", "q_values")),
    )


class TorchPolicy:
    """Greedy policy from a loaded model (torch eager): argmax of its Q-values or logits."""

    def __init__(self, model: LoadedModel) -> None:
        self.model = model
        self.task = model.task

    def q_values(self, windows: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return self.model.network(torch.from_numpy(np.ascontiguousarray(windows, dtype=np.float32))).numpy()

    requires: tuple[str, ...] = ("torch",)

    def act(self, window: np.ndarray) -> int:
        w = np.asarray(window, dtype=np.float32)
        return int(self.act_batch(w[None] if w.ndim == 2 else w)[0])

    def act_batch(self, windows: np.ndarray) -> np.ndarray:
        return np.argmax(self.q_values(windows), axis=1).astype(np.int64)

    def describe(self) -> dict[str, Any]:
        """What a table records of this checkpoint (``runtime.policies.Policy``)."""
        m = self.model
        return {"path": str(m.path), "task": m.task, "format": "pt", "preset": m.preset, "seed": m.seed,
                "commit": m.raw.get("commit", "")}


def _open_checkpoint(path: Path, contract: Contract, task: str | None) -> TorchPolicy:
    return TorchPolicy(load_model(path, task=task, contract=contract))


register_format(".pt", _open_checkpoint)  # --model FILE.pt opens through runtime.policies wherever training is

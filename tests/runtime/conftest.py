"""Fixtures for the runtime loop and CLI tests: a small ONNX policy, links, a fake bridge.

The policy is the thesis' LSTM Q-network with fixed random weights (no training run),
exported by ``export.onnx_export.export_onnx`` with its contract metadata, so the runtime
loads it exactly as it loads a shipped model.
"""

from __future__ import annotations

import socket
import time
from collections import deque
from pathlib import Path

import pytest

from runtime.links.base import Link
from runtime.messages import Record

MODEL_SEED = 9  # a seed whose greedy actions vary and depend on the neighbour blocks


def make_policy_model(path: Path, seed: int = MODEL_SEED, task: str = "dispersion") -> Path:
    """Export a fresh LSTMQNetwork (seeded Glorot weights) as a contract-carrying ONNX policy."""
    import torch

    from export.onnx_export import export_onnx
    from runtime.contract import CONTRACT_V1
    from training.model_io import LoadedModel
    from training.modules import LSTMQNetwork, QNetworkConfig

    network = LSTMQNetwork(QNetworkConfig(), generator=torch.Generator().manual_seed(seed)).eval()
    loaded = LoadedModel(
        path=path.with_suffix(".pt"),
        task=task,
        preset="test-fixture",
        seed=seed,
        network=network,
        config={},
        contract=CONTRACT_V1.to_dict(),
        metrics_summary={},
        raw={},
    )
    return export_onnx(loaded, path)


@pytest.fixture(scope="session")
def policy_model(tmp_path_factory) -> Path:
    """Path of the test policy (ONNX)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's LSTM batch-size export warning
        return make_policy_model(tmp_path_factory.mktemp("policy") / "dispersion.onnx")


@pytest.fixture(scope="session")
def onnx_policy(policy_model):
    from runtime.policy import OnnxPolicy

    return OnnxPolicy(policy_model)


class MemoryLink(Link):
    """An in-memory Link: ``sent`` collects what the runtime sends; ``inject`` queues records to receive."""

    scheme = "memory"

    def __init__(self, address: str = "memory:test") -> None:
        super().__init__(address)
        self.sent: list[Record] = []
        self._inbox: deque[Record] = deque()

    def inject(self, record: Record) -> None:
        self._inbox.append(record)

    def _send_record(self, record: Record) -> None:
        self.sent.append(record)

    def _recv_record(self, timeout_s: float | None) -> Record | None:
        if self._inbox:
            return self._inbox.popleft()
        if timeout_s:
            time.sleep(min(timeout_s, 0.01))
        return None


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self, start_s: float = 100.0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s

    def advance(self, seconds: float) -> float:
        self.now_s += seconds
        return self.now_s


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def udp_port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True

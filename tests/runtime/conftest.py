"""Fixtures for the runtime loop and CLI tests: a small ONNX policy, links, a fake bridge.

The policy is :func:`tests.support.policies.make_test_model`: the thesis' LSTM Q-network
with fixed random weights (no training run), exported with its contract metadata, so the
runtime loads it exactly as it loads a shipped model.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

import pytest

from runtime.links.base import Link
from runtime.messages import Record
from tests.support.policies import make_test_model

MODEL_SEED = 9  # a seed whose greedy actions vary and depend on the neighbour blocks


@pytest.fixture(scope="session")
def policy_model(tmp_path_factory) -> Path:
    """Path of the test policy (ONNX)."""
    return make_test_model(tmp_path_factory.mktemp("policy") / "dispersion.onnx", seed=MODEL_SEED)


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

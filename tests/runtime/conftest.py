"""Fixtures for the runtime loop and CLI tests: a small ONNX policy (path and loaded).

The policy is :func:`tests.support.policies.make_test_model`: the thesis' LSTM Q-network
with fixed random weights (no training run), exported with its contract metadata, so the
runtime loads it exactly as it loads a shipped model.
"""

from __future__ import annotations

from pathlib import Path

import pytest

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

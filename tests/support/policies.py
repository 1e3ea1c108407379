"""The test policy: a seeded, untrained LSTM Q-network exported like a shipped one.

The shipped policies (``runtime/models/<task>.onnx``) are what a user runs; these models
exist so that loop, equivalence and fault tests (and the benchmarks) do not depend on
training: the same export path (:func:`export.onnx_export.export_onnx`), the same
contract metadata, fixed weights.  Torch is imported when a model is made, in the test
process only; runtime processes never import it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from runtime.contract import CONTRACT_V1, Contract

__all__ = ["make_test_network", "make_test_model", "export_test_network"]


def make_test_network(seed: int = 0):
    """The thesis' LSTMQNetwork with seeded Glorot weights, in eval mode (a torch module)."""
    import torch

    from training.modules import LSTMQNetwork, QNetworkConfig

    return LSTMQNetwork(QNetworkConfig(), generator=torch.Generator().manual_seed(seed)).eval()


def export_test_network(network, path: Path, task: str = "dispersion", *, seed: int = 0,
                        contract: Contract = CONTRACT_V1) -> Path:
    """Export ``network`` to ``path`` as an ONNX policy carrying ``contract`` in its metadata."""
    from export.onnx_export import export_onnx
    from training.model_io import LoadedModel

    model = LoadedModel(
        path=Path(f"test-{task}-seed{seed}.pt"), task=task, preset="test", seed=seed, network=network,
        config={}, contract=contract.to_dict(), metrics_summary={"note": "untrained test model"}, raw={},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's LSTM export warning: the model is checked at batch 1 and 7
        return export_onnx(model, Path(path), contract=contract)


def make_test_model(path: Path, task: str = "dispersion", *, seed: int = 0, contract: Contract = CONTRACT_V1) -> Path:
    """Write an ONNX policy with seeded random weights for ``task`` to ``path``; returns the path.

    ``contract`` is written into the model's metadata (the network's shape stays contract
    v1's), so a different contract makes a model the runtime must refuse.
    """
    return export_test_network(make_test_network(seed), path, task, seed=seed, contract=contract)

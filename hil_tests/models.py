"""Test policies for the SIL suite: a seeded, untrained Q-network exported like a real one.

The shipped policies (``runtime/models/<task>.onnx``) are what a user runs; these models
exist so equivalence and fault tests do not depend on training: the same export path
(:func:`export.onnx_export.export_onnx`), the same contract metadata, fixed weights.
Torch is imported here, in the test process only; runtime processes never import it.
"""

from __future__ import annotations

from pathlib import Path

from runtime.contract import CONTRACT_V1, Contract

__all__ = ["make_test_model"]


def make_test_model(path: Path, task: str = "dispersion", *, seed: int = 0, contract: Contract = CONTRACT_V1) -> Path:
    """Write an ONNX policy with seeded random weights for ``task`` to ``path``.

    ``contract`` is written into the model's metadata (the network's shape stays contract
    v1's), so a different contract makes a model the runtime must refuse.
    """
    import torch

    from export.onnx_export import export_onnx
    from training.model_io import LoadedModel
    from training.modules import LSTMQNetwork, QNetworkConfig

    generator = torch.Generator().manual_seed(seed)
    network = LSTMQNetwork(QNetworkConfig(), generator=generator).eval()
    model = LoadedModel(
        path=Path(f"test-{task}-seed{seed}.pt"), task=task, preset="test", seed=seed, network=network,
        config={}, contract=contract.to_dict(), metrics_summary={"note": "untrained test model"}, raw={},
    )
    return export_onnx(model, Path(path), contract=contract)

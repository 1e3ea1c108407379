"""Behaviour of the LSTM Q-network."""

from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
import torch

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError
from training.modules import LSTMQNetwork, QNetworkConfig


def test_default_config_matches_the_thesis_and_the_contract() -> None:
    config = QNetworkConfig()
    assert config.window_shape == CONTRACT_V1.window_shape == (4, 33)
    assert config.n_actions == CONTRACT_V1.n_actions == 5
    assert config.lstm_units == 50 and config.mlp == (50, 50)
    assert QNetworkConfig.from_contract(CONTRACT_V1) == config


def test_forward_maps_windows_to_one_q_value_per_action() -> None:
    net = LSTMQNetwork(generator=torch.Generator().manual_seed(0))
    q = net(torch.randn(7, 4, 33))
    assert q.shape == (7, 5) and q.dtype == torch.float32
    assert torch.isfinite(q).all()


def test_architecture_is_one_lstm_then_two_relu_hidden_layers() -> None:
    net = LSTMQNetwork()
    assert net.lstm.input_size == 33 and net.lstm.hidden_size == 50 and net.lstm.num_layers == 1
    linears = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(50, 50), (50, 50), (50, 5)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in net.head) == 2


def test_head_is_not_a_linear_map() -> None:
    # The thesis' code had no activations, so its "MLP" was affine: f(a)+f(b) = f(a+b)+f(0).
    net = LSTMQNetwork(generator=torch.Generator().manual_seed(1))
    a, b = torch.randn(64, 50), torch.randn(64, 50)
    zero = torch.zeros(64, 50)
    gap = net.head(a) + net.head(b) - net.head(a + b) - net.head(zero)
    assert gap.abs().max() > 1e-3


def test_output_depends_on_the_oldest_step_of_the_window() -> None:
    net = LSTMQNetwork(generator=torch.Generator().manual_seed(2))
    x = torch.randn(5, 4, 33)
    y = x.clone()
    y[:, 0, :] += 1.0
    assert (net(x) - net(y)).abs().max() > 1e-4


def test_initialisation_is_glorot_uniform_with_zero_biases_and_forget_bias() -> None:
    config = QNetworkConfig(lstm_forget_bias=1.0)
    net = LSTMQNetwork(config, generator=torch.Generator().manual_seed(3))
    h = config.lstm_units
    for name, fan_in in (("weight_ih_l0", 33), ("weight_hh_l0", h)):
        weight = getattr(net.lstm, name).detach()
        bound = math.sqrt(6.0 / (fan_in + h))
        for gate in range(4):
            block = weight[gate * h : (gate + 1) * h]
            assert block.abs().max() <= bound + 1e-7
            assert block.abs().max() > 0.8 * bound  # uniform over the full range, not a narrower one
    for linear in (m for m in net.head if isinstance(m, torch.nn.Linear)):
        bound = math.sqrt(6.0 / (linear.in_features + linear.out_features))
        assert linear.weight.abs().max() <= bound + 1e-7
        assert torch.count_nonzero(linear.bias) == 0
    bias = (net.lstm.bias_ih_l0 + net.lstm.bias_hh_l0).detach()
    torch.testing.assert_close(bias[h : 2 * h], torch.ones(h))  # forget gate
    assert torch.count_nonzero(bias[:h]) == 0 and torch.count_nonzero(bias[2 * h :]) == 0

    zero = LSTMQNetwork(QNetworkConfig(lstm_forget_bias=0.0))
    assert torch.count_nonzero(zero.lstm.bias_ih_l0) == 0


def test_generator_makes_initialisation_reproducible() -> None:
    a = LSTMQNetwork(generator=torch.Generator().manual_seed(5))
    b = LSTMQNetwork(generator=torch.Generator().manual_seed(5))
    c = LSTMQNetwork(generator=torch.Generator().manual_seed(6))
    for (name, pa), pb, pc in zip(a.state_dict().items(), b.state_dict().values(), c.state_dict().values()):
        torch.testing.assert_close(pa, pb)
        if name.endswith("weight") or "weight_" in name:
            assert not torch.equal(pa, pc)


def test_network_exports_to_onnx_and_matches_for_any_batch_size() -> None:
    ort = pytest.importorskip("onnxruntime")
    net = LSTMQNetwork(generator=torch.Generator().manual_seed(4)).eval()
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (torch.zeros(2, 4, 33),),
            buffer,
            input_names=["window"],
            output_names=["q"],
            dynamic_axes={"window": {0: "batch"}, "q": {0: "batch"}},
            dynamo=False,
        )
    session = ort.InferenceSession(buffer.getvalue())
    for batch in (1, 9):
        x = np.random.default_rng(batch).normal(size=(batch, 4, 33)).astype(np.float32)
        (out,) = session.run(None, {"window": x})
        with torch.no_grad():
            np.testing.assert_allclose(out, net(torch.from_numpy(x)).numpy(), atol=1e-5)


def test_config_refuses_bad_sizes_and_unknown_keys() -> None:
    with pytest.raises(ConfigError, match="lstm_units"):
        QNetworkConfig(lstm_units=0)
    with pytest.raises(ConfigError, match="valid"):
        QNetworkConfig.from_mapping({"lstm_unit": 50})
    assert QNetworkConfig.from_mapping({"mlp": [64, 32]}).mlp == (64, 32)

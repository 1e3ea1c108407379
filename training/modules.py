"""The Q-network (thesis 5.5, Figure 5.7, section 6.1).

One LSTM layer reads the whole observation window, oldest step first; its output at the LAST step
goes through a multi-layer perceptron with two hidden layers of 50 ReLU units to the five
state-action values of Table 6.1::

    window [B, 4, 33] -> LSTM(33 -> 50) -> last output [B, 50]
                      -> Linear 50 -> ReLU -> Linear 50 -> ReLU -> Linear 5 -> Q [B, 5]

The network is stateless: the LSTM state starts at zero for every window, so an exported model
needs no hidden state across calls (DESIGN.md section 3) and ``nn.LSTM`` exports to ONNX as is.

Departures from the thesis and its code (deliberate):

* The hidden layers have ReLU activations.  The thesis' code stacked linear layers with no
  activation, which collapses the "MLP" into one linear map.
* Initialisation: Xavier/Glorot uniform (thesis 6.1) for every weight matrix, applied to each LSTM
  gate's block separately (fan-in = inputs, fan-out = 50 per gate) rather than to the stacked
  [200, in] matrix, so every gate gets the Glorot scale; all biases zero except the LSTM forget
  gate's, which is ``lstm_forget_bias`` (default 1.0, as TensorFlow 1.x's LSTM cells that the
  thesis used add by default, and as Jozefowicz et al. 2015 recommend: the cell starts by
  remembering).  Set it to 0.0 for all-zero biases.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

import torch
from torch import nn

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, check_known_keys

__all__ = ["QNetworkConfig", "LSTMQNetwork"]


@dataclass(frozen=True)
class QNetworkConfig:
    """Sizes of the Q-network; defaults are the thesis' (6.1) on contract v1's window."""

    input_features: int = CONTRACT_V1.features_per_step  # per step: 33
    history_k: int = CONTRACT_V1.history_k  # steps in the window: 4
    lstm_units: int = 50
    mlp: tuple[int, ...] = (50, 50)
    n_actions: int = CONTRACT_V1.n_actions  # 5
    lstm_forget_bias: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mlp", tuple(int(m) for m in self.mlp))
        for name in ("input_features", "history_k", "lstm_units", "n_actions"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"QNetworkConfig.{name} must be a positive integer, got {getattr(self, name)}")
        if any(m < 1 for m in self.mlp):
            raise ConfigError(f"QNetworkConfig.mlp sizes must be positive, got {self.mlp}")

    @property
    def window_shape(self) -> tuple[int, int]:
        return (self.history_k, self.input_features)

    @classmethod
    def from_contract(cls, contract: Contract = CONTRACT_V1, **overrides: Any) -> "QNetworkConfig":
        """Input and output sizes taken from ``contract``; the rest from ``overrides``/defaults."""
        return cls(
            input_features=contract.features_per_step,
            history_k=contract.history_k,
            n_actions=contract.n_actions,
            **overrides,
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "QNetworkConfig":
        """Build from a TOML table; unknown keys are an error that lists the valid ones."""
        check_known_keys(data, [f.name for f in fields(cls)], "learner.network")
        return cls(**dict(data))


class LSTMQNetwork(nn.Module):
    """LSTM over the window, MLP on its last output: [B, history_k, input_features] -> [B, n_actions].

    ``generator`` makes the initialisation reproducible without touching torch's global RNG.
    """

    def __init__(self, config: QNetworkConfig = QNetworkConfig(), generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.config = config
        self.lstm = nn.LSTM(
            input_size=config.input_features,
            hidden_size=config.lstm_units,
            num_layers=1,
            batch_first=True,
        )
        layers: list[nn.Module] = []
        width = config.lstm_units
        for hidden in config.mlp:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        layers.append(nn.Linear(width, config.n_actions))
        self.head = nn.Sequential(*layers)
        self.reset_parameters(generator)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Glorot-uniform weights (per LSTM gate block), zero biases, forget-gate bias per config."""
        h = self.config.lstm_units
        # PyTorch stacks the gates as (input, forget, cell, output) along dim 0.
        for name in ("weight_ih_l0", "weight_hh_l0"):
            weight = getattr(self.lstm, name)
            for gate in range(4):
                nn.init.xavier_uniform_(weight[gate * h : (gate + 1) * h], generator=generator)
        self.lstm.bias_ih_l0.zero_()
        self.lstm.bias_hh_l0.zero_()
        # The two bias vectors are summed inside the cell; put the forget bias in one of them.
        self.lstm.bias_ih_l0[h : 2 * h].fill_(self.config.lstm_forget_bias)
        for module in self.head:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight, generator=generator)
                module.bias.zero_()

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        # window: [B, K, F]; LSTM state starts at zero for every window (stateless policy)
        out, _ = self.lstm(window)  # [B, K, H]
        last = out[:, -1, :]  # [B, H]  output after the newest step
        return self.head(last)  # [B, n_actions]

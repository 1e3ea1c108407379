"""The Q-network as plain arrays: read from a torch model or an ONNX file, quantised on request.

The C generator supports one network family, swarm-train's :class:`training.modules.LSTMQNetwork`
(any widths): one forward LSTM layer over the window (zero initial state, sigmoid/tanh gates),
its output after the newest step through Linear layers with ReLU between them to the Q-values.
:class:`LstmQNetworkWeights` holds it in torch's layout and gate order (input, forget, cell,
output); an ONNX LSTM (gate order input, output, forget, cell) is reordered on the way in.
Anything else is an :class:`UnsupportedNetworkError` that names what is supported.

:meth:`LstmQNetworkWeights.q_values` is the network in float64 numpy: the check that an
ONNX graph was read correctly (:func:`weights_from_onnx` compares it with onnxruntime).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError

__all__ = [
    "SUPPORTED_NETWORKS",
    "UnsupportedNetworkError",
    "DenseLayer",
    "LstmQNetworkWeights",
    "QuantizedMatrix",
    "QuantizedNetwork",
    "quantize_int8",
    "quantize_network",
    "weights_digest",
    "weights_from_torch",
    "weights_from_onnx",
]

SUPPORTED_NETWORKS = (
    "the C generator supports one forward LSTM layer (any width; sigmoid/tanh gates, zero initial state, "
    "no peepholes) over the [{k}, {f}] window, its last output through Linear layers with ReLU between "
    "them (any widths) to {a} Q-values -- swarm-train's LSTMQNetwork"
)

#: ONNX graph nodes that only move the LSTM's last output into the head (checked numerically)
_ONNX_GLUE_OPS = frozenset({"Shape", "Constant", "Gather", "Unsqueeze", "Squeeze", "Concat", "ConstantOfShape",
                            "Transpose", "Slice", "Reshape", "Identity", "Cast", "Flatten"})
#: how far the arrays read from an ONNX graph may disagree with onnxruntime on it (scaled by max(1, |Q|))
_ONNX_READBACK_TOLERANCE = 1e-4


class UnsupportedNetworkError(ConfigError):
    """The model's network is not one the C generator can write."""


def _unsupported(what: str, contract: Contract) -> UnsupportedNetworkError:
    k, f = contract.window_shape
    return UnsupportedNetworkError(f"{what}; {SUPPORTED_NETWORKS.format(k=k, f=f, a=contract.n_actions)}")


@dataclass(frozen=True)
class DenseLayer:
    """``y = W x + b`` (``weight`` [out, in], torch's layout), then ReLU when ``relu``."""

    weight: np.ndarray
    bias: np.ndarray
    relu: bool


@dataclass(frozen=True)
class QuantizedMatrix:
    """int8 weights [out, in] with one float32 scale per output row: ``W ~= scale[:, None] * q``."""

    q: np.ndarray
    scale: np.ndarray

    def dequantized(self) -> np.ndarray:
        return (self.scale[:, None].astype(np.float64) * self.q).astype(np.float32)


def quantize_int8(weight: np.ndarray) -> QuantizedMatrix:
    """Symmetric per-output-channel int8: each row's largest magnitude maps to 127 (an all-zero row to 0)."""
    w = np.asarray(weight, dtype=np.float32)
    peak = np.abs(w).max(axis=1).astype(np.float64)
    scale = np.where(peak > 0.0, peak / 127.0, 1.0).astype(np.float32)
    q = np.clip(np.rint(w / scale.astype(np.float64)[:, None]), -127, 127).astype(np.int8)
    return QuantizedMatrix(q, scale)


@dataclass(frozen=True)
class QuantizedNetwork:
    """The int8 form of a network: every matrix per output channel, biases float32 (bias-corrected).

    Bias correction (Nagel et al., 2019): rounding shifts each output by ``(W - W_q) E[x]`` on
    average; adding that to the bias removes the shift, ``E[x]`` taken over calibration windows
    (the export uses twin rollouts of the policy itself and random windows, none of which the
    parity check sees).  Without calibration windows the biases are kept as they are.
    """

    ih: QuantizedMatrix
    hh: QuantizedMatrix
    bias: np.ndarray
    head: tuple[tuple[QuantizedMatrix, np.ndarray, bool], ...]
    source: LstmQNetworkWeights
    calibration_windows: int

    def dequantized(self) -> LstmQNetworkWeights:
        """The float network the int8 C computes (up to float32 rounding)."""
        return LstmQNetworkWeights(
            weight_ih=self.ih.dequantized(), weight_hh=self.hh.dequantized(), bias=self.bias,
            head=tuple(DenseLayer(q.dequantized(), b, relu) for q, b, relu in self.head),
            history_k=self.source.history_k,
        )


def quantize_network(weights: LstmQNetworkWeights, calibration_windows: np.ndarray | None = None) -> QuantizedNetwork:
    """int8 per output channel (:func:`quantize_int8`) with bias correction over ``calibration_windows``."""
    ih, hh = quantize_int8(weights.weight_ih), quantize_int8(weights.weight_hh)
    heads = [quantize_int8(layer.weight) for layer in weights.head]
    bias = weights.bias
    head_biases = [layer.bias for layer in weights.head]
    count = 0 if calibration_windows is None else len(calibration_windows)
    if count:
        xs, hs, head_inputs = weights.layer_inputs(calibration_windows)

        def shift(*pairs: tuple[np.ndarray, QuantizedMatrix, np.ndarray]) -> np.ndarray:
            """The mean output change rounding causes: (W - W_q) E[x], summed over the matrices."""
            return sum((w.astype(np.float64) - q.dequantized()) @ x.mean(axis=0) for w, q, x in pairs)

        bias = (weights.bias + shift((weights.weight_ih, ih, xs), (weights.weight_hh, hh, hs))).astype(np.float32)
        head_biases = [(layer.bias + shift((layer.weight, q, x))).astype(np.float32)
                       for layer, q, x in zip(weights.head, heads, head_inputs)]
    return QuantizedNetwork(
        ih=ih, hh=hh, bias=np.ascontiguousarray(bias, dtype=np.float32),
        head=tuple((q, b, layer.relu) for q, b, layer in zip(heads, head_biases, weights.head)),
        source=weights, calibration_windows=count,
    )


@dataclass(frozen=True)
class LstmQNetworkWeights:
    """The network as float32 arrays, torch's layout (see the module docstring).

    ``weight_ih`` [4H, F], ``weight_hh`` [4H, H], ``bias`` [4H] (torch's two LSTM bias
    vectors summed: the C adds one), ``head`` the Linear layers in order.
    """

    weight_ih: np.ndarray
    weight_hh: np.ndarray
    bias: np.ndarray
    head: tuple[DenseLayer, ...]
    history_k: int

    @property
    def lstm_units(self) -> int:
        return self.weight_hh.shape[1]

    @property
    def input_features(self) -> int:
        return self.weight_ih.shape[1]

    @property
    def n_actions(self) -> int:
        return self.head[-1].weight.shape[0]

    @property
    def mlp(self) -> tuple[int, ...]:
        return tuple(layer.weight.shape[0] for layer in self.head[:-1])

    @property
    def parameter_count(self) -> int:
        return int(self.weight_ih.size + self.weight_hh.size + 2 * self.bias.size
                   + sum(layer.weight.size + layer.bias.size for layer in self.head))

    def flops_per_decision(self) -> int:
        """Multiply-adds x 2 of one window, dense (the C skips inputs that are exactly 0; this counts them)."""
        gates = 4 * self.lstm_units
        lstm = self.history_k * 2 * gates * (self.input_features + self.lstm_units)
        head = sum(2 * layer.weight.size for layer in self.head)
        return int(lstm + head)

    def describe(self) -> dict[str, Any]:
        return {"history_k": self.history_k, "input_features": self.input_features, "lstm_units": self.lstm_units,
                "mlp": list(self.mlp), "n_actions": self.n_actions, "parameters": self.parameter_count,
                "flops_per_decision": self.flops_per_decision()}

    def check_against(self, contract: Contract) -> None:
        """The window and the Q-values must be the contract's."""
        if (self.history_k, self.input_features) != contract.window_shape or self.n_actions != contract.n_actions:
            raise _unsupported(f"this network reads [{self.history_k}, {self.input_features}] windows and gives "
                               f"{self.n_actions} Q-values", contract)
        arrays = [self.weight_ih, self.weight_hh, self.bias, *(a for layer in self.head for a in (layer.weight, layer.bias))]
        if not all(np.isfinite(a).all() for a in arrays):
            raise ConfigError("the network has non-finite weights (NaN or inf): it cannot be a trained policy")

    def q_values(self, windows: np.ndarray) -> np.ndarray:
        """The network in float64 numpy: windows [B, K, F] -> Q [B, A]."""
        return self._forward(windows)[0]

    def layer_inputs(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """What each matrix multiplies, stacked over windows: W_ih's inputs (every step), W_hh's (every
        step after the first) and each head layer's."""
        _, xs, hs, heads = self._forward(windows)
        return xs, hs, heads

    def _forward(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        x = np.asarray(windows, dtype=np.float64)
        h_units = self.lstm_units
        w_ih, w_hh, b = (a.astype(np.float64) for a in (self.weight_ih, self.weight_hh, self.bias))
        h = np.zeros((x.shape[0], h_units))
        c = np.zeros_like(h)
        hidden_inputs = []
        for t in range(x.shape[1]):
            if t > 0:
                hidden_inputs.append(h)
            g = x[:, t] @ w_ih.T + h @ w_hh.T + b
            i, f, cell, o = (g[:, k * h_units:(k + 1) * h_units] for k in range(4))
            c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(cell)
            h = _sigmoid(o) * np.tanh(c)
        y = h
        head_inputs = []
        for layer in self.head:
            head_inputs.append(y)
            y = y @ layer.weight.astype(np.float64).T + layer.bias.astype(np.float64)
            if layer.relu:
                y = np.maximum(y, 0.0)
        steps = x.reshape(-1, x.shape[-1])
        hidden = np.concatenate(hidden_inputs) if hidden_inputs else np.zeros((0, h_units))
        return y, steps, hidden, head_inputs


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _f32(array: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(array, dtype=np.float32))


def _summed_bias(b_ih: np.ndarray, b_hh: np.ndarray) -> np.ndarray:
    return (b_ih.astype(np.float64) + b_hh.astype(np.float64)).astype(np.float32)


# ---- torch -----------------------------------------------------------------------------------------
def weights_from_torch(network: Any, contract: Contract = CONTRACT_V1) -> LstmQNetworkWeights:
    """The arrays of a torch ``LSTMQNetwork`` (an ``lstm`` and a ``head`` Sequential of Linear/ReLU)."""
    from torch import nn

    lstm = getattr(network, "lstm", None)
    head = getattr(network, "head", None)
    if not isinstance(lstm, nn.LSTM) or not isinstance(head, nn.Sequential):
        raise _unsupported(f"this network is a {type(network).__name__} without an nn.LSTM 'lstm' and an "
                           "nn.Sequential 'head'", contract)
    if lstm.num_layers != 1 or lstm.bidirectional or not lstm.batch_first or lstm.proj_size or not lstm.bias:
        raise _unsupported(f"its LSTM has num_layers={lstm.num_layers}, bidirectional={lstm.bidirectional}, "
                           f"batch_first={lstm.batch_first}, proj_size={lstm.proj_size}, bias={lstm.bias}", contract)
    layers: list[DenseLayer] = []
    modules = list(head)
    for index, module in enumerate(modules):
        if isinstance(module, nn.Linear) and module.bias is not None:
            relu = index + 1 < len(modules) and isinstance(modules[index + 1], nn.ReLU)
            layers.append(DenseLayer(_f32(module.weight.detach()), _f32(module.bias.detach()), relu))
        elif isinstance(module, nn.ReLU) and index > 0 and isinstance(modules[index - 1], nn.Linear):
            continue
        else:
            raise _unsupported(f"its head holds {', '.join(type(m).__name__ for m in modules)}", contract)
    if not layers or layers[-1].relu or not all(layer.relu for layer in layers[:-1]):
        raise _unsupported(f"its head holds {', '.join(type(m).__name__ for m in modules)}", contract)
    k = int(getattr(getattr(network, "config", None), "history_k", contract.history_k))
    weights = LstmQNetworkWeights(
        weight_ih=_f32(lstm.weight_ih_l0.detach()),
        weight_hh=_f32(lstm.weight_hh_l0.detach()),
        bias=_summed_bias(lstm.bias_ih_l0.detach().numpy(), lstm.bias_hh_l0.detach().numpy()),
        head=tuple(layers),
        history_k=k,
    )
    weights.check_against(contract)
    return weights


# ---- ONNX ------------------------------------------------------------------------------------------
def _onnx_to_torch_gates(array: np.ndarray, hidden: int) -> np.ndarray:
    """Rows in ONNX's gate order (i, o, f, c) -> torch's (i, f, c, o)."""
    blocks = [array[k * hidden:(k + 1) * hidden] for k in range(4)]
    return np.concatenate([blocks[0], blocks[2], blocks[3], blocks[1]])


def weights_from_onnx(path: str | Path, contract: Contract = CONTRACT_V1) -> LstmQNetworkWeights:
    """The arrays of an ONNX policy graph (what swarm-export writes), checked against onnxruntime."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(str(path), load_external_data=False)
    graph = proto.graph
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:  # a Constant carrying a tensor, or an Identity of a stored one (the exporter
        # shares equal initializers that way, e.g. two zero biases), counts as stored
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            inits[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
        elif node.op_type == "Identity" and node.input[0] in inits:
            inits[node.output[0]] = inits[node.input[0]]
    ops = [node.op_type for node in graph.node]
    others = sorted({op for op in ops if op not in _ONNX_GLUE_OPS | {"LSTM", "Gemm", "MatMul", "Add", "Relu"}})
    if ops.count("LSTM") != 1 or others:
        raise _unsupported(f"{Path(path).name} holds {ops.count('LSTM')} LSTM node(s)"
                           + (f" and {', '.join(others)}" if others else ""), contract)
    lstm = next(node for node in graph.node if node.op_type == "LSTM")
    attrs = {a.name: onnx.helper.get_attribute_value(a) for a in lstm.attribute}
    bad = {k: v for k, v in attrs.items() if k not in ("hidden_size", "direction", "layout", "activations")}
    acts = [a.decode() if isinstance(a, bytes) else a for a in attrs.get("activations", [])]
    if (bad or attrs.get("direction", b"forward") not in (b"forward", "forward") or attrs.get("layout", 0) != 0
            or acts not in ([], ["Sigmoid", "Tanh", "Tanh"]) or (len(lstm.input) > 7 and lstm.input[7])):
        raise _unsupported(f"its LSTM node has attributes {sorted(attrs)} or peepholes", contract)
    hidden = int(attrs["hidden_size"])
    try:
        w = inits[lstm.input[1]][0]
        r = inits[lstm.input[2]][0]
        b = inits[lstm.input[3]][0] if len(lstm.input) > 3 and lstm.input[3] else np.zeros(8 * hidden, np.float32)
    except KeyError:
        raise _unsupported("its LSTM weights are computed, not stored", contract) from None
    head = _onnx_head(graph, inits, lstm.output[0], contract)
    weights = LstmQNetworkWeights(
        weight_ih=_f32(_onnx_to_torch_gates(w, hidden)),
        weight_hh=_f32(_onnx_to_torch_gates(r, hidden)),
        bias=_summed_bias(_onnx_to_torch_gates(b[:4 * hidden], hidden), _onnx_to_torch_gates(b[4 * hidden:], hidden)),
        head=head,
        history_k=_onnx_history_k(graph, contract),
    )
    weights.check_against(contract)
    _check_readback(weights, path, contract)
    return weights


def _onnx_history_k(graph: Any, contract: Contract) -> int:
    dims = graph.input[0].type.tensor_type.shape.dim
    return int(dims[1].dim_value) if len(dims) == 3 and dims[1].dim_value else contract.history_k


def _onnx_head(graph: Any, inits: dict[str, np.ndarray], start: str, contract: Contract) -> tuple[DenseLayer, ...]:
    """Follow the LSTM's output through glue to the Gemm / MatMul+Add / Relu chain that ends in ``q``."""
    consumers: dict[str, list[Any]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    layers: list[DenseLayer] = []
    value = start
    while True:
        nexts = consumers.get(value, [])
        if not nexts:
            break
        if len(nexts) != 1:
            raise _unsupported("its graph branches after the LSTM", contract)
        node = nexts[0]
        value = node.output[0]
        if node.op_type in _ONNX_GLUE_OPS:
            if layers:
                raise _unsupported(f"its head reshapes between layers ({node.op_type})", contract)
            continue
        if node.op_type == "Relu":
            if not layers or layers[-1].relu:
                raise _unsupported("its graph has a ReLU that follows no Linear layer", contract)
            layers[-1] = DenseLayer(layers[-1].weight, layers[-1].bias, True)
            continue
        layers.append(_onnx_dense(node, inits, consumers, contract))
        if node.op_type == "MatMul":
            value = consumers[value][0].output[0]  # the Add that holds its bias
    if not layers or layers[-1].relu:
        raise _unsupported("its graph does not end in a Linear layer", contract)
    return tuple(layers)


def _onnx_dense(node: Any, inits: dict[str, np.ndarray], consumers: dict[str, list[Any]], contract: Contract) -> DenseLayer:
    import onnx

    if node.op_type == "Gemm":
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0 or attrs.get("transA", 0) or len(node.input) < 3:
            raise _unsupported(f"a Gemm with attributes {attrs}", contract)
        weight = inits.get(node.input[1])
        bias = inits.get(node.input[2])
        if weight is None or bias is None:
            raise _unsupported("a Gemm whose weights are computed", contract)
        weight = weight if attrs.get("transB", 0) else weight.T
        return DenseLayer(_f32(weight), _f32(bias.reshape(-1)), False)
    if node.op_type == "MatMul":
        weight = inits.get(node.input[1])
        adds = consumers.get(node.output[0], [])
        if weight is None or len(adds) != 1 or adds[0].op_type != "Add":
            raise _unsupported("a MatMul without a stored weight and one Add for its bias", contract)
        add = adds[0]
        bias_name = add.input[1] if add.input[0] == node.output[0] else add.input[0]
        if bias_name not in inits:
            raise _unsupported("a MatMul whose bias is computed", contract)
        return DenseLayer(_f32(weight.T), _f32(inits[bias_name].reshape(-1)), False)
    raise _unsupported(f"its head holds a {node.op_type} node", contract)


def _check_readback(weights: LstmQNetworkWeights, path: str | Path, contract: Contract) -> None:
    """The arrays must compute what onnxruntime computes on the graph (the glue ops are taken on trust until here)."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    windows = np.random.default_rng(0).uniform(-1.0, 1.0, (64, *contract.window_shape)).astype(np.float32)
    expected = session.run(None, {session.get_inputs()[0].name: windows})[0].astype(np.float64)
    mine = weights.q_values(windows)
    scaled = float((np.abs(mine - expected) / np.maximum(1.0, np.abs(expected).max(axis=1, keepdims=True))).max())
    if not scaled <= _ONNX_READBACK_TOLERANCE:
        raise _unsupported(f"{Path(path).name}'s graph computes something else from its LSTM and Linear weights "
                           f"(differs by {scaled:.3g})", contract)


def weights_digest(tensors: list[tuple[str, np.ndarray]]) -> str:
    """SHA-256 over the arrays the C embeds, in order: ``name:dtype:shape\\n`` then the little-endian bytes."""
    digest = hashlib.sha256()
    for name, array in tensors:
        a = np.ascontiguousarray(array)
        digest.update(f"{name}:{a.dtype.str}:{list(a.shape)}\n".encode())
        digest.update(a.astype(a.dtype.newbyteorder("<")).tobytes())
    return digest.hexdigest()

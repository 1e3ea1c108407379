"""``swarm-export model.pt``: the trained target network as a self-describing ONNX model.

The exported graph is :class:`PolicyExportWrapper` (rsl_rl style): fixed tensor names,
input ``obs`` ``[batch, 4, 33]`` float32 with a dynamic batch, output ``q`` ``[batch, 5]``.
It is stateless: the whole window goes in, so no LSTM state crosses the process boundary.
Weights are embedded (no external data), the opset is pinned (default 17), and
``metadata_props`` carry the contract (version, fingerprint, full JSON), the task, the
toolkit version and the training run's summary.  Last, the file is sealed
(:func:`runtime.model_integrity.seal_model`): a SHA-256 of everything else in it (graph,
weights, metadata) and, with ``--signing-key``, an HMAC-SHA256 under a key derived from the
swarm key; ``swarm-runtime`` refuses a model whose seal does not match.  The SHA-256 of the
whole written file is printed, for ``swarm-runtime --model-sha256``.

After writing, the model is checked: ``onnx.checker``, a dynamic batch that really is
dynamic (the model is run at batch 1 and 7: the exporter can silently fix a batch-1
example's size), and parity with the torch network over >= 10,000 windows taken from
twin rollouts of the policy itself plus random windows within the contract's feature ranges.  Parity fails when
max |Q_torch - Q_onnx| > 1e-5, or when any greedy action differs where the top two
Q-values are more than 1e-4 apart.

Why not a plain absolute limit: the 1e-5 limit is applied to the difference
scaled by the size of the window's Q-values, ``|dQ| / max(1, max_a |Q(s, a)|)``.  Trained Q-values reach 30-80
(rewards up to 5, gamma 0.9), where one float32 ulp is 4-8e-6, and torch's own float32
result differs from float64 by ~1.6e-5: an absolute 1e-5 would fail on rounding alone.
A window whose Q-values are small can still carry large LSTM pre-activations, so the
check also passes when max |dQ| is within twice the network's own float32 rounding noise
(torch float32 against the same network in float64, measured on the same windows): ONNX
then agrees with torch as closely as torch agrees with exact arithmetic.  All figures are
printed.
"""

from __future__ import annotations

import copy
import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

import runtime
from export.cli import DEFAULT_OPSET  # their home: the command answers --help without torch
from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import SwarmError
from runtime.files import atomic_output, check_output_path
from runtime.model_integrity import seal_model
from training.model_io import LoadedModel

__all__ = ["PolicyExportWrapper", "export_onnx", "ParityReport", "check_parity", "rollout_windows", "random_windows", "DEFAULT_OPSET"]

log = logging.getLogger(__name__)

MAX_ABS_DIFF = 1e-5
ARGMAX_GAP = 1e-4


class ExportError(SwarmError):
    """The exported model failed a check (parity, dynamic batch, checker)."""


class PolicyExportWrapper(nn.Module):
    """``obs [B, 4, 33] -> q [B, 5]``: the network with the names the runtime expects."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.network(obs)


@dataclass
class ParityReport:
    windows: int
    rollout_windows: int
    max_abs_diff: float
    max_scaled_diff: float  # max |dQ| / max(1, max_a |Q(s, a)|)
    torch_float32_noise: float  # max |Q_torch32 - Q_torch64|: rounding the network does on its own
    argmax_agreement: float
    argmax_mismatches_beyond_gap: int

    @property
    def ok(self) -> bool:
        within = self.max_scaled_diff <= MAX_ABS_DIFF or self.max_abs_diff <= 2.0 * self.torch_float32_noise
        return within and self.argmax_mismatches_beyond_gap == 0

    def text(self) -> str:
        return (
            f"parity over {self.windows} windows ({self.rollout_windows} from twin rollouts): "
            f"max |Q_torch - Q_onnx| = {self.max_abs_diff:.3g}, scaled by max(1, max_a |Q|) = {self.max_scaled_diff:.3g} "
            f"(limit {MAX_ABS_DIFF:g}, or twice torch's own float32 noise {self.torch_float32_noise:.3g}), "
            f"argmax agreement {100 * self.argmax_agreement:.3f}%, "
            f"disagreements with top-2 gap > {ARGMAX_GAP:g}: {self.argmax_mismatches_beyond_gap}"
        )


def _metadata(model: LoadedModel, contract: Contract) -> dict[str, str]:
    from runtime.policy import ALGO_KEY, OUTPUTS_KEY

    # a DDQN export keeps exactly the keys it always had; another learner says what its outputs are
    learner = {} if model.algo == "ddqn" else {ALGO_KEY: model.algo, OUTPUTS_KEY: model.outputs}
    return {
        "swarm.contract_version": contract.version,
        "swarm.contract_fingerprint": contract.fingerprint(),
        "swarm.contract_json": contract.to_json(),
        "swarm.task": model.task,
        "swarm.toolkit_version": runtime.__version__,
        "swarm.training_summary": json.dumps(
            {"preset": model.preset, "seed": model.seed, "source": model.path.name, "commit": model.raw.get("commit", ""),
             **model.metrics_summary}
        ),
        **learner,
    }


def export_onnx(model: LoadedModel, out_path: Path, *, opset: int = DEFAULT_OPSET, contract: Contract = CONTRACT_V1,
                swarm_key: bytes | None = None) -> Path:
    """Write the ONNX file atomically, sealed (signed too with ``swarm_key``), after the structural checks."""
    import onnx

    out_path = check_output_path(out_path)
    wrapper = PolicyExportWrapper(model.network).eval()
    example = torch.zeros((1, *contract.window_shape), dtype=torch.float32)
    with atomic_output(out_path) as tmp, warnings.catch_warnings():
        # The TorchScript exporter warns that it is the legacy path, that an LSTM exported with
        # batch != 1 may not run at other sizes and that nn.LSTM's input checks trace as
        # constants; we export at batch 1 with a dynamic axis and prove other batch sizes run
        # (check_parity), so all of them are noise here.
        warnings.simplefilter("ignore")
        # dynamo=False: the TorchScript exporter needs no onnxscript and keeps nn.LSTM as one op
        torch.onnx.export(
            wrapper,
            (example,),
            str(tmp),
            input_names=["obs"],
            output_names=["q"],
            dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}},
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )
        proto = onnx.load(str(tmp), load_external_data=False)
        for key, value in _metadata(model, contract).items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        outputs = "q [batch,5]" if model.outputs == "q_values" else f"q [batch,5] ({model.outputs} of a {model.algo} actor)"
        proto.doc_string = f"swarm-deploy policy for {model.task}: obs [batch,4,33] -> {outputs}"
        onnx.checker.check_model(proto, full_check=True)
        _check_dynamic_batch(proto)
        onnx.save_model(proto, str(tmp), save_as_external_data=False)
        tmp.write_bytes(seal_model(tmp.read_bytes(), swarm_key))
    return out_path


def _check_dynamic_batch(proto) -> None:
    for value in (*proto.graph.input, *proto.graph.output):
        dim0 = value.type.tensor_type.shape.dim[0]
        if not dim0.dim_param or dim0.HasField("dim_value"):
            raise ExportError(f"exported {value.name!r} has a fixed batch dimension ({dim0}); expected a dynamic one")


def rollout_windows(model: LoadedModel, n_windows: int, *, seed: int = 0) -> np.ndarray:
    """Windows the policy really sees: greedy rollouts in the twin at several swarm sizes."""
    from sim_bridge.world.env import EnvConfig, SwarmEnv
    from sim_bridge.world.tasks import get_task

    task = get_task(model.task)
    sizes = [n for n in range(3, 10) if task.robot_count_problem(n) is None]
    out: list[np.ndarray] = []
    total, k = 0, 0
    while total < n_windows:
        n = sizes[k % len(sizes)]
        faults = ("none", "mild", "harsh")[k % 3]
        with SwarmEnv(EnvConfig(task=model.task, n_robots=n, max_steps=150, faults=faults, end_on_collision=False)) as env:
            obs, _ = env.reset(seed=seed + k)
            rng = np.random.default_rng(seed + k)
            for _ in range(150):
                out.append(obs)
                total += obs.shape[0]
                with torch.inference_mode():
                    q = model.network(torch.from_numpy(obs)).numpy()
                actions = np.argmax(q, axis=1)
                explore = rng.random(n) < 0.2  # some off-policy states too
                actions = np.where(explore, rng.integers(0, 5, n), actions).astype(np.int64)
                obs, terminated, truncated, _ = env.step(actions)
                if terminated or truncated or total >= n_windows:
                    break
        k += 1
    return np.concatenate(out)[:n_windows]


def random_windows(count: int, rng: np.random.Generator, contract: Contract = CONTRACT_V1) -> np.ndarray:
    """Random windows inside the contract's feature ranges (off-policy, but inputs a robot can send).

    Readings and distances in [0, 1] (a third of the readings 0: nothing seen), bearings in
    [-1, 1), previous actions one-hot.
    """
    k, f = contract.window_shape
    w = rng.uniform(0.0, 1.0, (count, k, f)).astype(np.float32)
    w[rng.random((count, k, f)) < 0.33] = 0.0
    for name, part in contract.feature_slices().items():
        if name.endswith("_bearing"):
            w[:, :, part] = rng.uniform(-1.0, 1.0, (count, k, 1))
        elif name.endswith("_distance"):
            w[:, :, part] = rng.uniform(0.0, 1.0, (count, k, 1))
    actions = contract.feature_slices()["previous_action"]
    w[:, :, actions] = np.eye(contract.n_actions, dtype=np.float32)[rng.integers(0, contract.n_actions, (count, k))]
    return w


def check_parity(model: LoadedModel, onnx_path: Path, *, rollout: int = 8000, random: int = 4000, seed: int = 0) -> ParityReport:
    from runtime.policy import OnnxPolicy

    policy = OnnxPolicy(onnx_path)
    rng = np.random.default_rng(seed)
    k, f = CONTRACT_V1.window_shape
    windows = np.concatenate([rollout_windows(model, rollout, seed=seed), random_windows(random, rng)])
    with torch.inference_mode():
        q_torch = model.network(torch.from_numpy(windows)).numpy().astype(np.float64)
        # the network's own float32 rounding noise: torch float32 against torch float64
        net64 = copy.deepcopy(model.network).double()
        q_64 = net64(torch.from_numpy(windows.astype(np.float64))).numpy()
    torch_noise = float(np.abs(q_torch - q_64).max())
    # odd batch sizes on purpose: the batch dimension must be dynamic
    q_onnx = np.concatenate([policy.q_values(chunk) for chunk in np.array_split(windows, max(1, len(windows) // 997))])
    q_onnx = q_onnx.astype(np.float64)
    if policy.q_values(windows[:1]).shape != (1, 5):
        raise ExportError("the exported model does not run at batch 1")
    abs_diff = np.abs(q_torch - q_onnx)
    diff = float(abs_diff.max())
    row_scale = np.maximum(1.0, np.abs(q_torch).max(axis=1, keepdims=True))  # [N, 1]
    scaled = float((abs_diff / row_scale).max())
    a_t, a_o = q_torch.argmax(1), q_onnx.argmax(1)
    top2 = np.sort(q_torch, axis=1)[:, -2:]
    gap = top2[:, 1] - top2[:, 0]
    mismatch = a_t != a_o
    return ParityReport(
        windows=len(windows),
        rollout_windows=rollout,
        max_abs_diff=diff,
        max_scaled_diff=scaled,
        torch_float32_noise=torch_noise,
        argmax_agreement=float(1.0 - mismatch.mean()),
        argmax_mismatches_beyond_gap=int((mismatch & (gap > ARGMAX_GAP)).sum()),
    )


# the command lives in export.cli (it answers --help without torch); this name stays for old imports
from export.cli import main  # noqa: E402,F401


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

"""The deployed policy: an ONNX model run by onnxruntime, checked against the contract.

``OnnxPolicy(path)`` refuses, each with a one-line :class:`PolicyError`:

* a file that is missing, truncated or not ONNX;
* a model whose weights live in external data files (a robot gets one file);
* a model whose inputs/outputs are not exactly ``obs [batch, 4, 33]`` -> ``q [batch, 5]``;
* a model whose embedded contract differs from this runtime's (the message names the
  fields), or whose fingerprint does not match its own contract (tampered metadata);
* a model that is not the one exported, signed or pinned (:mod:`runtime.model_integrity`,
  an :class:`~runtime.model_integrity.IntegrityError`): ``expected_sha256`` (the whole
  file's, ``--model-sha256``) and, with ``swarm_key``, the export signature are checked on
  the bytes before anything parses them; the embedded digest after the contract check, so
  a model built for another contract says so first.

The session is single-threaded with spinning off (a Raspberry Pi beside firmware must
not have a core spun at 100 %) and is warmed up at load.
"""

from __future__ import annotations

import json
import logging
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract, contract_diff
from runtime.errors import ContractError, UnknownNameError
from runtime.model_integrity import check_digest, check_pin_and_signature, read_seal
from runtime.onnx_file import OnnxFileError, external_tensor_count

__all__ = ["OnnxPolicy", "PolicyError", "shipped_model_path", "shipped_tasks", "METADATA_KEYS"]

log = logging.getLogger(__name__)

INPUT_NAME = "obs"
OUTPUT_NAME = "q"
#: metadata_props keys written by swarm-export and read here
METADATA_KEYS = (
    "swarm.contract_version",
    "swarm.contract_fingerprint",
    "swarm.contract_json",
    "swarm.task",
    "swarm.toolkit_version",
    "swarm.training_summary",
)
#: written only for a learner other than the thesis' DDQN (absent: "ddqn" and "q_values"): which
#: learner made the network and what its 5 outputs are ("logits" of a PPO actor); the greedy action
#: is their argmax either way, so the runtime runs both alike
ALGO_KEY, OUTPUTS_KEY = "swarm.algo", "swarm.outputs"
#: what a network's outputs may be
OUTPUT_KINDS = ("q_values", "logits")


class PolicyError(ContractError):
    """A model file the runtime will not run."""


def shipped_tasks() -> tuple[str, ...]:
    root = resources.files("runtime").joinpath("models")
    if not root.is_dir():
        return ()
    return tuple(sorted(p.name.removesuffix(".onnx") for p in root.iterdir() if p.name.endswith(".onnx")))


def shipped_model_path(task: str) -> Path:
    """The ONNX policy shipped in the package for ``task``."""
    tasks = shipped_tasks()
    if task not in tasks:
        raise UnknownNameError(f"no shipped policy for task {task!r}; shipped: {', '.join(tasks) or 'none'}")
    return Path(str(resources.files("runtime").joinpath("models", f"{task}.onnx")))


class OnnxPolicy:
    """Greedy policy over contract windows, batch or single."""

    def __init__(self, path: str | Path, contract: Contract = CONTRACT_V1, *, threads: int = 1,
                 expected_sha256: str | None = None, swarm_key: bytes | None = None) -> None:
        self.path = Path(path)
        self.contract = contract
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            raise PolicyError(f"model file {self.path} does not exist") from None
        except IsADirectoryError:
            raise PolicyError(f"{self.path} is a folder, not an ONNX model file") from None
        seal = read_seal(data)
        check_pin_and_signature(data, seal, str(self.path), expected_sha256=expected_sha256, swarm_key=swarm_key)
        try:
            external = external_tensor_count(data)
        except OnnxFileError as exc:
            raise PolicyError(f"{self.path} is not a valid ONNX model ({exc}); is it truncated or another file type?") from None
        if external:
            raise PolicyError(
                f"{self.path} keeps {external} weight tensor(s) in external data files; "
                "export with all weights embedded (swarm-export does)"
            )
        self._session = self._make_session(data, threads)
        self.metadata: dict[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
        self._check_contract()
        check_digest(seal, str(self.path))
        self.task = self.metadata.get("swarm.task", "")
        self.algo = self.metadata.get(ALGO_KEY, "ddqn")
        self.outputs = self.metadata.get(OUTPUTS_KEY, "q_values")
        if self.outputs not in OUTPUT_KINDS:
            raise PolicyError(f"{self.path}: metadata {OUTPUTS_KEY} is {self.outputs!r}; this runtime runs "
                              f"{', '.join(OUTPUT_KINDS)} (greedy: their argmax)")
        self.contract_fingerprint = self.metadata["swarm.contract_fingerprint"]
        self._check_signature()
        self._input = np.zeros((1, *contract.window_shape), dtype=np.float32)
        self.q_values(self._input)  # warm-up: first run allocates

    # ---- checks ------------------------------------------------------------------------------
    def _check_contract(self) -> None:
        meta = self.metadata
        missing = [k for k in ("swarm.contract_fingerprint", "swarm.contract_json") if k not in meta]
        if missing:
            raise PolicyError(f"{self.path} carries no observation contract (missing metadata {', '.join(missing)}); export it with swarm-export")
        try:
            theirs = json.loads(meta["swarm.contract_json"])
        except json.JSONDecodeError:
            raise PolicyError(f"{self.path}: metadata swarm.contract_json is not valid JSON") from None
        mine = self.contract.to_dict()
        differ = contract_diff(mine, theirs)
        if differ:
            raise PolicyError(f"{self.path} was built for another contract; fields that differ from this runtime's: {', '.join(differ)}")
        if meta["swarm.contract_fingerprint"] != self.contract.fingerprint():
            raise PolicyError(
                f"{self.path}: contract fingerprint {meta['swarm.contract_fingerprint']} does not match its contract "
                f"({self.contract.fingerprint()}): the metadata was edited"
            )

    def _make_session(self, data: bytes, threads: int) -> Any:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        opts.log_severity_level = 3
        try:
            return ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types with multi-line text
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise PolicyError(f"{self.path}: onnxruntime cannot load it: {first}") from None

    def _check_signature(self) -> None:
        inputs = self._session.get_inputs()
        outputs = self._session.get_outputs()
        names_in = [i.name for i in inputs]
        names_out = [o.name for o in outputs]
        if names_in != [INPUT_NAME]:
            raise PolicyError(f"{self.path} has inputs {names_in}; a policy has exactly one input {INPUT_NAME!r}")
        if OUTPUT_NAME not in names_out:
            raise PolicyError(f"{self.path} has outputs {names_out}; a policy outputs {OUTPUT_NAME!r}")
        shape = inputs[0].shape
        k, f = self.contract.window_shape
        dynamic_batch = len(shape) == 3 and (shape[0] is None or isinstance(shape[0], str))
        if not dynamic_batch or list(shape[1:]) != [k, f]:
            raise PolicyError(f"{self.path}: input {INPUT_NAME!r} has shape {shape}; expected [batch, {k}, {f}] with a dynamic batch")
        if inputs[0].type != "tensor(float)":
            raise PolicyError(f"{self.path}: input {INPUT_NAME!r} is {inputs[0].type}; expected tensor(float)")
        self._output_index = names_out.index(OUTPUT_NAME)

    # ---- inference ---------------------------------------------------------------------------
    def q_values(self, windows: np.ndarray) -> np.ndarray:
        """Q-values ``[B, 5]`` for windows ``[B, 4, 33]`` (float32); a PPO actor's logits (``outputs``)."""
        x = np.ascontiguousarray(windows, dtype=np.float32)
        if x.ndim != 3 or x.shape[1:] != self.contract.window_shape:
            raise ContractError(f"windows must be [batch, {self.contract.history_k}, {self.contract.features_per_step}]; got {x.shape}")
        return self._session.run(None, {INPUT_NAME: x})[self._output_index]

    def act(self, window: np.ndarray) -> int:
        """Greedy action for one robot's window ``[4, 33]`` (or ``[1, 4, 33]``)."""
        w = np.asarray(window, dtype=np.float32)
        if w.ndim == 2:
            w = w[None]
        return int(np.argmax(self.q_values(w)[0]))

    def act_batch(self, windows: np.ndarray) -> np.ndarray:
        return np.argmax(self.q_values(windows), axis=1).astype(np.int64)

    requires: tuple[str, ...] = ("onnxruntime",)

    def describe(self) -> dict[str, Any]:
        """What a table records of this model (``runtime.policies.Policy``)."""
        return {"path": str(self.path), "task": self.task, "format": "onnx", "fingerprint": self.contract_fingerprint,
                "training_summary": self.training_summary}

    @property
    def training_summary(self) -> dict[str, Any]:
        try:
            return json.loads(self.metadata.get("swarm.training_summary", "{}"))
        except json.JSONDecodeError:
            return {}

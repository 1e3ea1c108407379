"""``swarm-export MODEL --target c99 -o DIR``: the folder, its files, the checks, the sealed manifest.

In order (every refusal comes before anything is written):

1. the output folder: a new or empty folder, or one holding only what an earlier C export
   wrote; any other file is refused unless ``--force`` (then it is left alone);
2. the source: a model.pt (exported to a temporary ONNX model, the parity reference) or an
   exported .onnx (checked as the runtime checks it: contract, seal); its network must be one
   the generator supports (:mod:`export.c99.network`);
3. ``--quantize int8``: per-output-channel int8, bias-corrected over calibration windows
   (twin rollouts with other seeds than the parity check's, and random windows);
4. the files (:mod:`export.c99.codegen`), then the host library, built with the Makefile's own
   command (:mod:`export.c99.toolchain`) when a C compiler is found;
5. the checks (:mod:`export.c99.checks`): network parity, feature equality; and the footprint;
6. the manifest (:mod:`runtime.policy_c_manifest`), sealed and, with ``--signing-key``, signed:
   written last, so a folder whose export was interrupted has no manifest and the runtime
   refuses it.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import runtime
from runtime.cli_args import EXIT_INTERNAL
from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.files import atomic_write_bytes, atomic_write_text
from runtime.model_integrity import file_sha256
from runtime.policy_c import CLibrary, CPolicy, cpu_features
from runtime.policy_c_manifest import (
    GENERATED_FILES,
    LIBRARY_NAME,
    MANIFEST_FORMAT,
    MANIFEST_KIND,
    MANIFEST_NAME,
    seal_manifest,
)
from export.c99.binding import FeatureBinding, random_robot_inputs
from export.c99.checks import FeatureEquality, NetworkParity, feature_equality, network_parity
from export.c99.codegen import generate_policy
from export.c99.footprint import Footprint, robot_state_bytes
from export.c99.network import LstmQNetworkWeights, QuantizedNetwork, quantize_network, weights_from_onnx, weights_from_torch
from export.c99.toolchain import (
    build_library,
    compiler_version,
    find_host_compiler,
    library_command,
    m4f_size,
    time_decisions,
)

__all__ = ["C99Options", "PolicySource", "C99Result", "prepare_folder", "load_source", "export_c99", "check_c99", "c99_main"]

log = logging.getLogger(__name__)

#: ``--quantize`` choices
QUANTIZE_CHOICES = ("none", "int8")
#: files besides the generated ones that an earlier export (or make) leaves in the folder
_OWN_FILES = frozenset({*GENERATED_FILES, MANIFEST_NAME, LIBRARY_NAME, "swarm_policy_m4.o"})
#: seeds of the int8 calibration windows: never the parity check's (seed 0)
_CALIBRATION_SEED = 1000
_CALIBRATION_ROLLOUT, _CALIBRATION_RANDOM = 2000, 1000
_PROBE_WINDOWS = 4


@dataclass(frozen=True)
class C99Options:
    quantize: str = "none"  # "none" (float32) or "int8"
    force: bool = False  # write into a folder that holds other files
    windows: int = 12000  # parity windows, two thirds from twin rollouts
    feature_inputs: int = 10000  # random one-robot inputs for the feature check
    timing_decisions: int = 20000
    swarm_key: bytes | None = None  # sign the manifest


@dataclass
class PolicySource:
    """What the C is generated from, and what it is checked against."""

    path: Path
    task: str
    weights: LstmQNetworkWeights
    onnx_path: Path  # the parity reference: the .onnx itself, or the .pt exported to a temporary file
    rollout_model: Any  # a training.model_io.LoadedModel whose network drives the twin for rollout windows
    training_summary: dict[str, Any]
    algo: str = "ddqn"  # the learner; another than DDQN is written into the manifest with what its outputs are
    outputs: str = "q_values"


@dataclass
class C99Result:
    folder: Path
    manifest: dict[str, Any]
    parity: NetworkParity | None
    features: FeatureEquality | None
    footprint: Footprint
    library_sha256: str | None
    network: LstmQNetworkWeights | QuantizedNetwork  # what the C computes (int8: QuantizedNetwork.dequantized())

    @property
    def ok(self) -> bool:
        return (self.parity is None or self.parity.ok) and (self.features is None or self.features.ok)


# ---- the folder and the source --------------------------------------------------------------------------
def prepare_folder(folder: Path, force: bool) -> Path:
    """Create ``folder`` or check it may be written into (see the module docstring)."""
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"-o {folder} is a file; --target c99 writes a folder")
    if not folder.exists():
        if not folder.parent.is_dir():
            raise ConfigError(f"cannot write {folder}: folder {folder.parent} does not exist")
        folder.mkdir()
        return folder
    others = sorted(p.name for p in folder.iterdir() if p.name not in _OWN_FILES)
    if others and not force:
        shown = ", ".join(others[:5]) + (f" and {len(others) - 5} more" if len(others) > 5 else "")
        raise ConfigError(f"{folder} exists and holds files swarm-export did not write ({shown}); give a new or "
                          "empty folder, or --force to write into it anyway (those files are left alone)")
    return folder


class _OnnxNetwork:
    """An ONNX policy in the place of a torch network, so ``rollout_windows`` can drive the twin with it."""

    def __init__(self, onnx_path: Path) -> None:
        from runtime.policy import OnnxPolicy

        self._policy = OnnxPolicy(onnx_path)

    def __call__(self, obs: Any) -> Any:
        import torch

        return torch.from_numpy(self._policy.q_values(obs.numpy()))


def load_source(path: Path, work: Path, contract: Contract = CONTRACT_V1) -> PolicySource:
    """A model.pt or an exported .onnx, with its parity reference (an ONNX file) ready in ``work``."""
    from runtime.policy import OnnxPolicy
    from training.model_io import LoadedModel, load_model

    if path.suffix.lower() == ".onnx":
        if not path.is_file():
            raise ConfigError(f"model file {path} does not exist")
        policy = OnnxPolicy(path, contract)  # the runtime's own checks: contract, seal, shapes
        weights = weights_from_onnx(path, contract)
        model = LoadedModel(path=path, task=policy.task, preset="", seed=0, network=_OnnxNetwork(path), config={},
                            contract=contract.to_dict(), metrics_summary={}, raw={})
        return PolicySource(path, policy.task, weights, path, model, policy.training_summary, policy.algo, policy.outputs)
    from export.onnx_export import export_onnx

    model = load_model(path, contract=contract)
    weights = weights_from_torch(model.network, contract)
    reference = export_onnx(model, work / "reference.onnx", contract=contract)
    return PolicySource(path, model.task, weights, reference, model, OnnxPolicy(reference, contract).training_summary,
                        model.algo, model.outputs)


def _parity_windows(source: PolicySource, count: int, *, seed: int) -> tuple[np.ndarray, int]:
    """Two thirds from twin rollouts of the policy, the rest random windows in the contract's ranges."""
    from export.onnx_export import random_windows, rollout_windows

    rollout = max(1, int(count * 2 / 3))
    windows = np.concatenate([rollout_windows(source.rollout_model, rollout, seed=seed),
                              random_windows(max(1, count - rollout), np.random.default_rng(seed))])
    return windows, rollout


def _calibration_windows(source: PolicySource) -> np.ndarray:
    from export.onnx_export import random_windows, rollout_windows

    return np.concatenate([rollout_windows(source.rollout_model, _CALIBRATION_ROLLOUT, seed=_CALIBRATION_SEED),
                           random_windows(_CALIBRATION_RANDOM, np.random.default_rng(_CALIBRATION_SEED))])


# ---- the checks -----------------------------------------------------------------------------------------
def _check_library(library: CLibrary, network: LstmQNetworkWeights | QuantizedNetwork, source: PolicySource,
                   options: C99Options) -> tuple[NetworkParity, FeatureEquality]:
    from runtime.policy import OnnxPolicy

    windows, rollout = _parity_windows(source, options.windows, seed=0)
    q_onnx = OnnxPolicy(source.onnx_path).q_values(windows)
    q_c = library.q_values(windows)
    fmt = "int8" if isinstance(network, QuantizedNetwork) else "float32"
    dequantized = network.dequantized().q_values(windows) if isinstance(network, QuantizedNetwork) else None
    parity = network_parity(q_c, q_onnx, source.weights.q_values(windows), weights_format=fmt, rollout_windows=rollout,
                            q_dequantized=dequantized)
    inputs = random_robot_inputs(options.feature_inputs, np.random.default_rng(0))
    features = feature_equality(FeatureBinding(library), inputs)
    return parity, features


def _timing_core() -> int | None:
    return sorted(os.sched_getaffinity(0))[-1] if hasattr(os, "sched_getaffinity") else None


def _footprint(folder: Path, network: LstmQNetworkWeights | QuantizedNetwork, weights_bytes: int, compiler: str | None,
               options: C99Options) -> Footprint:
    weights = network.source if isinstance(network, QuantizedNetwork) else network
    timing = None
    if compiler is not None:
        timing = time_decisions(folder, compiler, decisions=options.timing_decisions, core=_timing_core())
    return Footprint(
        weights_format="int8" if isinstance(network, QuantizedNetwork) else "float32",
        parameters=weights.parameter_count,
        weights_bytes=weights_bytes,
        flops_per_decision=weights.flops_per_decision(),
        robot_bytes=timing.robot_bytes if timing is not None else robot_state_bytes(),
        timing=timing,
        m4f=m4f_size(folder),
    )


def _probes(library: CLibrary, contract: Contract) -> dict[str, Any]:
    """Windows the runtime runs the library on at load, with the Q-values this build gave."""
    from export.onnx_export import random_windows

    windows = random_windows(_PROBE_WINDOWS, np.random.default_rng(7), contract)
    windows[0] = 0.0  # the all-zero window too
    return {"windows": windows.tolist(), "q": library.q_values(windows).astype(np.float64).tolist()}


# ---- the export -----------------------------------------------------------------------------------------
def export_c99(source_path: Path, folder: Path, options: C99Options = C99Options(),
               contract: Contract = CONTRACT_V1) -> C99Result:
    """Write, build, check and seal a C export of ``source_path`` into ``folder``."""
    if options.quantize not in QUANTIZE_CHOICES:
        raise ConfigError(f"--quantize must be one of {', '.join(QUANTIZE_CHOICES)}; got {options.quantize!r}")
    folder = prepare_folder(folder, options.force)
    with tempfile.TemporaryDirectory(prefix="swarm-export-c99-") as work:
        source = load_source(source_path, Path(work), contract)
        network: LstmQNetworkWeights | QuantizedNetwork = source.weights
        if options.quantize == "int8":
            network = quantize_network(source.weights, _calibration_windows(source))
        generated = generate_policy(network, task=source.task, source_name=source.path.name, contract=contract)
        (folder / MANIFEST_NAME).unlink(missing_ok=True)  # the old manifest must not describe the new files
        for name, text in generated.files.items():
            atomic_write_text(folder / name, text)
        compiler = find_host_compiler()
        library_record: dict[str, Any] | None = None
        parity = features = None
        probes: dict[str, Any] = {}
        if compiler is None:
            log.warning("no C compiler found (cc, gcc, clang): %s not built, parity and timing not checked; "
                        "build it with make -C %s", LIBRARY_NAME, folder)
        else:
            (folder / LIBRARY_NAME).unlink(missing_ok=True)
            library_path = build_library(folder, compiler)
            library = CLibrary(library_path, contract)
            parity, features = _check_library(library, network, source, options)
            probes = _probes(library, contract)
            library_record = {"sha256": file_sha256(library_path.read_bytes()),
                              "command": " ".join(library_command(compiler)), "compiler": compiler_version(compiler),
                              "machine": platform.machine(), "cpu_features": list(cpu_features())}
        footprint = _footprint(folder, network, generated.weights_bytes, compiler, options)
    weights = source.weights
    manifest = {
        "kind": MANIFEST_KIND,
        "format": MANIFEST_FORMAT,
        "task": source.task,
        "contract_version": contract.version,
        "contract_fingerprint": contract.fingerprint(),
        "contract_json": contract.to_json(),
        "toolkit_version": runtime.__version__,
        "training_summary": source.training_summary,
        "source": {"name": source.path.name, "sha256": file_sha256(source.path.read_bytes())},
        "network": weights.describe(),
        "weights": {"format": generated.weights_format, "sha256": generated.weights_sha256,
                    "bytes": generated.weights_bytes,
                    "calibration_windows": network.calibration_windows if isinstance(network, QuantizedNetwork) else 0},
        "identity": generated.identity,
        "files": {name: file_sha256(text.encode()) for name, text in generated.files.items()},
        "library": library_record,
        "probes": probes,
        "checks": {"parity": parity.to_dict() if parity else None, "features": features.to_dict() if features else None},
        "footprint": footprint.to_dict(),
    }
    if source.algo != "ddqn":  # as the ONNX metadata: a DDQN manifest keeps exactly its keys
        manifest.update(algo=source.algo, outputs=source.outputs)
    sealed = seal_manifest(manifest, options.swarm_key)
    atomic_write_bytes(folder / MANIFEST_NAME, (json.dumps(sealed, indent=1, sort_keys=True) + "\n").encode())
    return C99Result(folder, sealed, parity, features, footprint, library_record["sha256"] if library_record else None,
                     network)


def check_c99(source_path: Path, folder: Path, options: C99Options = C99Options(),
              contract: Contract = CONTRACT_V1) -> C99Result:
    """``--check``: an existing C export (as the runtime loads it) against its source; writes nothing."""
    policy = CPolicy(folder, contract, swarm_key=options.swarm_key)
    with tempfile.TemporaryDirectory(prefix="swarm-export-c99-") as work:
        source = load_source(source_path, Path(work), contract)
        if policy.metadata.get("weights", {}).get("format") == "int8":
            network: LstmQNetworkWeights | QuantizedNetwork = quantize_network(source.weights, _calibration_windows(source))
        else:
            network = source.weights
        parity, features = _check_library(policy.library, network, source, options)
        footprint = _footprint(folder, network, int(policy.metadata["weights"]["bytes"]), find_host_compiler(), options)
    return C99Result(folder, policy.metadata, parity, features, footprint,
                     file_sha256((folder / LIBRARY_NAME).read_bytes()), network)


# ---- the command ----------------------------------------------------------------------------------------
def c99_main(args: argparse.Namespace) -> int:
    """``swarm-export --target c99`` after argument parsing (``export.onnx_export.main`` dispatches here)."""
    key = None
    if args.signing_key is not None:
        from runtime.keys import load_signing_key

        key = load_signing_key(None, args.signing_key)
    folder = args.output if args.output is not None else args.model.with_name(args.model.stem + "_c99")
    if args.windows < 1:
        raise ConfigError(f"--windows must be >= 1; got {args.windows}")
    options = C99Options(quantize=args.quantize, force=args.force, windows=args.windows, swarm_key=key)
    if args.check:
        if not folder.is_dir():
            raise ConfigError(f"--check: {folder} does not exist; export first")
        result = check_c99(args.model, folder, options)
    else:
        result = export_c99(args.model, folder, options)
        files = ", ".join([*GENERATED_FILES, MANIFEST_NAME] + ([LIBRARY_NAME] if result.library_sha256 else []))
        signed = ", signed" if key is not None else ""
        print(f"wrote {folder}/ ({files}; task {result.manifest['task']}, contract "
              f"{result.manifest['contract_fingerprint']}, {result.manifest['weights']['format']} weights{signed})")
    if result.library_sha256 is not None:
        print(f"sha256 {result.library_sha256}  {folder / LIBRARY_NAME}  (swarm-runtime --model {folder} "
              "--model-sha256 takes this digest)")
    for report in (result.parity, result.features):
        if report is not None:
            print(report.text())
    print(result.footprint.text())
    if not result.ok:
        failed = [name for name, r in (("parity", result.parity), ("feature equality", result.features))
                  if r is not None and not r.ok]
        print(f"swarm-export: error: {' and '.join(failed)} check FAILED", file=sys.stderr)
        return EXIT_INTERNAL
    if result.parity is not None and result.parity.weights_format == "int8" and not result.parity.meets_int8_goal:
        log.warning("int8 weights change the greedy action on %.2f%% of the windows (goal: at most 1%%); "
                    "the float32 export keeps parity", 100 * (1 - result.parity.argmax_agreement))
    return 0

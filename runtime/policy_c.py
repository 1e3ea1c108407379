"""The deployed policy compiled from C: ``swarm-runtime --model DIR/`` runs ``DIR/libswarm_policy.so``.

``swarm-export --target c99`` writes the whole decision as C99 (:mod:`runtime.policy_c_manifest`
describes the folder); :class:`CPolicy` loads the compiled library with ``ctypes`` and
answers the same calls as :class:`runtime.policy.OnnxPolicy` (``act``, ``act_batch``,
``q_values``, ``task``, ``contract_fingerprint``), so the control loop cannot tell them
apart.  The loop still builds the features in Python (the contract's one code path); the
library runs the network.  No onnxruntime, no torch: the standard library and numpy.

``CPolicy(folder)`` refuses, each with one line (a :class:`~runtime.policy.PolicyError`, or
an :class:`~runtime.model_integrity.IntegrityError` for the integrity checks):

* a folder without the manifest (not a C export), or without the library (says how to build it);
* ``expected_sha256`` (``--model-sha256``): the library file's SHA-256, checked first;
* a manifest whose seal, or (with ``swarm_key``) signature, does not match;
* a manifest built for another contract (names the fields that differ);
* a generated source file (``swarm_policy.c``/``.h``) edited after export (when the sources are in
  the folder; the Makefile is the user's to adapt);
* a library that cannot be loaded here (another architecture), lacks the policy API, or
  whose compiled-in identity or probe Q-values differ from the manifest's.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import platform
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract, contract_diff
from runtime.errors import ContractError
from runtime.model_integrity import IntegrityError, file_sha256
from runtime.policy import PolicyError
from runtime.policy_c_manifest import (
    LIBRARY_NAME,
    MANIFEST_FORMAT,
    MANIFEST_KIND,
    MANIFEST_NAME,
    SOURCE_FILES,
    check_manifest_seal,
)

__all__ = ["CLibrary", "CPolicy", "identity_string", "cpu_features", "PROBE_TOLERANCE"]

log = logging.getLogger(__name__)

#: probe Q-values may differ from the export's build by this much, scaled by max(1, max |Q|):
#: a rebuild with other flags (FMA contraction, another libm) moves them by ~1e-6
PROBE_TOLERANCE = 1e-4


#: CPU flags (x86 /proc/cpuinfo "flags") a -march=native build may use; the others (hypervisor,
#: constant_tsc, ...) say nothing about which instructions run
_ISA_FLAG = re.compile(r"^(sse|ssse|avx|fma|f16c|bmi|popcnt|abm|lzcnt|movbe|aes|pclmul|adx|sha|vaes|vpclmul|gfni|amx)")


def cpu_features() -> tuple[str, ...]:
    """This CPU's instruction-set features (Linux /proc/cpuinfo), sorted; () where unknown."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "flags":
            return tuple(sorted(f for f in value.split() if _ISA_FLAG.match(f)))
        if key == "features":  # ARM: every entry is an instruction-set feature
            return tuple(sorted(value.split()))
    return ()


def identity_string(contract_version: str, contract_fingerprint: str, task: str, weights_format: str,
                    weights_sha256: str) -> str:
    """What ``swarm_policy_identity()`` of a generated library returns (one home for its format)."""
    return (f"contract={contract_version};fingerprint={contract_fingerprint};task={task};"
            f"weights={weights_format};weights_sha256={weights_sha256}")


class CLibrary:
    """A compiled ``swarm_policy`` loaded with ctypes: the network calls and the identity, no checks.

    ``swarm_policy_q(const float obs[4][33], float q[5])``, ``swarm_policy_act(obs)`` and
    ``swarm_policy_identity()`` are bound with plain pointers: a call costs the ctypes
    crossing (about a microsecond) plus the C itself.
    """

    REQUIRED = ("swarm_policy_q", "swarm_policy_act", "swarm_policy_identity")

    def __init__(self, path: str | Path, contract: Contract = CONTRACT_V1, *, data: bytes | None = None) -> None:
        """Load ``path`` -- exactly ``data`` when given (the bytes the caller already checked).

        The bytes are loaded from a private copy: what was hashed is what runs, even if the file
        changes meanwhile, and a library rebuilt at the same path is really loaded again (the
        dynamic loader would hand back the one it already holds under that name).
        """
        self.path = Path(path)
        self.contract = contract
        payload = data if data is not None else self.path.read_bytes()
        try:
            lib = self._load_private_copy(payload)
        except OSError:
            lib = None  # e.g. a temporary folder mounted noexec: load the file itself, if it still holds the bytes
        if lib is None:
            try:
                if self.path.read_bytes() != payload:
                    raise PolicyError(f"{self.path} changed while it was being loaded")
                lib = ctypes.CDLL(str(self.path.resolve()))
            except OSError as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise PolicyError(f"{self.path} cannot be loaded here ({first}); rebuild it on this machine with "
                                  f"make -C {self.path.parent}") from None
        missing = [name for name in self.REQUIRED if not hasattr(lib, name)]
        if missing:
            raise PolicyError(f"{self.path} lacks {', '.join(missing)}: it is not a library built from "
                              "swarm-export --target c99 sources")
        self._lib = lib
        lib.swarm_policy_q.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        lib.swarm_policy_q.restype = None
        lib.swarm_policy_act.argtypes = [ctypes.c_void_p]
        lib.swarm_policy_act.restype = ctypes.c_int
        lib.swarm_policy_identity.argtypes = []
        lib.swarm_policy_identity.restype = ctypes.c_char_p
        self._q_fn = lib.swarm_policy_q
        self._act_fn = lib.swarm_policy_act
        self._q_out = np.zeros(contract.n_actions, dtype=np.float32)

    @staticmethod
    def _load_private_copy(payload: bytes) -> ctypes.CDLL:
        with tempfile.TemporaryDirectory(prefix="swarm-policy-") as private:
            copy = Path(private) / LIBRARY_NAME
            copy.write_bytes(payload)
            return ctypes.CDLL(str(copy))  # stays mapped after the copy is removed

    @property
    def handle(self) -> ctypes.CDLL:
        """The ctypes library (tools bind the feature and window functions on it)."""
        return self._lib

    def identity(self) -> str:
        return self._lib.swarm_policy_identity().decode("ascii", "replace")

    def _window_array(self, window: np.ndarray) -> np.ndarray:
        w = np.ascontiguousarray(window, dtype=np.float32)
        if w.shape != self.contract.window_shape:
            raise ContractError(f"a window must be {list(self.contract.window_shape)}; got {list(w.shape)}")
        return w

    def q_one(self, window: np.ndarray) -> np.ndarray:
        """Q-values [5] for one window [4, 33] (a fresh array)."""
        w = self._window_array(window)
        self._q_fn(w.ctypes.data, self._q_out.ctypes.data)
        return self._q_out.copy()

    def act(self, window: np.ndarray) -> int:
        w = self._window_array(window)
        return int(self._act_fn(w.ctypes.data))

    def q_values(self, windows: np.ndarray) -> np.ndarray:
        """Q-values [B, 5] for windows [B, 4, 33], one C call per window."""
        x = np.ascontiguousarray(windows, dtype=np.float32)
        if x.ndim != 3 or x.shape[1:] != self.contract.window_shape:
            raise ContractError(f"windows must be [batch, {self.contract.history_k}, {self.contract.features_per_step}]; got {x.shape}")
        out = np.empty((x.shape[0], self.contract.n_actions), dtype=np.float32)
        base, stride = x.ctypes.data, x.strides[0]
        out_base, out_stride = out.ctypes.data, out.strides[0]
        for b in range(x.shape[0]):
            self._q_fn(base + b * stride, out_base + b * out_stride)
        return out


class CPolicy:
    """Greedy policy from a C export folder, checked like an ONNX model (see the module docstring)."""

    def __init__(self, folder: str | Path, contract: Contract = CONTRACT_V1, *,
                 expected_sha256: str | None = None, swarm_key: bytes | None = None) -> None:
        self.path = Path(folder)
        self.contract = contract
        if not self.path.is_dir():
            raise PolicyError(f"{self.path} is not a folder; a C policy is the folder swarm-export --target c99 wrote")
        manifest_path = self.path / MANIFEST_NAME
        library_path = self.path / LIBRARY_NAME
        if not manifest_path.is_file():
            raise PolicyError(f"{self.path} has no {MANIFEST_NAME}: it is not a folder written by "
                              "swarm-export --target c99 (give an .onnx file or such a folder)")
        if not library_path.is_file():
            raise PolicyError(f"{self.path} has no {LIBRARY_NAME}: build it with make -C {self.path} "
                              "(needs a C compiler), then start again")
        library_bytes = library_path.read_bytes()
        if expected_sha256 is not None and file_sha256(library_bytes) != expected_sha256:
            raise IntegrityError(f"{library_path} has SHA-256 {file_sha256(library_bytes)}, not the {expected_sha256} "
                                 "given with --model-sha256: it is not the library that was pinned")
        self.metadata = self._read_manifest(manifest_path)
        signed = check_manifest_seal(self.metadata, str(manifest_path), swarm_key)
        if swarm_key is not None and not signed:
            log.warning("%s carries no signature (export it with swarm-export --signing-key): anyone who can write "
                        "the folder can change the policy; pin the library with --model-sha256", manifest_path)
        self._check_contract(manifest_path)
        self._check_sources()
        self._check_build(library_path, library_bytes)
        self.task = str(self.metadata.get("task", ""))
        self.algo = str(self.metadata.get("algo", "ddqn"))  # what made the network (see runtime.policy.ALGO_KEY)
        self.outputs = str(self.metadata.get("outputs", "q_values"))  # greedy = their argmax either way
        self.contract_fingerprint = str(self.metadata["contract_fingerprint"])
        self.library = CLibrary(library_path, contract, data=library_bytes)
        self._check_identity(library_path)
        self._check_probes(library_path)
        log.info("C policy %s: task %s, %s weights sha256 %s, library sha256 %s%s", self.path, self.task,
                 self.metadata["weights"].get("format"), self.metadata["weights"].get("sha256"),
                 file_sha256(library_bytes), ", signed" if signed else "")

    # ---- checks ------------------------------------------------------------------------------
    @staticmethod
    def _read_manifest(path: Path) -> dict[str, Any]:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise PolicyError(f"{path} is not valid JSON: it is damaged or not a swarm-export manifest") from None
        if not isinstance(data, dict) or data.get("kind") != MANIFEST_KIND:
            raise PolicyError(f"{path} is not a swarm-export --target c99 manifest (kind {data.get('kind') if isinstance(data, dict) else None!r})")
        if not isinstance(data.get("format"), int) or data["format"] > MANIFEST_FORMAT:
            raise PolicyError(f"{path} has manifest format {data.get('format')!r}; this runtime reads formats up to "
                              f"{MANIFEST_FORMAT} (upgrade it)")
        return data

    def _check_contract(self, manifest_path: Path) -> None:
        try:
            theirs = json.loads(self.metadata["contract_json"])
        except (KeyError, TypeError, json.JSONDecodeError):
            raise PolicyError(f"{manifest_path} carries no readable observation contract") from None
        differ = contract_diff(self.contract.to_dict(), theirs)
        if differ:
            raise PolicyError(f"{self.path} was built for another contract; fields that differ from this runtime's: "
                              f"{', '.join(differ)}")
        if self.metadata.get("contract_fingerprint") != self.contract.fingerprint():
            raise PolicyError(f"{manifest_path}: contract fingerprint {self.metadata.get('contract_fingerprint')} does "
                              f"not match its contract ({self.contract.fingerprint()})")

    def _check_sources(self) -> None:
        digests = self.metadata.get("files", {})
        for name in SOURCE_FILES:
            source = self.path / name
            if not source.is_file():
                log.debug("%s is not in the folder (a deployment may carry only the library); not checked", name)
                continue
            if digests.get(name) != hashlib.sha256(source.read_bytes()).hexdigest():
                raise IntegrityError(f"{source} was changed after export: its SHA-256 is not the one in "
                                     f"{MANIFEST_NAME}; export again")

    def _check_build(self, library_path: Path, library_bytes: bytes) -> None:
        built = self.metadata.get("library") or {}
        if built.get("sha256") != file_sha256(library_bytes):
            log.warning("%s is not the build swarm-export made (rebuilt, or built with another compiler): the seal "
                        "covers the sources, not this binary; its identity and probe Q-values are checked below, "
                        "pin its bytes with --model-sha256", library_path)
            return
        # the export's own build is for the export machine's CPU (-march=native): running it on a CPU
        # without those instructions would kill the process, so refuse it in words first
        here = set(cpu_features())
        missing = sorted(set(built.get("cpu_features", ())) - here) if here else []
        machine = built.get("machine")
        if machine and machine != platform.machine():
            raise PolicyError(f"{library_path} was built for {machine}, this machine is {platform.machine()}: "
                              f"rebuild it here with make -C {self.path}")
        if missing:
            lacks = ", ".join(missing[:6]) + (" ..." if len(missing) > 6 else "")
            raise PolicyError(f"{library_path} was built for a CPU with {lacks}, which this one lacks: rebuild it "
                              f"here with make -C {self.path}")

    def _check_identity(self, library_path: Path) -> None:
        weights = self.metadata.get("weights", {})
        expected = identity_string(self.contract.version, self.contract.fingerprint(), str(self.metadata.get("task", "")),
                                   str(weights.get("format", "")), str(weights.get("sha256", "")))
        actual = self.library.identity()
        if actual != expected:
            raise IntegrityError(f"{library_path} was built from other sources than {MANIFEST_NAME} describes "
                                 f"(it says {actual!r}); rebuild it with make -C {self.path}")

    def _check_probes(self, library_path: Path) -> None:
        probes = self.metadata.get("probes") or {}
        try:
            windows = np.asarray(probes["windows"], dtype=np.float32)
            expected = np.asarray(probes["q"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise PolicyError(f"{self.path / MANIFEST_NAME} carries no probe windows") from None
        if windows.ndim != 3 or windows.shape[1:] != self.contract.window_shape or expected.shape != (len(windows), self.contract.n_actions):
            raise PolicyError(f"{self.path / MANIFEST_NAME}: probe windows or Q-values have the wrong shape")
        q = self.library.q_values(windows).astype(np.float64)  # also the warm-up
        scale = np.maximum(1.0, np.abs(expected).max(axis=1, keepdims=True))
        worst = float((np.abs(q - expected) / scale).max()) if len(windows) else 0.0
        if not worst <= PROBE_TOLERANCE:
            raise IntegrityError(f"{library_path} does not compute the exported policy: its Q-values on the probe "
                                 f"windows differ by {worst:.3g} (scaled; limit {PROBE_TOLERANCE:g}); rebuild it "
                                 f"with make -C {self.path}")

    # ---- inference ---------------------------------------------------------------------------
    def q_values(self, windows: np.ndarray) -> np.ndarray:
        """Q-values ``[B, 5]`` for windows ``[B, 4, 33]`` (float32)."""
        return self.library.q_values(windows)

    def act(self, window: np.ndarray) -> int:
        """Greedy action for one robot's window ``[4, 33]`` (or ``[1, 4, 33]``); ties to the lowest index."""
        w = np.asarray(window, dtype=np.float32)
        if w.ndim == 3 and w.shape[0] == 1:
            w = w[0]
        return self.library.act(w)

    def act_batch(self, windows: np.ndarray) -> np.ndarray:
        return np.argmax(self.q_values(windows), axis=1).astype(np.int64)

    requires: tuple[str, ...] = ("the folder's libswarm_policy.so, built here (make: a C compiler)",)

    def describe(self) -> dict[str, Any]:
        """What a table records of this export (``runtime.policies.Policy``)."""
        return {"path": str(self.path), "task": self.task, "format": "c99", "fingerprint": self.contract_fingerprint,
                "training_summary": self.training_summary}

    @property
    def training_summary(self) -> dict[str, Any]:
        summary = self.metadata.get("training_summary", {})
        return summary if isinstance(summary, dict) else {}

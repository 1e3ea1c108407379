"""What a C policy folder is (``swarm-export --target c99``): its files, its manifest, its seal.

A C export is a folder::

    swarm_policy.h  swarm_policy.c   the whole decision as dependency-free C99, weights as const arrays
    Makefile                         ``make`` builds libswarm_policy.so for this machine, ``make m4`` a Cortex-M4F object
    libswarm_policy.so               the host build (swarm-export builds it when it finds a C compiler)
    swarm_policy.json                the manifest: which policy the sources are, and what was checked

The manifest is the folder's identity, the counterpart of an ONNX model's metadata and seal
(:mod:`runtime.model_integrity`): the task, the contract (version, fingerprint, full JSON),
the SHA-256 of the weights as the C embeds them, the SHA-256 of every generated file, the
SHA-256 of the library the export built (when it built one), a few probe windows with the
Q-values that library gave, and the export's parity, feature and footprint figures.

Its seal (``seal``): ``sha256`` over the canonical JSON of everything else
(:func:`manifest_bytes`) and, with the swarm key, ``hmac_sha256`` under the model signing
key (:func:`runtime.model_integrity.model_signing_key`) over a label plus the same bytes.
Through the file digests it covers the sources and the export's own build.

What a compiled library can prove, and what the runtime checks (:class:`runtime.policy_c.CPolicy`):

* the sealed manifest and, with the key, its signature: the sources are the exported ones;
* the library's compiled-in identity (contract, task, weights digest) equals the manifest's:
  a library built from other sources says so;
* the probe windows give the manifest's Q-values: a library that computes something else
  (other weights, a broken build) is refused;
* the library is the export's own build when its SHA-256 is the manifest's; a rebuild
  (``make`` on the robot, another compiler) differs and is only logged -- a compiled binary
  cannot prove which sources it came from, so whoever deploys one pins its bytes with
  ``swarm-runtime --model-sha256`` (the digest swarm-export prints).
"""

from __future__ import annotations

import hashlib
import hmac
import json
from typing import Any

from runtime.model_integrity import IntegrityError, model_signing_key

__all__ = [
    "MANIFEST_NAME",
    "LIBRARY_NAME",
    "HEADER_NAME",
    "SOURCE_NAME",
    "MAKEFILE_NAME",
    "GENERATED_FILES",
    "SOURCE_FILES",
    "MANIFEST_KIND",
    "MANIFEST_FORMAT",
    "SEAL_KEY",
    "manifest_bytes",
    "seal_manifest",
    "check_manifest_seal",
]

MANIFEST_NAME = "swarm_policy.json"
LIBRARY_NAME = "libswarm_policy.so"
HEADER_NAME = "swarm_policy.h"
SOURCE_NAME = "swarm_policy.c"
MAKEFILE_NAME = "Makefile"
#: the files swarm-export writes into a C policy folder (the library is built from them)
GENERATED_FILES = (HEADER_NAME, SOURCE_NAME, MAKEFILE_NAME)
#: the generated files the runtime checks against the manifest (the Makefile is the user's to adapt)
SOURCE_FILES = (HEADER_NAME, SOURCE_NAME)
MANIFEST_KIND = "swarm-c99-policy"
MANIFEST_FORMAT = 1
SEAL_KEY = "seal"
#: domain separation: a manifest signature can never be taken for an ONNX model's
_SIGNATURE_LABEL = b"swarm-deploy c99 policy manifest v1\n"


def manifest_bytes(manifest: dict[str, Any]) -> bytes:
    """The bytes a manifest's seal covers: canonical JSON of every field but the seal."""
    body = {k: v for k, v in manifest.items() if k != SEAL_KEY}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def _signature(covered: bytes, swarm_key: bytes) -> str:
    return hmac.new(model_signing_key(swarm_key), _SIGNATURE_LABEL + covered, hashlib.sha256).hexdigest()


def seal_manifest(manifest: dict[str, Any], swarm_key: bytes | None = None) -> dict[str, Any]:
    """``manifest`` with its seal (the digest; the signature too with ``swarm_key``); any old seal replaced."""
    covered = manifest_bytes(manifest)
    seal = {"sha256": hashlib.sha256(covered).hexdigest()}
    if swarm_key is not None:
        seal["hmac_sha256"] = _signature(covered, swarm_key)
    return {**{k: v for k, v in manifest.items() if k != SEAL_KEY}, SEAL_KEY: seal}


def check_manifest_seal(manifest: dict[str, Any], name: str, swarm_key: bytes | None = None) -> bool:
    """Refuse a manifest whose digest or (with the key) signature does not match; True when it is signed.

    An unsigned manifest checked with a key is accepted (the caller warns, as for ONNX models).
    """
    seal = manifest.get(SEAL_KEY)
    if not isinstance(seal, dict) or not isinstance(seal.get("sha256"), str):
        raise IntegrityError(f"{name} carries no seal: it was not written by swarm-export --target c99")
    covered = manifest_bytes(manifest)
    if seal["sha256"].strip().lower() != hashlib.sha256(covered).hexdigest():
        raise IntegrityError(f"{name} was changed after export: its seal does not match its contents")
    signature = seal.get("hmac_sha256")
    if swarm_key is None or signature is None:
        return signature is not None
    if not hmac.compare_digest(_signature(covered, swarm_key), str(signature).strip().lower()):
        raise IntegrityError(f"{name}: its signature does not verify with this --signing-key: the policy was "
                             "changed after it was signed, or signed with another key")
    return True

"""Whether a policy file is the one that was exported: its digest, its signature, a pinned hash.

``swarm-export`` seals every model it writes: it appends to the ONNX ``metadata_props``

* ``swarm.model_sha256``: the SHA-256 (hex) of the file's *covered bytes*, and, when given
  the swarm key (``--signing-key``),
* ``swarm.model_hmac_sha256``: HMAC-SHA256 (hex) of the same covered bytes under a key
  derived from the swarm key (:func:`model_signing_key`).

The **covered bytes** are the file without those two entries: the whole ModelProto -- graph,
every weight, every other metadata entry (contract, task, training summary) -- with the
two top-level ``metadata_props`` fields (tag, length and content) cut out.  The exporter
serialises the model, hashes it, and appends the entries at the end, so cutting them out
gives back exactly the bytes it hashed; a tool that loads and saves the model unchanged
keeps the digest valid, any edit of a weight, a node or a metadata value breaks it.

What each check gives (``swarm-runtime``):

* the embedded digest, checked whenever present: catches edits and corruption by anyone
  who does not recompute it -- integrity, not authenticity (a file's own digest can be
  recomputed by whoever edits it);
* the signature, checked when the runtime has the swarm key: only a key holder can make
  one.  A model without a signature loads with a warning (older exports, test models); a
  model with a wrong one is refused;
* ``--model-sha256 HEX``: the SHA-256 of the *whole file* (what ``sha256sum`` and
  ``swarm-export`` print), pinned by whoever deploys it: refused on any difference.

Pure standard library: the runtime reads the protobuf wire format itself (ModelProto field
14 is ``metadata_props``, a StringStringEntryProto with ``key`` 1 and ``value`` 2), without
the ``onnx`` package.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from dataclasses import dataclass

from runtime.errors import ContractError

__all__ = [
    "DIGEST_KEY",
    "SIGNATURE_KEY",
    "IntegrityError",
    "ModelSeal",
    "file_sha256",
    "model_signing_key",
    "read_seal",
    "seal_model",
    "check_pin_and_signature",
    "check_digest",
    "parse_sha256",
]

log = logging.getLogger(__name__)

DIGEST_KEY = "swarm.model_sha256"
SIGNATURE_KEY = "swarm.model_hmac_sha256"
_SEAL_KEYS = (DIGEST_KEY, SIGNATURE_KEY)
_METADATA_PROPS = 14  # ModelProto field number
_ENTRY_KEY, _ENTRY_VALUE = 1, 2  # StringStringEntryProto field numbers
#: domain separation: the model key is never the MAVLink signing key itself
_MODEL_KEY_LABEL = b"swarm-deploy model signature v1"


class IntegrityError(ContractError):
    """A model file is not the one that was exported (or pinned, or signed)."""


@dataclass(frozen=True)
class ModelSeal:
    """What a model file says about itself, and the digest of its covered bytes."""

    covered_sha256: str
    digest: str | None  # the embedded swarm.model_sha256, if any
    signature: str | None  # the embedded swarm.model_hmac_sha256, if any
    covered: bytes  # the covered bytes themselves (for the signature check)


def file_sha256(data: bytes) -> str:
    """The SHA-256 of a whole file, hex (what ``sha256sum`` prints)."""
    return hashlib.sha256(data).hexdigest()


def model_signing_key(swarm_key: bytes) -> bytes:
    """The key model signatures use, derived from the swarm key (HMAC-SHA256 with a fixed label)."""
    return hmac.new(swarm_key, _MODEL_KEY_LABEL, hashlib.sha256).digest()


def parse_sha256(text: str, flag: str = "--model-sha256") -> str:
    """``text`` as 64 lower-case hex digits, or a ConfigError naming ``flag``."""
    from runtime.errors import ConfigError

    value = text.strip().lower()
    if len(value) != 64 or any(c not in "0123456789abcdef" for c in value):
        raise ConfigError(f"{flag} takes the 64 hex digits of a SHA-256 (sha256sum prints them); got {text!r}")
    return value


# ---- the protobuf wire format, top level only --------------------------------------------------
def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def _length_delimited(buf: bytes, pos: int) -> tuple[bytes, int]:
    length, start = _varint(buf, pos)
    if start + length > len(buf):
        raise ValueError("truncated field")
    return buf[start : start + length], start + length


def _skip(buf: bytes, pos: int, wire: int) -> int:
    if wire == 0:
        return _varint(buf, pos)[1]
    if wire == 1:
        return pos + 8
    if wire == 2:
        return _length_delimited(buf, pos)[1]
    if wire == 5:
        return pos + 4
    raise ValueError(f"unsupported wire type {wire}")


def _entry(payload: bytes) -> tuple[str, str]:
    """(key, value) of a StringStringEntryProto."""
    fields = {_ENTRY_KEY: b"", _ENTRY_VALUE: b""}
    pos = 0
    while pos < len(payload):
        tag, pos = _varint(payload, pos)
        if tag & 7 == 2 and tag >> 3 in fields:
            fields[tag >> 3], pos = _length_delimited(payload, pos)
        else:
            pos = _skip(payload, pos, tag & 7)
    return fields[_ENTRY_KEY].decode("utf-8", "replace"), fields[_ENTRY_VALUE].decode("utf-8", "replace")


def _seal_fields(data: bytes) -> tuple[list[tuple[int, int]], dict[str, list[str]]]:
    """Byte ranges of the top-level seal entries, and their values by key; ValueError if not protobuf."""
    spans: list[tuple[int, int]] = []
    values: dict[str, list[str]] = {}
    pos = 0
    while pos < len(data):
        start = pos
        tag, pos = _varint(data, pos)
        if tag >> 3 == _METADATA_PROPS and tag & 7 == 2:
            payload, pos = _length_delimited(data, pos)
            key, value = _entry(payload)
            if key in _SEAL_KEYS:
                spans.append((start, pos))
                values.setdefault(key, []).append(value)
        else:
            pos = _skip(data, pos, tag & 7)
        if pos > len(data):
            raise ValueError("truncated field")
    return spans, values


def _entry_bytes(key: str, value: str) -> bytes:
    def field(number: int, payload: bytes) -> bytes:
        return _encode_varint(number << 3 | 2) + _encode_varint(len(payload)) + payload

    return field(_METADATA_PROPS, field(_ENTRY_KEY, key.encode()) + field(_ENTRY_VALUE, value.encode()))


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


# ---- sealing and reading ------------------------------------------------------------------------
def read_seal(data: bytes) -> ModelSeal | None:
    """The seal of a model file's bytes; None if they are no protobuf (the ONNX checks say what is wrong)."""
    try:
        spans, values = _seal_fields(data)
    except ValueError:
        return None
    covered = bytearray()
    pos = 0
    for start, end in spans:
        covered += data[pos:start]
        pos = end
    covered += data[pos:]
    for key, found in values.items():
        if len(found) > 1:
            raise IntegrityError(f"the model carries {len(found)} {key} entries; a sealed model has one")
    return ModelSeal(
        covered_sha256=hashlib.sha256(covered).hexdigest(),
        digest=values.get(DIGEST_KEY, [None])[0],
        signature=values.get(SIGNATURE_KEY, [None])[0],
        covered=bytes(covered),
    )


def seal_model(data: bytes, swarm_key: bytes | None = None) -> bytes:
    """``data`` (a serialised ONNX model) with its digest, and its signature when given the swarm key.

    An existing seal is replaced (the covered bytes are what is sealed).
    """
    seal = read_seal(data)
    if seal is None:
        raise ValueError("not a serialised ONNX model (protobuf)")
    out = seal.covered + _entry_bytes(DIGEST_KEY, seal.covered_sha256)
    if swarm_key is not None:
        signature = hmac.new(model_signing_key(swarm_key), seal.covered, hashlib.sha256).hexdigest()
        out += _entry_bytes(SIGNATURE_KEY, signature)
    return out


# ---- checking -------------------------------------------------------------------------------------
def check_pin_and_signature(data: bytes, seal: ModelSeal | None, name: str, *, expected_sha256: str | None = None,
                            swarm_key: bytes | None = None) -> None:
    """The checks that need only the bytes (made before the model is parsed): the pinned hash, the signature."""
    if expected_sha256 is not None:
        actual = file_sha256(data)
        if actual != expected_sha256:
            raise IntegrityError(f"{name} has SHA-256 {actual}, not the {expected_sha256} given with --model-sha256: "
                                 "it is not the model that was pinned")
    if swarm_key is None or seal is None:
        return
    if seal.signature is None:
        log.warning("%s carries no signature (export it with swarm-export --signing-key): anyone who can write "
                    "the file can change the policy; pin it with --model-sha256", name)
        return
    expected = hmac.new(model_signing_key(swarm_key), seal.covered, hashlib.sha256).hexdigest()
    if not hmac.compare_digest(expected, seal.signature.strip().lower()):
        raise IntegrityError(f"{name}: its signature does not verify with this --signing-key: the model was "
                             "changed after it was signed, or signed with another key")


def check_digest(seal: ModelSeal | None, name: str) -> None:
    """The embedded digest, when there is one, must be the covered bytes' SHA-256."""
    if seal is None or seal.digest is None:
        return
    if seal.digest.strip().lower() != seal.covered_sha256:
        raise IntegrityError(f"{name} was changed after export (weights, graph or metadata): its embedded "
                             f"{DIGEST_KEY} does not match its contents")

"""A model is the one exported: its embedded digest, its signature under the swarm key, a pinned SHA-256.

The test policy is exported by ``swarm-export``'s own code path (sealed, unsigned); the
shipped models predate the seal and must keep loading.
"""

from __future__ import annotations

import hashlib
import logging

import onnx
import pytest

from runtime.model_integrity import (
    DIGEST_KEY,
    SIGNATURE_KEY,
    IntegrityError,
    file_sha256,
    model_signing_key,
    read_seal,
    seal_model,
)
from runtime.policy import OnnxPolicy, shipped_model_path, shipped_tasks

KEY = hashlib.sha256(b"swarm-deploy model integrity test key").digest()


def metadata(path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


def test_an_exported_model_carries_the_sha256_of_everything_but_its_seal(policy_model):
    data = policy_model.read_bytes()
    seal = read_seal(data)
    assert seal is not None and seal.digest == seal.covered_sha256 and seal.signature is None
    assert metadata(policy_model)[DIGEST_KEY] == seal.covered_sha256
    # the covered bytes are the model without the entry: what onnx itself serialises without it
    proto = onnx.load(str(policy_model))
    kept = [(p.key, p.value) for p in proto.metadata_props if p.key != DIGEST_KEY]
    del proto.metadata_props[:]
    for key, value in kept:
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    assert hashlib.sha256(proto.SerializeToString()).hexdigest() == seal.covered_sha256


def test_loading_and_saving_a_model_unchanged_keeps_its_digest_valid(policy_model, tmp_path):
    out = tmp_path / "resaved.onnx"
    onnx.save_model(onnx.load(str(policy_model)), str(out))
    OnnxPolicy(out)


def test_an_edited_weight_breaks_the_digest(policy_model, tmp_path):
    proto = onnx.load(str(policy_model))
    tensor = proto.graph.initializer[-1]
    values = onnx.numpy_helper.to_array(tensor).copy()
    values.flat[-1] = -values.flat[-1]
    tensor.CopyFrom(onnx.numpy_helper.from_array(values, tensor.name))
    out = tmp_path / "w.onnx"
    onnx.save_model(proto, str(out))
    with pytest.raises(IntegrityError, match="changed after export"):
        OnnxPolicy(out)


def test_a_signed_model_verifies_with_the_swarm_key_and_not_with_another(policy_model, tmp_path, caplog):
    signed = tmp_path / "signed.onnx"
    signed.write_bytes(seal_model(policy_model.read_bytes(), KEY))
    assert set(metadata(signed)) >= {DIGEST_KEY, SIGNATURE_KEY}
    OnnxPolicy(signed, swarm_key=KEY)
    OnnxPolicy(signed)  # without the key only the digest is checked
    with pytest.raises(IntegrityError, match="signature does not verify"):
        OnnxPolicy(signed, swarm_key=bytes(32))
    # an edited task label: the copied signature does not cover it
    proto = onnx.load(str(signed))
    for entry in proto.metadata_props:
        if entry.key == "swarm.task":
            entry.value = "chain"
    edited = tmp_path / "edited.onnx"
    onnx.save_model(proto, str(edited))
    with pytest.raises(IntegrityError, match="signature does not verify"):
        OnnxPolicy(edited, swarm_key=KEY)
    # a forger who also recomputes the digest (dropping the signature) gets an unsigned model: warned
    forged = tmp_path / "forged.onnx"
    forged.write_bytes(seal_model(edited.read_bytes()))
    with caplog.at_level(logging.WARNING):
        OnnxPolicy(forged, swarm_key=KEY)
    assert any("carries no signature" in r.getMessage() for r in caplog.records)
    assert model_signing_key(KEY) != KEY


def test_a_pinned_sha256_refuses_any_other_file(policy_model, tmp_path):
    digest = file_sha256(policy_model.read_bytes())
    OnnxPolicy(policy_model, expected_sha256=digest)
    with pytest.raises(IntegrityError, match="not the model that was pinned"):
        OnnxPolicy(policy_model, expected_sha256="f" * 64)


def test_two_digest_entries_are_refused(policy_model, tmp_path):
    data = policy_model.read_bytes()
    doubled = tmp_path / "doubled.onnx"
    doubled.write_bytes(seal_model(data) + data[len(read_seal(data).covered):])
    with pytest.raises(IntegrityError, match="2 swarm.model_sha256 entries"):
        OnnxPolicy(doubled)


@pytest.mark.parametrize("task", shipped_tasks())
def test_the_shipped_models_predate_the_seal_and_still_load(task):
    path = shipped_model_path(task)
    assert read_seal(path.read_bytes()).digest is None
    assert OnnxPolicy(path).task == task

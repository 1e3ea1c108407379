"""swarm-export --target c99 on bad input, and what the runtime's C backend refuses (runtime.policy_c)."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from export.c99.network import UnsupportedNetworkError, weights_from_torch
from export.onnx_export import main as export_main
from runtime.cli import main as runtime_main
from runtime.contract import CONTRACT_V1
from runtime.model_integrity import IntegrityError
from runtime.policy import OnnxPolicy, PolicyError
from runtime.policy_c import CPolicy
from runtime.policy_c_manifest import LIBRARY_NAME, MANIFEST_NAME, SOURCE_NAME, seal_manifest
from export.c99.toolchain import find_host_compiler
from tests.support.c99 import make_c_export
from tests.support.keys import write_key_file
from tests.support.policies import make_test_model

pytestmark = pytest.mark.skipif(find_host_compiler() is None, reason="needs a host C compiler (cc, gcc or clang)")


@pytest.fixture(scope="module")
def test_onnx(tmp_path_factory) -> Path:
    return make_test_model(tmp_path_factory.mktemp("models") / "varied.onnx", seed=4)


@pytest.fixture(scope="module")
def export_folder(test_onnx, tmp_path_factory) -> Path:
    return make_c_export(test_onnx, tmp_path_factory.mktemp("c99") / "varied").folder


@pytest.fixture
def folder_copy(export_folder, tmp_path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(export_folder, copy)
    return copy


def _export(args, capsys) -> tuple[int, str, str]:
    code = export_main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip()


def _rewrite_manifest(folder: Path, edit) -> None:
    manifest = json.loads((folder / MANIFEST_NAME).read_text())
    edit(manifest)
    (folder / MANIFEST_NAME).write_text(json.dumps(seal_manifest(manifest)))  # resealed: only the content check is left


# ---- swarm-export: bad input is one line and exit 2 -------------------------------------------------------
def test_an_unknown_target_is_refused_naming_the_known_ones(test_onnx, tmp_path, capsys):
    code, _, err = _export([test_onnx, "--target", "rust", "-o", tmp_path / "out"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("swarm-export: error: ")
    assert "'onnx'" in err and "'c99'" in err and not (tmp_path / "out").exists()


def test_a_folder_holding_other_files_is_refused_unless_force(test_onnx, tmp_path, capsys):
    out = tmp_path / "firmware"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code, _, err = _export([test_onnx, "--target", "c99", "-o", out, "--windows", "200"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "notes.txt" in err and "--force" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    code, printed, err = _export([test_onnx, "--target", "c99", "-o", out, "--windows", "200", "--force"], capsys)
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "mine" and (out / LIBRARY_NAME).is_file()
    assert "parity (float32 C against the ONNX model) over 200 windows" in printed and "features over" in printed
    assert "footprint (float32 weights" in printed and "decision p50" in printed
    # a folder holding only an earlier C export is written again without --force
    (out / "notes.txt").unlink()
    code, _, err = _export([test_onnx, "--target", "c99", "-o", out, "--windows", "200", "--quantize", "int8"], capsys)
    assert code == 0, err
    assert json.loads((out / MANIFEST_NAME).read_text())["weights"]["format"] == "int8"


def test_other_bad_arguments_are_one_line(test_onnx, tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = {
        "output is a file": ([test_onnx, "--target", "c99", "-o", a_file], "is a file"),
        "no parent": ([test_onnx, "--target", "c99", "-o", tmp_path / "no" / "dir"], "does not exist"),
        "missing model": ([tmp_path / "missing.onnx", "--target", "c99", "-o", tmp_path / "x"], "does not exist"),
        "quantize with onnx": ([test_onnx, "--quantize", "int8"], "--target c99 only"),
        "bad quantize": ([test_onnx, "--target", "c99", "--quantize", "int4"], "invalid choice"),
    }
    for name, (argv, needle) in cases.items():
        code, _, err = _export(argv, capsys)
        assert code == 2 and len(err.splitlines()) == 1 and needle in err, f"{name}: {err!r}"


def _flat_onnx_policy(path: Path) -> Path:
    """A policy the runtime accepts (names, shapes, contract) whose network is Flatten -> Gemm: no LSTM."""
    weight = helper.make_tensor("W", TensorProto.FLOAT, [5, 132], np.zeros(5 * 132, np.float32).tolist())
    bias = helper.make_tensor("b", TensorProto.FLOAT, [5], [0.0] * 5)
    graph = helper.make_graph(
        [helper.make_node("Flatten", ["obs"], ["flat"], axis=1), helper.make_node("Gemm", ["flat", "W", "b"], ["q"], transB=1)],
        "flat", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 4, 33])],
        [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", 5])], [weight, bias])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in {"swarm.contract_fingerprint": CONTRACT_V1.fingerprint(), "swarm.contract_json": CONTRACT_V1.to_json(),
                       "swarm.task": "dispersion"}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save_model(model, str(path))
    OnnxPolicy(path)  # a valid policy for the runtime: only the C generator refuses it
    return path


def test_a_network_the_generator_does_not_support_is_refused_naming_what_it_supports(tmp_path, capsys):
    flat = _flat_onnx_policy(tmp_path / "flat.onnx")
    code, _, err = _export([flat, "--target", "c99", "-o", tmp_path / "out"], capsys)
    assert code == 2 and len(err.splitlines()) == 1
    assert "flat.onnx holds 0 LSTM node(s)" in err and "supports one forward LSTM layer" in err
    assert not any((tmp_path / "out").iterdir())


def test_torch_networks_other_than_an_lstm_and_linear_head_are_refused():
    import torch
    from torch import nn

    class GruNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.GRU(33, 50, batch_first=True)
            self.head = nn.Sequential(nn.Linear(50, 5))

    class TwoLayers(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.LSTM(33, 50, num_layers=2, batch_first=True)
            self.head = nn.Sequential(nn.Linear(50, 5))

    class TanhHead(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.LSTM(33, 50, batch_first=True)
            self.head = nn.Sequential(nn.Linear(50, 50), nn.Tanh(), nn.Linear(50, 5))

    with torch.no_grad():
        for net in (GruNet(), TwoLayers(), TanhHead()):
            with pytest.raises(UnsupportedNetworkError, match="supports one forward LSTM layer"):
                weights_from_torch(net)


def test_the_runtime_refuses_a_folder_without_its_library_saying_how_to_build_it(folder_copy, capsys):
    (folder_copy / LIBRARY_NAME).unlink()
    code = runtime_main(["--robot-id", "1", "--model", str(folder_copy)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert f"has no {LIBRARY_NAME}: build it with make -C {folder_copy}" in err


def test_check_verifies_an_existing_export_against_its_source(test_onnx, export_folder, capsys):
    code, printed, err = _export([test_onnx, "--target", "c99", "-o", export_folder, "--check", "--windows", "200"], capsys)
    assert code == 0, err
    assert "parity (float32 C against the ONNX model)" in printed and "wrote" not in printed


# ---- the C backend's integrity checks --------------------------------------------------------------------
def test_the_c_backend_acts_as_the_onnx_policy(export_folder, test_onnx):
    policy, onnx_policy = CPolicy(export_folder), OnnxPolicy(test_onnx)
    windows = np.random.default_rng(0).uniform(0, 1, (300, 4, 33)).astype(np.float32)
    np.testing.assert_array_equal(policy.act_batch(windows), onnx_policy.act_batch(windows))
    assert policy.act(windows[5]) == onnx_policy.act(windows[5]) == policy.act(windows[5:6])
    assert policy.task == "dispersion" and policy.contract_fingerprint == CONTRACT_V1.fingerprint()


def test_the_c_backend_needs_neither_torch_nor_onnxruntime(export_folder):
    code = textwrap.dedent(f"""
        import sys
        for name in ("torch", "onnxruntime", "onnx"):
            sys.modules[name] = None
        import numpy as np
        from runtime.policy_c import CPolicy
        policy = CPolicy({str(export_folder)!r})
        print(policy.act(np.zeros((4, 33), np.float32)))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() in {"0", "1", "2", "3", "4"}


def test_an_edited_source_or_manifest_is_refused(folder_copy):
    makefile = folder_copy / "Makefile"
    makefile.write_text(makefile.read_text().replace("-march=native", "-march=x86-64-v2"))
    CPolicy(folder_copy)  # the Makefile is the user's to adapt (another CPU, another compiler)
    source = folder_copy / SOURCE_NAME
    source.write_text(source.read_text() + "\n/* an edit */\n")
    with pytest.raises(IntegrityError, match="swarm_policy.c was changed after export"):
        CPolicy(folder_copy)
    manifest = json.loads((folder_copy / MANIFEST_NAME).read_text())
    manifest["task"] = "chain"
    (folder_copy / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(IntegrityError, match="changed after export: its seal does not match"):
        CPolicy(folder_copy)


def test_a_resealed_manifest_that_lies_is_caught_by_the_library_itself(folder_copy):
    def other_q(manifest):
        manifest["probes"]["q"][1][2] += 0.5

    _rewrite_manifest(folder_copy, other_q)
    with pytest.raises(IntegrityError, match="does not compute the exported policy"):
        CPolicy(folder_copy)


def test_a_manifest_for_another_contract_or_cpu_is_refused(export_folder, tmp_path):
    def other_contract(manifest):
        contract = json.loads(manifest["contract_json"])
        contract["tau_s"] = 0.1
        manifest["contract_json"] = json.dumps(contract)

    def other_cpu(manifest):
        manifest["library"]["cpu_features"] = manifest["library"]["cpu_features"] + ["avx9000"]

    for edit, error, needle in ((other_contract, PolicyError, "fields that differ from this runtime's: tau_s"),
                                (other_cpu, PolicyError, "built for a CPU with avx9000, which this one lacks")):
        folder = tmp_path / edit.__name__
        shutil.copytree(export_folder, folder)
        _rewrite_manifest(folder, edit)
        with pytest.raises(error, match=needle):
            CPolicy(folder)


def test_a_library_built_from_other_sources_is_refused(folder_copy, tmp_path, caplog):
    other = make_c_export(make_test_model(tmp_path / "other.onnx", seed=9), tmp_path / "other").folder
    shutil.copy(other / LIBRARY_NAME, folder_copy / LIBRARY_NAME)
    with caplog.at_level(logging.WARNING), pytest.raises(IntegrityError, match="built from other sources"):
        CPolicy(folder_copy)
    assert "not the build swarm-export made" in caplog.text


def test_no_manifest_or_not_a_folder_is_refused(folder_copy, tmp_path):
    with pytest.raises(PolicyError, match="is not a folder"):
        CPolicy(folder_copy / LIBRARY_NAME)
    (folder_copy / MANIFEST_NAME).unlink()
    with pytest.raises(PolicyError, match="not a folder written by swarm-export --target c99"):
        CPolicy(folder_copy)


def test_signature_and_pinned_library(test_onnx, tmp_path, caplog):
    import hashlib

    key_file = write_key_file(tmp_path / "swarm.key")
    key = key_file.read_bytes()
    signed = make_c_export(test_onnx, tmp_path / "signed", swarm_key=key).folder
    library_sha = hashlib.sha256((signed / LIBRARY_NAME).read_bytes()).hexdigest()
    CPolicy(signed, swarm_key=key, expected_sha256=library_sha)
    with pytest.raises(IntegrityError, match="signature does not verify"):
        CPolicy(signed, swarm_key=bytes(32))
    with pytest.raises(IntegrityError, match="not the library that was pinned"):
        CPolicy(signed, expected_sha256="0" * 64)
    unsigned = make_c_export(test_onnx, tmp_path / "unsigned").folder
    with caplog.at_level(logging.WARNING):
        CPolicy(unsigned, swarm_key=key)
    assert "carries no signature" in caplog.text


def test_an_output_folder_given_relative_to_the_working_directory_exports(test_onnx, tmp_path, monkeypatch, capsys):
    # the compiler runs in temporary folders: a relative -o must still name the user's folder
    monkeypatch.chdir(tmp_path)
    code, out, err = _export([test_onnx, "--target", "c99", "-o", "policy_c/"], capsys)
    assert code == 0, err
    assert (tmp_path / "policy_c" / LIBRARY_NAME).is_file() and (tmp_path / "policy_c" / SOURCE_NAME).is_file()
    assert "time: on this machine" in out

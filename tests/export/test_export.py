"""swarm-export and the runtime's ONNX policy: parity, metadata, refusals, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.onnx_export import check_parity, export_onnx, main as export_main
from runtime.contract import CONTRACT_V1
from runtime.policy import OnnxPolicy, PolicyError
from training.algorithm import DQNConfig
from training.config import ReplayConfig, RunnerConfig, StageConfig, TrainConfig
from training.model_io import load_model
from training.runner import Trainer


@pytest.fixture(scope="module")
def model_pt(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    config = TrainConfig(
        task="dispersion",
        seed=5,
        stages=(StageConfig(robots=3, episodes=2, steps_per_episode=25, initial_temperature=1.0, learning_rate=1e-3),),
        learner=DQNConfig(batch_size=32, optimizer="adam"),
        replay=ReplayConfig(capacity=1000),
        runner=RunnerConfig(end_on_collision=False),
    )
    return Trainer(config, out).run()


@pytest.fixture(scope="module")
def model_onnx(model_pt, tmp_path_factory) -> Path:
    return export_onnx(load_model(model_pt), tmp_path_factory.mktemp("onnx") / "model.onnx")


def test_export_has_fixed_names_dynamic_batch_and_contract_metadata(model_onnx):
    proto = onnx.load(str(model_onnx))
    onnx.checker.check_model(proto, full_check=True)
    assert [i.name for i in proto.graph.input] == ["obs"] and [o.name for o in proto.graph.output] == ["q"]
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [4, 33]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["swarm.contract_fingerprint"] == CONTRACT_V1.fingerprint()
    assert json.loads(meta["swarm.contract_json"])["feature_layout"]["previous_action"] == [28, 33]
    assert meta["swarm.task"] == "dispersion"
    assert json.loads(meta["swarm.training_summary"])["seed"] == 5
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in proto.graph.initializer)
    policy = OnnxPolicy(model_onnx)
    for batch in (1, 7, 300):
        assert policy.q_values(np.zeros((batch, 4, 33), np.float32)).shape == (batch, 5)


@pytest.mark.slow
def test_parity_on_twin_rollouts(model_pt, model_onnx):
    report = check_parity(load_model(model_pt), model_onnx, rollout=8000, random=2000)
    assert report.windows == 10000
    assert report.ok, report.text()
    assert report.argmax_agreement > 0.999


def test_policy_act_matches_torch_argmax(model_pt, model_onnx):
    model = load_model(model_pt)
    policy = OnnxPolicy(model_onnx)
    windows = np.random.default_rng(0).uniform(0, 1, (50, 4, 33)).astype(np.float32)
    with torch.inference_mode():
        expected = model.network(torch.from_numpy(windows)).numpy().argmax(1)
    np.testing.assert_array_equal(policy.act_batch(windows), expected)
    assert policy.act(windows[3]) == expected[3]


def _edited(model_onnx: Path, tmp_path: Path, edit) -> Path:
    proto = onnx.load(str(model_onnx))
    meta = {p.key: p for p in proto.metadata_props}
    edit(meta)
    out = tmp_path / "edited.onnx"
    onnx.save_model(proto, str(out))
    return out


def test_a_tampered_contract_field_is_refused_by_name(model_onnx, tmp_path):
    def bump_age(meta):
        contract = json.loads(meta["swarm.contract_json"].value)
        contract["max_message_age_s"] = 5.0
        meta["swarm.contract_json"].value = json.dumps(contract)

    with pytest.raises(PolicyError, match="fields that differ.*max_message_age_s"):
        OnnxPolicy(_edited(model_onnx, tmp_path, bump_age))


def test_an_edited_fingerprint_is_refused(model_onnx, tmp_path):
    def fake(meta):
        meta["swarm.contract_fingerprint"].value = "0" * 16

    with pytest.raises(PolicyError, match="fingerprint .* does not match"):
        OnnxPolicy(_edited(model_onnx, tmp_path, fake))


def test_a_model_with_external_data_is_refused(model_onnx, tmp_path):
    proto = onnx.load(str(model_onnx))
    out = tmp_path / "ext.onnx"
    onnx.save_model(proto, str(out), save_as_external_data=True, all_tensors_to_one_file=True, location="ext.data", size_threshold=0)
    with pytest.raises(PolicyError, match="external data"):
        OnnxPolicy(out)


@pytest.mark.parametrize("content", [b"", b"hello, not a model\n" * 10, "truncate"])
def test_truncated_or_foreign_files_give_one_line_errors(model_onnx, tmp_path, content):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(model_onnx.read_bytes()[:300] if content == "truncate" else content)
    with pytest.raises(PolicyError) as info:
        OnnxPolicy(bad)
    assert "\n" not in str(info.value) and "bad.onnx" in str(info.value)


def test_missing_model_file(tmp_path):
    with pytest.raises(PolicyError, match="does not exist"):
        OnnxPolicy(tmp_path / "nope.onnx")


def _run_export(args, capsys) -> tuple[int, str]:
    code = export_main([str(a) for a in args])
    return code, capsys.readouterr().err.strip()


def test_export_bad_input_is_one_line_and_exit_2(model_pt, tmp_path, capsys):
    code, err = _run_export([tmp_path / "missing.pt"], capsys)
    assert code == 2 and "does not exist" in err and len(err.splitlines()) == 1
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    code, err = _run_export([junk], capsys)
    assert code == 2 and "not a model checkpoint" in err and len(err.splitlines()) == 1
    state = torch.load(model_pt, weights_only=True)
    state["format"] = 99
    newer = tmp_path / "newer.pt"
    torch.save(state, newer)
    code, err = _run_export([newer], capsys)
    assert code == 2 and "format 99" in err and len(err.splitlines()) == 1
    code, err = _run_export([model_pt, "-o", tmp_path / "no" / "such" / "dir" / "m.onnx"], capsys)
    assert code == 2 and "does not exist" in err and len(err.splitlines()) == 1


def test_export_seals_the_model_signs_it_with_the_swarm_key_and_prints_the_file_sha256(model_pt, tmp_path, capsys):
    import hashlib

    from runtime.model_integrity import DIGEST_KEY, SIGNATURE_KEY, IntegrityError
    from tests.support.keys import write_key_file

    key_file = write_key_file(tmp_path / "swarm.key")
    out = tmp_path / "signed.onnx"
    code = export_main([str(model_pt), "-o", str(out), "--signing-key", str(key_file), "--windows", "300"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    assert f"sha256 {digest}  {out}  (sealed;" in printed
    meta = {p.key for p in onnx.load(str(out)).metadata_props}
    assert {DIGEST_KEY, SIGNATURE_KEY} <= meta
    key = key_file.read_bytes()
    OnnxPolicy(out, swarm_key=key, expected_sha256=digest)
    with pytest.raises(IntegrityError):
        OnnxPolicy(out, swarm_key=bytes(32))


@pytest.mark.slow
def test_swarm_eval_on_onnx_needs_no_torch_and_matches_the_pt(model_pt, model_onnx, tmp_path):
    from training.cli import eval_main

    pt_json = tmp_path / "pt.json"
    assert eval_main(["--model", str(model_pt), "--robots", "3-4", "--tests", "2", "--max-steps", "120", "--json", str(pt_json)]) == 0
    onnx_json = tmp_path / "onnx.json"
    # a Python where importing torch fails: evaluation of the ONNX model must not need it
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["torch"] = None
        from training.cli import eval_main
        rc = eval_main(["--model", {str(model_onnx)!r}, "--robots", "3-4", "--tests", "2", "--max-steps", "120", "--json", {str(onnx_json)!r}])
        assert "torch" not in sys.modules or sys.modules["torch"] is None
        sys.exit(rc)
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    a = json.loads(pt_json.read_text())["rows"]
    b = json.loads(onnx_json.read_text())["rows"]
    assert a == b


def test_export_says_what_it_is_doing_during_the_parity_check_unless_quiet(model_pt, tmp_path, capsys):
    assert export_main([str(model_pt), "-o", str(tmp_path / "a.onnx"), "--windows", "30"]) == 0
    assert "swarm-export: checking parity with torch over 30 windows" in capsys.readouterr().err
    assert export_main([str(model_pt), "-o", str(tmp_path / "b.onnx"), "--windows", "30", "-q"]) == 0
    assert "checking parity" not in capsys.readouterr().err

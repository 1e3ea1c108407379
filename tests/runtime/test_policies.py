"""One door for policies: every ``--model`` form opens through ``runtime.policies.open_policy``.

Each form answers the ``Policy`` Protocol (act, act_batch, describe, requires); anything else is
one line naming every form.  A C export of the shipped policy acts as its ONNX does.
"""

from __future__ import annotations

import numpy as np
import pytest

import runtime.policies
from runtime.errors import ConfigError
from runtime.policies import MODEL_FORMS, open_policy
from runtime.policy import shipped_model_path


def _windows(n: int = 64) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(0.0, 1.0, size=(n, 4, 33)).astype(np.float32)


@pytest.mark.parametrize("form", ["shipped", "onnx", "rule", pytest.param("c99", marks=pytest.mark.slow)])
def test_every_model_form_opens_to_one_protocol(form, request):
    spec = {"shipped": None, "onnx": shipped_model_path("dispersion"), "rule": "rule:dispersion:spacing_m=0.3"}.get(form)
    if form == "c99":
        spec = request.getfixturevalue("shipped_c_export")
    policy = open_policy(spec, task="dispersion")
    info = policy.describe()
    assert policy.task == info["task"] == "dispersion"
    assert info["format"] == {"shipped": "onnx"}.get(form, form)
    assert isinstance(policy.requires, tuple)
    actions = policy.act_batch(_windows())
    assert actions.shape == (64,) and actions.dtype == np.int64 and set(actions.tolist()) <= set(range(5))
    assert policy.act(_windows(1)[0]) == int(actions[0])


@pytest.mark.slow  # the C export builds once (~15 s on a loaded machine)
def test_a_c_export_acts_as_the_onnx_it_was_exported_from(shipped_c_export):
    onnx, c99 = open_policy(shipped_model_path("dispersion")), open_policy(shipped_c_export)
    windows = _windows(500)
    np.testing.assert_array_equal(c99.act_batch(windows), onnx.act_batch(windows))
    assert c99.describe()["fingerprint"] == onnx.describe()["fingerprint"]


def test_what_is_no_model_is_one_line_naming_every_form(tmp_path, monkeypatch):
    with pytest.raises(ConfigError) as missing:
        open_policy(tmp_path / "gone.onnx")
    assert str(missing.value).startswith(f"--model {tmp_path / 'gone.onnx'} does not exist; give {MODEL_FORMS} "
                                         "(rules: rule:aggregation, rule:chain")
    checkpoint = tmp_path / "model.pt"
    checkpoint.write_bytes(b"not opened")
    monkeypatch.setattr(runtime.policies, "_FORMATS", {})  # the robot's package alone: training not imported
    with pytest.raises(ConfigError, match=r"training checkpoint: it runs where training is installed \(swarm-eval\)"):
        open_policy(checkpoint)
    with pytest.raises(ConfigError, match="rule policy, which has none"):
        open_policy("rule:chain", expected_sha256="0" * 64)
    with pytest.raises(ConfigError, match="give --task"):
        open_policy(None)

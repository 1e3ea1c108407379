"""The README's train -> eval -> export -> eval -> SIL block, run exactly as written.

The block between ``<!-- readme-chain:start -->`` and ``<!-- readme-chain:end -->`` is split into
its command lines; each runs as its installed command in a fresh folder (so ``runs/`` does not
exist yet), in order, and must succeed without pybullet's banner.  Nothing is substituted: the
short training is the README's own ``--max-episodes``.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
BANNER = "pybullet build time"
CHAIN = ["swarm-train", "swarm-eval", "swarm-export", "swarm-eval", "swarm-sil"]


def readme_chain() -> list[str]:
    """The command lines of the README's marked chain block, as written."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- readme-chain:start -->\n```bash\n(.*?)```\n<!-- readme-chain:end -->", text, re.S)
    assert block, "README.md has no <!-- readme-chain:start --> ```bash ... ``` <!-- readme-chain:end --> block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def _installed(program: str) -> str:
    """The console script of this environment (the one CI installed), else the one on PATH."""
    beside = Path(sys.executable).with_name(program)
    found = str(beside) if beside.exists() else shutil.which(program)
    assert found, f"{program} is not installed: pip install -e '.[all]'"
    return found


def test_the_block_is_the_whole_chain_with_a_short_training():
    argvs = [shlex.split(line, comments=True) for line in readme_chain()]
    assert [argv[0] for argv in argvs] == CHAIN
    train = argvs[0]
    assert int(train[train.index("--max-episodes") + 1]) <= 5, "the CI chain must stay a short training"


@pytest.mark.slow
def test_the_readme_chain_runs_as_written(tmp_path):
    outputs: list[str] = []
    started = time.monotonic()
    for line in readme_chain():
        argv = shlex.split(line, comments=True)
        done = subprocess.run([_installed(argv[0]), *argv[1:]], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300)
        shown = done.stdout + done.stderr
        assert done.returncode == 0, f"README line failed (exit {done.returncode}): {line}\n{shown[-4000:]}"
        assert BANNER not in shown, f"{argv[0]} printed pybullet's banner"
        outputs.append(shown)
    wall_s = time.monotonic() - started
    train, eval_pt, export, eval_onnx, sil = outputs
    model = torch.load(tmp_path / "runs" / "chain" / "model.pt", weights_only=True)
    assert model["partial"] is True and model["episodes_done"] == 3
    assert "partial model: runs/chain/model.pt (3 of" in train
    assert "is a partial model" in eval_pt and "is a partial model" in export
    assert "parity over" in export and (tmp_path / "chain.onnx").is_file()
    assert "is a partial model" in eval_onnx  # the flag travels in the ONNX metadata
    for table in (eval_pt, eval_onnx):
        assert "swarm-eval: chain: final D_T/n per size" in table
    assert "swarm-sil: chain, 7 robots" in sil and "CRASHED" not in sil
    print(f"README chain: {len(outputs)} commands in {wall_s:.0f} s")

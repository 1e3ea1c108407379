"""The README's "first robot" block runs as written: a key, a signed model, a signed runtime.

The runtime's firmware address in the README is a robot's (``10.0.0.3``); the test moves it to
127.0.0.1 and a free port, so nothing leaves this machine, and changes nothing else.
"""

from __future__ import annotations

import re
import shlex
import signal
import stat
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.network import free_udp_port
from tests.support.scripts import ROOT, script_argv

ROBOT_HOST = "10.0.0.3"


def first_robot_block() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- first-robot:start -->\n```bash\n(.*?)```\n<!-- first-robot:end -->", text, re.S)
    assert block, "README.md has no <!-- first-robot:start --> block"
    return [shlex.split(line, comments=True) for line in block.group(1).splitlines() if line.strip()]


def test_the_block_makes_a_key_signs_the_model_and_signs_the_links():
    argvs = first_robot_block()
    assert [argv[0] for argv in argvs] == ["swarm-keygen", "swarm-export", "swarm-runtime"]
    key = argvs[0][1]
    assert all(argv[argv.index("--signing-key") + 1] == key for argv in argvs[1:])
    assert "--insecure" not in argvs[2]
    assert ROBOT_HOST in argvs[2][argvs[2].index("--firmware-link") + 1]


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(script_argv(*argv), cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_the_first_robot_block_runs_as_written(tmp_path):
    (tmp_path / "models").symlink_to(ROOT / "models")  # the block names the shipped models/chain.pt
    keygen, export, runtime = first_robot_block()
    done = _run(keygen, tmp_path)
    assert done.returncode == 0, done.stderr
    key = tmp_path / keygen[1]
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and len(key.read_bytes()) == 32
    again = _run(keygen, tmp_path)  # the second time: refused, the key kept
    assert again.returncode == 2 and "exists" in again.stderr and again.stderr.count("\n") == 1

    done = _run(export, tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "signed" in done.stdout and "parity over" in done.stdout

    # what the README printed before the key existed is refused before any packet is sent
    unsigned = [a for i, a in enumerate(runtime) if a != "--signing-key" and runtime[i - 1] != "--signing-key"]
    refused = _run(unsigned, tmp_path)
    assert refused.returncode == 2 and "--signing-key FILE" in refused.stderr

    # a model signed with another swarm's key is refused too
    other = _run(["swarm-keygen", "other.key"], tmp_path)
    assert other.returncode == 0
    wrong = [("other.key" if a == keygen[1] else a) for a in runtime]
    assert _run(wrong, tmp_path).returncode == 2

    address = runtime[runtime.index("--firmware-link") + 1]
    port = free_udp_port("127.0.0.1")
    local = [re.sub(rf"{re.escape(ROBOT_HOST)}:\d+", f"127.0.0.1:{port}", a) if a == address else a for a in runtime]
    process = subprocess.Popen(script_argv(*local), cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    try:
        time.sleep(6)  # it loads the model, opens the link and runs (in failsafe: no firmware answers here)
        assert process.poll() is None, process.communicate()[1]
        process.send_signal(signal.SIGTERM)  # what systemd sends: the runtime stops its robot and exits 0
        _, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    assert "error:" not in err and "robot 3: policy chain.onnx (task chain" in err and "stopped after" in err


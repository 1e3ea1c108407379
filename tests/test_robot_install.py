"""The robot-only install (``pip install .``: numpy, onnxruntime, pymavlink, python-can).

Every console script answers ``--help`` there, and a feature that needs an extra says which one
in one line, exit 2, instead of a ``ModuleNotFoundError`` traceback.  The fast tests run each
script with every optional dependency made unimportable (the extras' modules, read from the
package metadata); the slow one builds a real robot-only virtual environment from this checkout.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.cli_args import _distribution_extras
from tests.support.network import free_udp_port
from tests.support.scripts import ROOT, console_scripts, script_argv

#: a feature of each command that needs an extra, and the extra it names
NEEDS_AN_EXTRA = {
    "swarm-train": (["--task", "chain", "--out", "OUT", "--max-episodes", "1"], "train"),
    "swarm-eval": (["--model", "rule:dispersion", "--robots", "3", "--tests", "1"], "sim"),
    "swarm-export": ([str(ROOT / "models" / "chain.pt"), "-o", "chain.onnx"], "train"),
    "swarm-sim": (["--task", "chain", "--robots", "3"], "sim"),
    "swarm-sil": (["--robots", "3"], "sim"),
    "swarm-sweep": (["--tasks", "chain", "--seeds", "1", "--out", "OUT"], "train"),
}


def _without_extras() -> list[str]:
    """``python -c`` code that makes every module of an extra unimportable, then runs the rest."""
    blocked = sorted(set(_distribution_extras()) - {"pytest", "hypothesis"}) + ["pytest", "hypothesis"]
    return [sys.executable, "-c", (
        "import sys, importlib.abc\n"
        f"BLOCKED = {blocked!r}\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name.partition('.')[0] in BLOCKED:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "code = sys.argv.pop(1); sys.argv[0] = '-c'; exec(code)\n"
    )]


def _run_robot_only(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    inner = script_argv(name, *args)
    assert inner[1] == "-c"
    return subprocess.run([*_without_extras(), inner[2], *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_the_blocker_blocks():
    assert {"scipy", "torch", "pybullet", "matplotlib", "ray", "mcap"} <= set(_distribution_extras())
    done = subprocess.run([*_without_extras(), "import scipy"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "No module named 'scipy'" in done.stderr


@pytest.mark.parametrize("name", sorted(console_scripts()))
def test_every_console_script_answers_help_without_the_extras(name, tmp_path):
    done = _run_robot_only(name, "--help", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "usage:" in done.stdout and done.stderr == ""


@pytest.mark.parametrize("name", sorted(NEEDS_AN_EXTRA))
def test_a_feature_without_its_extra_names_it_in_one_line(name, tmp_path):
    args, extra = NEEDS_AN_EXTRA[name]
    done = _run_robot_only(name, *args, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and done.stderr.startswith(f"{name}: error: ")
    assert f"pip install '.[{extra}]'" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.slow
def test_a_robot_only_virtual_environment(tmp_path):
    """``pip install .`` into a fresh venv: 9 of 9 scripts answer --help; the runtime runs a shipped policy."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    bin_dir = venv / "bin"
    install = subprocess.run([str(bin_dir / "pip"), "install", "-q", "-c", str(ROOT / "constraints-cpu.txt"), str(ROOT)],
                             capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert install.returncode == 0, install.stderr[-3000:]
    python = str(bin_dir / "python")
    for module in ("scipy", "torch", "pybullet", "matplotlib"):
        probe = subprocess.run([python, "-c", f"import {module}"], capture_output=True, timeout=60)
        assert probe.returncode == 1, f"{module} is in the robot-only install"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the installed copy, not the checkout
    answered = []
    for name in sorted(console_scripts()):
        done = subprocess.run([str(bin_dir / name), "--help"], capture_output=True, text=True, timeout=120,
                              cwd=tmp_path, env=env)
        assert done.returncode == 0, f"{name} --help: {done.stderr[-2000:]}"
        answered.append(name)
    for name, (args, extra) in NEEDS_AN_EXTRA.items():
        done = subprocess.run([str(bin_dir / name), *args], capture_output=True, text=True, timeout=120,
                              cwd=tmp_path, env=env)
        assert done.returncode == 2 and f"'.[{extra}]'" in done.stderr and done.stderr.count("\n") == 1, done.stderr
    # the runtime runs the shipped dispersion policy (failsafe: no firmware answers on this port)
    port = free_udp_port("127.0.0.1")
    runtime = subprocess.Popen([str(bin_dir / "swarm-runtime"), "--robot-id", "1", "--task", "dispersion",
                                "--firmware-link", f"mavlink:udpout:127.0.0.1:{port}"],
                               cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(5)
        assert runtime.poll() is None, runtime.communicate()[1]
        runtime.send_signal(signal.SIGTERM)
        _, err = runtime.communicate(timeout=30)
    finally:
        if runtime.poll() is None:
            runtime.kill()
    assert runtime.returncode == 0 and "policy" in err and "dispersion" in err, err
    print(f"robot-only install: {len(answered)} of {len(console_scripts())} console scripts answer --help")

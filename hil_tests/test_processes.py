"""swarm-sil as a process supervisor: bad input refused before anything starts; Ctrl-C, a
crashed child or swarm-sil's own death leave no process and no port behind."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bridge.sil.launcher import free_port_base
from tests.support.logs import read_jsonl
from tests.support.processes import tagged_processes

pytestmark = pytest.mark.twin

SIL = [sys.executable, "-c", "from sim_bridge.sil.cli import sil_main; raise SystemExit(sil_main())"]


def _sil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*SIL, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    "case", ["robot count", "link the machine lacks", "port in use", "foreign contract", "unknown task"]
)
def test_bad_input_is_one_line_and_exit_2_before_any_process_starts(case, varied_model, foreign_contract_model,
                                                                      used, tmp_path):
    logs = tmp_path / "logs"  # swarm-sil creates it only when it starts processes
    base = free_port_base(3)
    used.ports += [base + k for k in range(1, 4)]
    args = ["--robots", "3", "--model", str(varied_model), "--port-base", str(base), "--logs", str(logs)]
    expect = {
        "robot count": "7 is prime",
        "link the machine lacks": "lacks the link can:socketcan:nosuchcan1",
        "port in use": f"port {base + 2}",
        "foreign contract": "another contract",
        "unknown task": "unknown task",
    }[case]
    busy = None
    if case == "robot count":
        args = ["--task", "square_lattice", "--robots", "7", *args[2:]]
    elif case == "link the machine lacks":
        args += ["--link", "can:socketcan:nosuchcan{id}"]
    elif case == "port in use":
        busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        busy.bind(("127.0.0.1", base + 2))
    elif case == "foreign contract":
        args[args.index("--model") + 1] = str(foreign_contract_model)
    else:
        args = ["--task", "sorting", *args]
    try:
        done = _sil(*args)
    finally:
        if busy is not None:
            busy.close()
    lines = [line for line in done.stderr.splitlines() if line.strip() and "pybullet build time" not in line]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("swarm-sil: error: ") and expect in lines[0], lines
    assert not logs.exists(), "no process was started"
    assert done.stdout == ""


def _start_sil(tmp_path: Path, used, *extra: str, n: int = 3) -> tuple[subprocess.Popen, Path, int]:
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    logs = tmp_path / "logs"
    out = open(tmp_path / "sil.out", "w")
    proc = subprocess.Popen(
        [*SIL, "--robots", str(n), "--model", str(extra[0]), "--port-base", str(base), "--steps", "300",
         "--no-settle-stop", "--logs", str(logs), *extra[1:]],
        stdout=out, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    out.close()
    return proc, logs, base


def _wait_ticking(proc: subprocess.Popen, logs: Path, ticks: int = 3, timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while sum(line.get("event") == "tick" for line in read_jsonl(logs / "ticks.jsonl")) < ticks:
        assert proc.poll() is None, "swarm-sil ended early"
        assert time.monotonic() < deadline, "the episode did not start"
        time.sleep(0.1)


def _children(word: str) -> list[int]:
    return [pid for pid, cmd in tagged_processes() if word in cmd]


@pytest.mark.slow
def test_ctrl_c_stops_every_process_and_frees_every_port(varied_model, used, tmp_path):
    proc, logs, _ = _start_sil(tmp_path, used, varied_model)
    try:
        _wait_ticking(proc, logs)
        assert len(_children("-m runtime.cli")) == 3 and len(_children("-m sim_bridge.sil.cli")) == 1
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: its children run in their own groups
        assert proc.wait(30) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = (tmp_path / "sil.out").read_text()
    assert "interrupted; every process was stopped" in out
    assert read_jsonl(logs / "robot1.jsonl")[-1]["event"] == "exit", "runtimes were stopped, not killed"


@pytest.mark.slow
def test_a_crashed_bridge_ends_the_run_with_an_error_and_stops_every_runtime(varied_model, used, tmp_path):
    proc, logs, _ = _start_sil(tmp_path, used, varied_model)
    try:
        _wait_ticking(proc, logs)
        (bridge,) = _children("-m sim_bridge.sil.cli")
        os.kill(bridge, signal.SIGKILL)
        assert proc.wait(30) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "the bridge crashed" in (tmp_path / "sil.out").read_text()


@pytest.mark.slow
def test_a_crashed_runtime_is_reported_and_fails_the_run(varied_model, used, tmp_path):
    proc, logs, _ = _start_sil(tmp_path, used, varied_model, "--steps", "25")
    try:
        _wait_ticking(proc, logs)
        (victim,) = [pid for pid, cmd in tagged_processes() if "-m runtime.cli --robot-id 2 " in cmd + " "]
        os.kill(victim, signal.SIGKILL)
        assert proc.wait(60) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = (tmp_path / "sil.out").read_text()
    assert "CRASHED: runtime 2" in out and "exited with code -9" in out


@pytest.mark.slow
def test_swarm_sil_killed_outright_takes_every_child_with_it(varied_model, used, tmp_path):
    proc, logs, _ = _start_sil(tmp_path, used, varied_model)
    _wait_ticking(proc, logs)
    children = _children("-m runtime.cli") + _children("-m sim_bridge.sil.cli")
    assert len(children) == 4
    proc.kill()  # SIGKILL: no handler, no atexit; the kernel's parent-death signal must do it
    proc.wait()
    deadline = time.monotonic() + 5
    while any(pid in children for pid, _ in tagged_processes()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [pid for pid, _ in tagged_processes() if pid in children]

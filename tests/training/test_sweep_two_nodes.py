"""A sweep on a Ray cluster of two nodes, both on this machine: the documented two-machine setup.

The cluster is started exactly as docs (training/cluster.py) tell a user with two machines to do
it -- ``ray start --head`` and ``ray start --address HEAD:PORT`` -- except that both nodes run
here, one CPU each. ``swarm-sweep --ray HEAD:PORT`` then has to spread its runs over both.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

pytestmark = [pytest.mark.slow, pytest.mark.skipif(sys.platform != "linux", reason="the cleanup reads /proc")]

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_members(sessions: set[int]) -> list[int]:
    """Live (not zombie) processes whose session is one of ``sessions``.

    Each ``ray start`` runs in a session of its own; every daemon and worker it starts inherits it
    (they rename themselves -- ``ray::DashboardAgent`` -- so their command lines say nothing).
    """
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[3]) in sessions:
            pids.append(int(entry.name))
    return pids


def _ray_start(args: list[str], env: dict[str, str], sessions: set[int]) -> None:
    proc = subprocess.Popen([str(BIN / "ray"), "start", *args], start_new_session=True, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sessions.add(proc.pid)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, output[-2000:]


@pytest.fixture
def two_node_cluster():
    # a short temp path: Ray puts unix sockets under it (108-byte limit)
    temp_dir = tempfile.mkdtemp(prefix="rn", dir="/tmp")
    port = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    common = ["--num-cpus", "1", "--temp-dir", temp_dir, "--object-store-memory", str(80 * 1024 * 1024)]
    sessions: set[int] = set()
    try:
        _ray_start(["--head", "--port", str(port), "--include-dashboard=false", "--disable-usage-stats", *common],
                   env, sessions)
        _ray_start(["--address", f"127.0.0.1:{port}", *common], env, sessions)
        yield f"127.0.0.1:{port}"
    finally:
        # `ray stop` would stop every Ray of this machine; stop only this cluster's processes
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in _session_members(sessions):
                try:
                    os.kill(pid, sig)
                except OSError:
                    pass
            deadline = time.monotonic() + 10
            while _session_members(sessions) and time.monotonic() < deadline:
                time.sleep(0.2)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_a_sweep_spreads_its_runs_over_two_ray_nodes(two_node_cluster, tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('tasks = ["dispersion", "chain"]\npresets = ["tiny"]\nseeds = [1]\n'
                     '[evaluation]\nseeds = [100]\nrobots = "3"\ntests = 1\nmax_steps = 200\n')
    out = tmp_path / "out"
    proc = subprocess.run([str(BIN / "swarm-sweep"), str(sweep), "--out", str(out), "--ray", two_node_cluster],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    statuses = [json.loads(p.read_text()) for p in sorted(out.glob("*/tiny/seed-1/status.json"))]
    assert [s["status"] for s in statuses] == ["done", "done"], statuses
    nodes = {s["ray_node"] for s in statuses}
    # one CPU per node and both runs submitted at once: each node ran one of them
    assert len(nodes) == 2 and "" not in nodes, nodes

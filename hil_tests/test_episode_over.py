"""Runtimes started by hand against ``swarm-sim`` exit when its episode ends (docs/protocol.md, section 6).

The bridge ends its episode with a firmware Heartbeat of status SHUTDOWN to every robot
(MAVLink: HEARTBEAT system_status MAV_STATE_POWEROFF; CAN: the firmware heartbeat's status
byte 4); each runtime sends its robot one stop, closes its links and exits 0 -- on both
transports, real processes, real sockets.
"""

from __future__ import annotations

import sys
import time

import pytest

from sim_bridge.sil.launcher import free_port_base
from tests.support.logs import read_jsonl

pytestmark = pytest.mark.twin

N_ROBOTS = 2
#: a runtime must be gone this soon after the bridge exited
EXIT_WITHIN_S = 10.0


@pytest.mark.parametrize("link", ["mavlink", "can"])
def test_hand_started_runtimes_exit_0_when_the_episode_is_over(link, processes, used, varied_model, tmp_path):
    base = free_port_base(N_ROBOTS)
    if link == "mavlink":
        used.ports += [base + k for k in range(1, N_ROBOTS + 1)]
    insecure = ["--insecure"] if link == "can" else []  # CAN's multicast buses reach the subnet
    sim = processes.start([sys.executable, "-m", "sim_bridge.sil.cli", "--task", "dispersion", "--robots", str(N_ROBOTS),
                           "--link", link, "--port-base", str(base), "--lockstep", "--steps", "15", "--no-settle-stop",
                           "--json", str(tmp_path / "bridge.json"), "--quiet", *insecure], "sim")
    runtimes = []
    for robot in range(1, N_ROBOTS + 1):
        runtimes.append(processes.start(
            [sys.executable, "-m", "runtime.cli", "--robot-id", str(robot), "--model", str(varied_model),
             "--link", link, "--port-base", str(base), "--lockstep", "--log", str(tmp_path / f"robot{robot}.jsonl"),
             *insecure], f"runtime{robot}"))
    assert sim.wait(120) == 0, processes.output("sim")[-2000:]
    deadline = time.monotonic() + EXIT_WITHIN_S
    while time.monotonic() < deadline and any(r.poll() is None for r in runtimes):
        time.sleep(0.1)
    for robot, proc in enumerate(runtimes, start=1):
        assert proc.poll() == 0, f"runtime {robot} did not exit 0 by itself: {processes.output(f'runtime{robot}')[-2000:]}"
        events = [e["event"] for e in read_jsonl(tmp_path / f"robot{robot}.jsonl")]
        assert "firmware_shutdown" in events and events[-1] == "exit", events[-5:]
        assert events.count("tick") >= 10, "it drove the episode before it left"

"""Every velocity frame a runtime can send drives the SIL swarm the same way (docs/protocol_mavlink.md section 5.3).

``swarm-runtime --mavlink-frame body_ned|body_frd|local_ned`` against ``swarm-sim --lockstep``: the
bridge's firmware side decodes each frame (a world-frame velocity projected on the heading of
the frame the command answers), so the three episodes are the same tick for tick.
"""

from __future__ import annotations

import json
import sys

import pytest

from sim_bridge.sil.launcher import free_port_base

pytestmark = pytest.mark.twin

N_ROBOTS = 3
STEPS = 20


def run_episode(frame: str, processes, used, model, tmp_path) -> dict:
    base = free_port_base(N_ROBOTS)
    used.ports += [base + k for k in range(1, N_ROBOTS + 1)]
    summary = tmp_path / f"{frame}.json"
    sim = processes.start([sys.executable, "-m", "sim_bridge.sil.cli", "--task", "dispersion", "--robots", str(N_ROBOTS),
                           "--port-base", str(base), "--lockstep", "--steps", str(STEPS), "--no-settle-stop",
                           "--json", str(summary), "--quiet"], f"sim-{frame}")
    for robot in range(1, N_ROBOTS + 1):
        processes.start([sys.executable, "-m", "runtime.cli", "--robot-id", str(robot), "--model", str(model),
                         "--port-base", str(base), "--lockstep", "--mavlink-frame", frame, "-q"], f"{frame}-{robot}")
    assert sim.wait(120) == 0, processes.output(f"sim-{frame}")[-2000:]
    return json.loads(summary.read_text())


def test_body_ned_body_frd_and_local_ned_drive_the_same_episode(processes, used, varied_model, tmp_path):
    runs = {frame: run_episode(frame, processes, used, varied_model, tmp_path)
            for frame in ("body_ned", "body_frd", "local_ned")}
    reference = runs["body_ned"]
    assert reference["steps"] == STEPS
    moved = any(a != b for a, b in zip(reference["trajectory"][0], reference["trajectory"][-1]))
    assert moved, "the robots drove (a test that cannot fail otherwise)"
    for frame, run in runs.items():
        assert run["trajectory"] == reference["trajectory"], f"{frame} drove another episode than body_ned"
        assert [r["commands"] for r in run["robots"]] == [STEPS] * N_ROBOTS, f"{frame}: commands lost"
        assert all(r["link"]["malformed"] == r["link"]["rejected"] == 0 for r in run["robots"]), frame

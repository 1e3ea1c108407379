"""With signing on, a rogue process sending unsigned and forged WheelCommands moves no robot.

Runs on the twin (a signed real-time bridge, no runtimes: any motion would be the rogue's)
and, with ``--firmware-link mavlink:... --signing-key-file KEY``, on a real idle robot.
The control (the same rogue without signing does move the robot) is in
``tests/sim_bridge/test_bridge.py``, so this test is known to be able to fail.
"""

from __future__ import annotations

import sys

import pytest

from tests.support.rig import firmware, observe_sensor_frames

pytestmark = pytest.mark.slow

ROGUE = r"""
import os, sys, time
from runtime.links import open_link
from runtime.messages import WheelCommand
address, robot, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
unsigned = open_link(address, robot_id=robot, role="runtime")
forged = open_link(address, robot_id=robot, role="runtime", signing_key=os.urandom(32))
end, seq = time.monotonic() + seconds, 0
while time.monotonic() < end:
    for link in (unsigned, forged):
        link.send(WheelCommand(robot_id=robot, seq=seq, linear_mps=0.04, angular_radps=0.0, action=1))
    seq += 1
    time.sleep(0.02)
"""


def test_unsigned_and_forged_wheel_commands_from_a_rogue_process_move_no_robot(rig, processes, used, tmp_path):
    with firmware(rig, processes, used, tmp_path, signing=True) as fw:
        robot = fw.robot_ids[0]
        address = fw.addresses[robot]
        if not address.startswith("mavlink:"):
            pytest.skip("message signing exists on MAVLink links only")
        rogue = processes.start([sys.executable, "-c", ROGUE, address, str(robot), "3.0"], "rogue")
        frames = observe_sensor_frames(address, robot, fw.signing_key_file, 2.5)
        assert rogue.wait(20) == 0, processes.output("rogue")
    assert len(frames) >= 8, "the observer (holding the key) gets the robot's frames"
    assert len({f.pose for f in frames}) == 1, "no rogue command moved the robot"
    if not rig.hardware:
        summary = fw.summary()
        first = summary["robots"][robot - 1]
        assert first["link"]["rejected"] > 0, "the rogue's frames reached the bridge and were refused"
        assert first["commands"] == 0
        for r in range(len(summary["robots"])):
            assert len({tuple(tick[r]) for tick in summary["trajectory"]}) == 1


@pytest.mark.twin
def test_a_signed_swarm_runs_every_tick_and_still_equals_the_in_process_run(varied_model, used, tmp_path):
    import os

    import numpy as np

    from runtime.policy import OnnxPolicy
    from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
    from runtime.guard import GuardConfig
    from training.evaluate import EvalConfig, run_test

    key = tmp_path / "swarm.key"
    key.write_text(os.urandom(32).hex())
    base = free_port_base(3)
    used.ports += [base + k for k in range(1, 4)]
    report = run_sil(SilConfig(task="aggregation", n_robots=3, steps=15, seed=1, lockstep=True, model=varied_model,
                               port_base=base, signing_key_file=key))
    ref = run_test(OnnxPolicy(varied_model), EvalConfig(guard=GuardConfig(), task="aggregation", seed=1, max_steps=15), 3, 0, record=True)
    assert report.ok
    assert report.summary["signing"] is True
    assert report.summary["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(report.summary["trajectory"]), np.asarray(ref.trajectory))
    assert all(r.rejected == 0 and r.malformed == 0 for r in report.robots)

"""At the episode's end the bridge's firmware emulation tells every runtime it reaches to go (docs/protocol.md section 6)."""

from __future__ import annotations

from runtime.messages import Heartbeat, RobotStatus, Role
from sim_bridge.sil.emulated import EmulatedSide
from sim_bridge.sil.firmware import SHUTDOWN_REPEATS
from tests.support.links import memory_link


def test_every_robot_but_a_cut_one_hears_shutdown_a_few_times_and_nothing_after_close():
    recorders = {}

    def open_robot_link(robot_id: int):
        link, recorder = memory_link(None, role="bridge")
        recorders[robot_id] = recorder
        return link

    robots = EmulatedSide(open_robot_link)
    robots.open_links(3)
    robots.announce_shutdown(cut={1})  # twin robot 1 = robot id 2: its link is cut
    shutdowns = {rid: [r for r in rec.sent if isinstance(r, Heartbeat)] for rid, rec in recorders.items()}
    for rid in (1, 3):
        assert len(shutdowns[rid]) == SHUTDOWN_REPEATS
        assert {(h.robot_id, h.role, h.status) for h in shutdowns[rid]} == {(rid, Role.FIRMWARE, RobotStatus.SHUTDOWN)}
    assert shutdowns[2] == [], "a cut link carries nothing"
    assert robots[0].status is RobotStatus.SHUTDOWN
    robots.close()
    robots.announce_shutdown()  # closed: nobody left to tell, and no error

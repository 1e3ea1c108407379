"""The bridge's firmware emulation reports a robot id used by two live runtimes, never a restart."""

from __future__ import annotations

from runtime.messages import Heartbeat, Role
from sim_bridge.sil.firmware import FirmwareEmulator
from sim_bridge.sil.report import format_report, robot_report
from tests.support.links import memory_link

ROBOT = 2


def runtime_heartbeat(seq: int, instance: int) -> Heartbeat:
    return Heartbeat(ROBOT, seq, Role.RUNTIME, instance=instance)


def test_two_live_runtimes_are_counted_warned_once_and_answered_with_each_others_heartbeat(caplog):
    link, recorder = memory_link(None, role="bridge")
    fw = FirmwareEmulator(ROBOT, link, answer_duplicates=True)
    for t, instance in enumerate([0xA1, 0xB2, 0xA1, 0xB2, 0xA1]):
        fw.take_heartbeat(runtime_heartbeat(t, instance), 0.5 * t)
    summary = fw.summary("memory:x")
    assert summary["duplicate_heartbeats"] == 3 and summary["duplicate_instances"] == ["000000a1", "000000b2"]
    answers = [r for r in recorder.sent if isinstance(r, Heartbeat)]
    assert [(a.instance, a.seq) for a in answers] == [(0xB2, 1), (0xA1, 2), (0xB2, 3)]  # the other one's latest
    assert sum("used twice" in r.getMessage() for r in caplog.records) == 1


def test_a_restarted_runtime_is_not_reported_and_nothing_is_answered():
    link, recorder = memory_link(None, role="bridge")
    fw = FirmwareEmulator(ROBOT, link, answer_duplicates=True)
    for t in range(4):
        fw.take_heartbeat(runtime_heartbeat(t, 0xA1), float(t))
    for t in range(4, 9):
        fw.take_heartbeat(runtime_heartbeat(t, 0xC3), float(t))
    assert fw.summary("memory:x")["duplicate_heartbeats"] == 0
    assert not [r for r in recorder.sent if isinstance(r, Heartbeat)]


def test_without_answers_a_duplicate_is_still_counted_and_swarm_sil_prints_it():
    link, recorder = memory_link(None, role="bridge")
    fw = FirmwareEmulator(ROBOT, link)
    for t, instance in enumerate([0xA1, 0xB2, 0xA1]):
        fw.take_heartbeat(runtime_heartbeat(t, instance), 0.5 * t)
    assert not recorder.sent
    from sim_bridge.sil.report import SilReport

    rep = robot_report(ROBOT, [], fw.summary("memory:x"), [])
    assert rep.duplicate_heartbeats == 1
    text = format_report(SilReport(config={}, summary={}, robots=[rep], crashed=[], wall_s=1.0))
    assert "DUPLICATE ROBOT ID: robot 2 was heard from 2 runtimes at once (instances 000000a1, 000000b2" in text

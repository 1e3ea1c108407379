"""The runtime against a robot's firmware link: on the twin (a real-time bridge process), the C
firmware's robots, or, with ``--firmware-link``, a real robot.  Only what the robot itself reports
is used."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest

from runtime.contract import CONTRACT_V1
from runtime.messages import RobotStatus
from tests.support.logs import read_jsonl
from tests.support.rig import firmware, observe_link

pytestmark = pytest.mark.slow

TAU = CONTRACT_V1.tau_s


def _runtime_argv(robot_id: int, address: str, model: Path, log: Path, key: Path | None, *extra: str) -> list[str]:
    # a lone robot with a driving model: the guard would stop it (no neighbour), and these
    # tests watch the links and the firmware watchdog of a robot that drives
    argv = [sys.executable, "-m", "runtime.cli", "--robot-id", str(robot_id), "--model", str(model),
            "--firmware-link", address, "--log", str(log), "-q", "--guard", "off", *extra]
    if key is not None:
        argv += ["--signing-key", str(key)]
    return argv


def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_the_runtime_answers_every_sensor_frame_with_a_wheel_command(rig, processes, used, tmp_path, varied_model):
    with firmware(rig, processes, used, tmp_path) as fw:
        robot = fw.robot_ids[0]
        log = tmp_path / "robot.jsonl"
        proc = processes.start(_runtime_argv(robot, fw.addresses[robot], varied_model, log, fw.signing_key_file,
                                             "--max-ticks", "15"), "runtime")
        assert proc.wait(60) == 0, processes.output("runtime")
    ticks = [line for line in read_jsonl(log) if line.get("event") == "tick"]
    assert len(ticks) == 15
    seqs = [t["frame_seq"] for t in ticks]
    assert seqs == sorted(set(seqs)), "one command per frame, in order"
    assert all(0 <= t["action"] < CONTRACT_V1.n_actions for t in ticks)
    # a real robot may still report the watchdog of an earlier run in the frame before its first command
    assert all(t["frame_status"] == "OK" for t in ticks[1 if rig.hardware else 0:])
    assert read_jsonl(log)[-1]["event"] == "exit"
    if not rig.hardware:
        assert fw.summary()["robots"][robot - 1]["commands"] >= 15


def test_the_firmware_stops_the_wheels_within_half_a_second_of_a_killed_runtime(rig, processes, used, tmp_path,
                                                                                 forward_model):
    with firmware(rig, processes, used, tmp_path) as fw:
        robot = fw.robot_ids[0]
        log = tmp_path / "robot.jsonl"
        proc = processes.start(_runtime_argv(robot, fw.addresses[robot], forward_model, log, fw.signing_key_file),
                               "runtime")
        _wait_for(lambda: sum(line.get("event") == "tick" for line in read_jsonl(log)) >= 5, 60, "5 policy steps")
        processes.stop(proc, signal.SIGKILL)  # no goodbye: the runtime cannot send its stop
        # the seat frees 1 s after the killed runtime's last frame: 3 s see frames and at least one heartbeat
        seen = observe_link(fw.addresses[robot], robot, fw.signing_key_file, 3.0)
        frames = [f for _, f in seen.frames]
    last = [line for line in read_jsonl(log) if line.get("event") == "tick"][-1]
    assert last["action"] == 1, "the robot was driving"
    # the last command left right after frame `last`; by the firmware's clock the wheels must be
    # still 0.5 s later (plus one frame period, the granularity at which frames report it)
    after = [f for f in frames if f.time_s > last["frame_time_s"] + 0.5 + TAU + 1e-6]
    assert len(after) >= 3, f"too few frames observed after the watchdog: {len(frames)} in all"
    assert all(f.status is RobotStatus.STOPPED_BY_TIMEOUT for f in after)
    assert len({f.pose for f in after}) == 1, "the robot did not move after its watchdog fired"
    # and its heartbeats say so too (every one heard after the first frame, which came well after the watchdog)
    late = [h for t, h in seen.heartbeats if t > seen.frames[0][0]]
    assert late, f"no heartbeat heard in 3 s: {seen.heartbeats}"
    assert all(h.status is RobotStatus.STOPPED_BY_TIMEOUT for h in late)

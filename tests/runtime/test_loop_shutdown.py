"""A runtime whose firmware says SHUTDOWN (the SIL bridge: the episode is over) stops its robot and ends its loop.

docs/protocol.md section 6 ("Exit"): only its own robot's firmware Heartbeat, on the firmware
link, counts; the exit is the clean one (one stop, links closed; swarm-runtime exits 0).
"""

from __future__ import annotations

import io
import json
import threading

import numpy as np

from runtime.loop import RobotRuntime, RuntimeConfig
from runtime.messages import Heartbeat, RobotStatus, Role, WheelCommand
from tests.support.fakes import FakeClock
from tests.support.links import memory_link
from tests.support.records import random_sensor_frame

ROBOT = 3
SHUTDOWN = Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.SHUTDOWN)


def runtime(policy, **config):
    clock = FakeClock()
    link, recorder = memory_link(ROBOT)
    log = io.StringIO()
    rt = RobotRuntime(RuntimeConfig(ROBOT, **config), policy, link, tick_log=log, clock=clock)
    return rt, recorder, clock, log


def test_the_firmwares_shutdown_ends_the_loop_and_nothing_else_does(onnx_policy):
    rt, link, clock, log = runtime(onnx_policy)
    rt.handle(random_sensor_frame(5, np.random.default_rng(2)), clock())
    for harmless in (Heartbeat(4, 0, Role.FIRMWARE, RobotStatus.SHUTDOWN),  # another robot's firmware
                     Heartbeat(ROBOT, 0, Role.RUNTIME, RobotStatus.SHUTDOWN),  # not the firmware
                     Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.FAULT),  # a fault is no shutdown
                     Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.OK)):
        rt.handle(harmless, clock())
    rt.handle(SHUTDOWN, clock(), from_link="neighbour")  # heard on the radio: not my firmware link
    assert not rt.stopping and not rt.firmware_shut_down
    rt.handle(SHUTDOWN, clock())
    rt.handle(SHUTDOWN, clock())  # repeated: once is enough
    assert rt.stopping and rt.firmware_shut_down
    rt.close()
    stops = [r for r in link.sent if isinstance(r, WheelCommand)]
    assert [(s.seq, s.action, s.is_stop) for s in stops] == [(5, -1, True)]  # the exit stop, once
    events = [json.loads(line)["event"] for line in log.getvalue().splitlines()]
    assert events.count("firmware_shutdown") == 1 and events[-1] == "exit"


def test_a_running_loop_returns_when_the_firmware_shuts_down(onnx_policy):
    rt, link, _, _ = runtime(onnx_policy, lockstep=True)
    runner = threading.Thread(target=rt.run, daemon=True)
    runner.start()
    link.inject(SHUTDOWN)
    runner.join(5.0)
    assert not runner.is_alive(), "run() must return after the firmware's shutdown"
    assert rt.firmware_shut_down and rt.firmware_link.closed

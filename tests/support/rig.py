"""What the SIL / HIL suite runs against: the twin (a bridge process) or real robots.

:class:`Rig` says which (the ``hil_tests`` options build it); :func:`firmware` gives a
test the robots' firmware side on either; :func:`observe_sensor_frames` takes the
runtime's seat on a firmware link and records what the robot reports.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from runtime.links import open_link
from runtime.messages import Heartbeat, Role, SensorFrame
from tests.support.keys import write_key_file
from tests.support.logs import read_jsonl
from tests.support.processes import Processes, UsedPorts

__all__ = ["Rig", "Firmware", "firmware", "observe_sensor_frames"]

#: how long the bridge process may take to report ``ready``
BRIDGE_READY_TIMEOUT_S = 60.0
#: how often :func:`observe_sensor_frames` says hello to the firmware
OBSERVER_HELLO_S = 0.1


@dataclass(frozen=True)
class Rig:
    """What the tests run against."""

    hardware: bool
    firmware_link: str | None = None
    neighbour_link: str | None = None
    robot_ids: tuple[int, ...] = (1,)
    signing_key_file: Path | None = None

    def firmware_address(self, robot_id: int) -> str:
        assert self.firmware_link is not None
        return self.firmware_link.format(id=robot_id)


@dataclass
class Firmware:
    """Where the runtime under test finds its robot's firmware (the bridge or a real robot)."""

    rig: Rig
    robot_ids: tuple[int, ...]
    addresses: dict[int, str]
    summary_path: Path | None = None
    signing_key_file: Path | None = None
    bridge: subprocess.Popen | None = None

    def summary(self) -> dict:
        assert self.summary_path is not None
        return json.loads(self.summary_path.read_text())


@contextlib.contextmanager
def firmware(rig: Rig, processes: Processes, used: UsedPorts, tmp_path: Path, *, signing: bool = False,
             steps: int = 100, n_robots: int = 2) -> Iterator[Firmware]:
    """The firmware side for the hardware-capable tests.

    Twin: a real-time ``swarm-sim`` process with ``n_robots`` (MAVLink; signed when asked),
    running ``steps`` ticks without waiting for runtimes, stopped at the end.  Hardware: the
    given links (a test that needs signing skips without ``--signing-key-file``).
    """
    if rig.hardware:
        if signing and rig.signing_key_file is None:
            import pytest

            pytest.skip("this test needs --signing-key-file on real robots")
        yield Firmware(rig, rig.robot_ids, {k: rig.firmware_address(k) for k in rig.robot_ids},
                       signing_key_file=rig.signing_key_file)
        return
    from sim_bridge.sil.bridge import link_plan
    from sim_bridge.sil.launcher import free_port_base

    base = free_port_base(n_robots)
    used.ports += [base + k for k in range(1, n_robots + 1)]
    key_file = write_key_file(tmp_path / "swarm.key") if signing else None
    summary = tmp_path / "bridge.json"
    ticks = tmp_path / "bridge-ticks.jsonl"
    argv = [sys.executable, "-m", "sim_bridge.sil.cli", "--task", "dispersion", "--robots", str(n_robots),
            "--link", "mavlink", "--port-base", str(base), "--realtime", "--steps", str(steps), "--no-settle-stop",
            "--join-timeout-s", "0", "--json", str(summary), "--tick-log", str(ticks), "--quiet"]
    if key_file is not None:
        argv += ["--signing-key-file", str(key_file)]
    bridge = processes.start(argv, "bridge")
    deadline = time.monotonic() + BRIDGE_READY_TIMEOUT_S
    while not any(line.get("event") == "ready" for line in read_jsonl(ticks)):
        assert bridge.poll() is None, f"the bridge exited: {processes.output('bridge')}"
        assert time.monotonic() < deadline, "the bridge did not get ready"
        time.sleep(0.05)
    plan = link_plan("mavlink", base, n_robots)
    fw = Firmware(rig, (1,), {k: plan.runtime_address(k) for k in range(1, n_robots + 1)}, summary, key_file, bridge)
    try:
        yield fw
    finally:
        processes.stop(bridge, signal.SIGTERM)


def observe_sensor_frames(address: str, robot_id: int, key: Path | None, seconds: float) -> list[SensorFrame]:
    """Take the runtime's seat on the link for ``seconds`` and record the robot's SensorFrames.

    A heartbeat goes out every :data:`OBSERVER_HELLO_S`: a ``udpin`` firmware replies to the
    peer it pinned and moves to a new one only once the pinned one has been silent for
    ``MAVLINK_PEER_REPIN_SILENCE_S``, so the observer takes the seat as soon as it frees.
    """
    options: dict[str, object] = {"robot_id": robot_id, "role": "runtime"}
    if key is not None:
        options["signing_key_file"] = key
    frames: list[SensorFrame] = []
    with open_link(address, **options) as link:
        end = time.monotonic() + seconds
        next_hello = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hello:
                link.send(Heartbeat(robot_id=robot_id, seq=0, role=Role.RUNTIME))
                next_hello = time.monotonic() + OBSERVER_HELLO_S
            record = link.recv(0.05)
            if isinstance(record, SensorFrame):
                frames.append(record)
    return frames

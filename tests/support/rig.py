"""What the SIL / HIL suite runs against: the twin (a bridge process), real robots, or the C firmware.

:class:`Rig` says which (the ``hil_tests`` options build it; the C firmware's robots,
``swarm-fw-standin`` driven by the twin, are a rig of robots like any lab's); :func:`firmware`
gives a test the robots' firmware side on either, and :class:`Firmware` can pause a robot's
frames or restart its firmware (the twin: stopping or restarting the bridge process; robots:
the bring-up test commands of ``docs/firmware.md``, :func:`send_test_command`);
:func:`observe_sensor_frames` and :func:`observe_link` take the runtime's seat on a firmware
link and record what the robot reports.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from runtime.links import open_link
from runtime.messages import Heartbeat, Role, SensorFrame
from tests.support.keys import write_key_file
from tests.support.logs import read_jsonl
from tests.support.processes import Processes, UsedPorts

__all__ = ["Rig", "Firmware", "firmware", "observe_sensor_frames", "observe_link", "Observed", "send_test_command",
           "TEST_CMD_PAUSE_FRAMES", "TEST_CMD_REBOOT"]

#: how long the bridge process may take to report ``ready``
BRIDGE_READY_TIMEOUT_S = 60.0
#: how often :func:`observe_sensor_frames` says hello to the firmware
OBSERVER_HELLO_S = 0.1


#: the bring-up test commands (COMMAND_LONG command ids; firmware/include/swarm_fw.h, docs/firmware.md)
TEST_CMD_PAUSE_FRAMES = 31010  # MAV_CMD_USER_1: send no SensorFrame for param1 ms
TEST_CMD_REBOOT = 246  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, param1 = 1


@dataclass(frozen=True)
class Rig:
    """What the tests run against.

    ``test_commands``: the robots' firmware obeys the bring-up test commands (pause frames,
    reboot); without them the tests that need a robot to stop sending or to restart skip on
    hardware.  ``name``: how test ids and messages call it (twin, hardware, c-firmware).
    """

    hardware: bool
    firmware_link: str | None = None
    neighbour_link: str | None = None
    robot_ids: tuple[int, ...] = (1,)
    signing_key_file: Path | None = None
    test_commands: bool = False
    name: str = "twin"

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
    restart_bridge: "Callable[[], subprocess.Popen] | None" = None

    def summary(self) -> dict:
        assert self.summary_path is not None
        return json.loads(self.summary_path.read_text())

    def pause_frames(self, robot_id: int, seconds: float) -> None:
        """Robot ``robot_id`` sends no SensorFrame for ``seconds`` (returns when they come again).

        Twin: the bridge process is stopped (SIGSTOP) and continued, so every robot falls silent
        and nothing it hears is acted on meanwhile; robots: the pause test command.
        """
        if self.rig.hardware:
            self._require_test_commands()
            send_test_command(self.addresses[robot_id], robot_id, self.signing_key_file, TEST_CMD_PAUSE_FRAMES,
                              seconds * 1000.0)
            time.sleep(seconds)
            return
        assert self.bridge is not None
        os.killpg(self.bridge.pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)
        finally:
            os.killpg(self.bridge.pid, signal.SIGCONT)

    def restart(self, robot_id: int) -> None:
        """Restart robot ``robot_id``'s firmware: its frame seq starts again at 0.

        Twin: the bridge process killed (no goodbye, as a reset) and a new one started on the same
        ports; robots: the reboot test command.
        """
        if self.rig.hardware:
            self._require_test_commands()
            send_test_command(self.addresses[robot_id], robot_id, self.signing_key_file, TEST_CMD_REBOOT, 1.0)
            return
        assert self.restart_bridge is not None
        self.bridge = self.restart_bridge()

    def _require_test_commands(self) -> None:
        if not self.rig.test_commands:
            import pytest

            pytest.skip("this test pauses or restarts a robot's firmware: give --firmware-test-commands "
                        "if the robots' firmware obeys the bring-up test commands (docs/firmware.md)")


@contextlib.contextmanager
def firmware(rig: Rig, processes: Processes, used: UsedPorts, tmp_path: Path, *, signing: bool = False,
             steps: int = 100, n_robots: int = 2) -> Iterator[Firmware]:
    """The firmware side for the hardware-capable tests.

    Twin: a real-time ``swarm-sim`` process with ``n_robots`` (MAVLink; signed when asked),
    running ``steps`` ticks without waiting for runtimes, stopped at the end.  Hardware: the
    given links (a test that needs signing skips without ``--signing-key``).
    """
    if rig.hardware:
        if signing and rig.signing_key_file is None:
            import pytest

            pytest.skip("this test needs --signing-key on real robots")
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
        argv += ["--signing-key", str(key_file)]

    def start_bridge() -> subprocess.Popen:
        ticks.unlink(missing_ok=True)
        bridge = processes.start(argv, "bridge")
        deadline = time.monotonic() + BRIDGE_READY_TIMEOUT_S
        while not any(line.get("event") == "ready" for line in read_jsonl(ticks)):
            assert bridge.poll() is None, f"the bridge exited: {processes.output('bridge')}"
            assert time.monotonic() < deadline, "the bridge did not get ready"
            time.sleep(0.05)
        return bridge

    plan = link_plan("mavlink", base, n_robots)
    fw = Firmware(rig, (1,), {k: plan.runtime_address(k) for k in range(1, n_robots + 1)}, summary, key_file,
                  start_bridge())

    def restart_bridge() -> subprocess.Popen:
        assert fw.bridge is not None
        # a reset, not a shutdown: stopped politely the bridge would tell the runtimes the episode is over
        processes.stop(fw.bridge, signal.SIGKILL)
        return start_bridge()

    fw.restart_bridge = restart_bridge
    try:
        yield fw
    finally:
        assert fw.bridge is not None
        processes.stop(fw.bridge, signal.SIGTERM)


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


@dataclass
class Observed:
    """What a robot reported while observed: its frames and heartbeats, each with its arrival time (monotonic s)."""

    frames: list[tuple[float, SensorFrame]] = field(default_factory=list)
    heartbeats: list[tuple[float, Heartbeat]] = field(default_factory=list)


def observe_link(address: str, robot_id: int, key: Path | None, seconds: float) -> Observed:
    """As :func:`observe_sensor_frames`, also keeping the firmware's Heartbeats and when each record arrived."""
    options: dict[str, object] = {"robot_id": robot_id, "role": "runtime"}
    if key is not None:
        options["signing_key_file"] = key
    seen = Observed()
    with open_link(address, **options) as link:
        end = time.monotonic() + seconds
        next_hello = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hello:
                link.send(Heartbeat(robot_id=robot_id, seq=0, role=Role.RUNTIME))
                next_hello = time.monotonic() + OBSERVER_HELLO_S
            record = link.recv(0.05)
            if isinstance(record, SensorFrame):
                seen.frames.append((time.monotonic(), record))
            elif isinstance(record, Heartbeat) and record.role is Role.FIRMWARE and record.robot_id == robot_id:
                seen.heartbeats.append((time.monotonic(), record))
    return seen


def send_test_command(address: str, robot_id: int, key: Path | None, command: int, param1: float) -> None:
    """One bring-up test command (COMMAND_LONG) to robot ``robot_id``'s firmware at ``address`` (MAVLink UDP).

    Sent as the robot's test tool (system = robot id, component 190), signed with the swarm key
    when the robot's link is signed; ``docs/firmware.md`` ("Test commands") lists the commands.
    """
    from runtime.keys import load_signing_key
    from runtime.links.dialect import swarm as dialect
    from runtime.links.mavlink_mapping import COMPONENT_FIRMWARE, COMPONENT_TESTER
    from runtime.links.mavlink_signing import FrameSigner, ReplayGuard, SigningConfig

    if not address.startswith("mavlink:udp"):
        import pytest

        pytest.skip(f"the test commands travel on MAVLink over UDP; this robot's link is {address}")
    host, port = address.rsplit(":", 2)[-2:]
    msg = dialect.MAVLink_command_long_message(robot_id, COMPONENT_FIRMWARE, command, 0, param1, 0, 0, 0, 0, 0, 0)
    frame = msg.pack(dialect.MAVLink(None, srcSystem=robot_id, srcComponent=COMPONENT_TESTER))
    if key is not None:
        signer = FrameSigner(SigningConfig(load_signing_key(None, key)), time.time, ReplayGuard(), 0)
        frame = signer.sign(frame, msg.crc_extra)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(frame, (host, int(port)))

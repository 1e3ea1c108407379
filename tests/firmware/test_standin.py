"""Real ``swarm-runtime`` processes against the C firmware's stand-in robot (``swarm-fw-standin``).

The stand-in is the reference firmware library with a HAL on sockets; alone (no bridge) it is a
robot on a bench: nothing within sensor range, its pose integrating its wheel speeds.  A
runtime drives it over MAVLink (unsigned and signed) and CAN (classic, authenticated; FD in test_can_parity.py), and
when the runtime is killed the firmware's own watchdog stops the wheels within 0.5 s.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest

from runtime.contract import CONTRACT_V1
from runtime.protocol import CAN_UDP_GROUP
from tests.support.firmware import standin_argv
from tests.support.keys import write_key_file
from tests.support.logs import read_jsonl
from tests.support.network import ANY_INTERFACE, free_udp_port
from tests.support.policies import make_test_model

pytestmark = pytest.mark.slow

TAU = CONTRACT_V1.tau_s
ROBOT = 4


@pytest.fixture(scope="module")
def forward_model(tmp_path_factory) -> Path:
    return make_test_model(tmp_path_factory.mktemp("models") / "forward.onnx", seed=1)


def _runtime(processes, name: str, model: Path, link: str, log: Path, key: Path | None, *extra: str):
    argv = [sys.executable, "-m", "runtime.cli", "--robot-id", str(ROBOT), "--model", str(model),
            "--firmware-link", link, "--log", str(log), "-q", "--guard", "off", *extra]
    argv += ["--signing-key", str(key)] if key is not None else []
    return processes.start(argv, name)


def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _links(kind: str) -> tuple[str, str]:
    """(the stand-in's link, the runtime's link) for a transport."""
    port = free_udp_port()
    if kind == "mavlink":
        return f"mavlink:udpin:127.0.0.1:{port}", f"mavlink:udpout:127.0.0.1:{port}"
    bus = f"can:udp_multicast:[{CAN_UDP_GROUP}]:{free_udp_port(ANY_INTERFACE)}"  # interface-local: on this host
    return bus, bus


# signed MAVLink runtimes drive the C firmware's robots in hil_tests ([c-firmware]); unsigned CAN ones in
# test_in_the_loop.py: here the two other cases
@pytest.mark.parametrize("kind,signed", [("mavlink", False), ("can", True)], ids=["mavlink", "can-authenticated"])
def test_a_runtime_drives_the_c_firmware_every_tick_and_its_exit_stop_stops_the_wheels(
        standin_program, processes, tmp_path, forward_model, kind, signed):
    key = write_key_file(tmp_path / "swarm.key") if signed else None
    fw_link, rt_link = _links(kind)
    fw_log, rt_log = tmp_path / "fw.jsonl", tmp_path / "rt.jsonl"
    robot = processes.start(standin_argv(standin_program, ROBOT, fw_link, key_file=key, log=fw_log), "robot")
    _wait_for(lambda: any(e["event"] == "start" for e in read_jsonl(fw_log)), 30, "the stand-in to start")
    runtime = _runtime(processes, "runtime", forward_model, rt_link, rt_log, key, "--max-ticks", "15",
                       *([] if signed or kind == "mavlink" else ["--insecure"]))
    assert runtime.wait(60) == 0, processes.output("runtime")
    time.sleep(0.2)
    assert processes.stop(robot, signal.SIGTERM) == 0, processes.output("robot")
    ticks = [e for e in read_jsonl(rt_log) if e.get("event") == "tick"]
    assert len(ticks) == 15 and all(t["frame_status"] == "OK" and t["action"] == 1 for t in ticks)
    seqs = [t["frame_seq"] for t in ticks]
    assert seqs == sorted(set(seqs)), "one command per frame, in order"
    links = read_jsonl(rt_log)[-1]["links"]["firmware"]
    assert links["malformed"] == 0 and links["rejected"] == 0
    events = read_jsonl(fw_log)
    commands = [e for e in events if e["event"] == "command"]
    assert len(commands) >= 15 and commands[-1]["action"] == -1, "the runtime's exit stop is the last command"
    final = events[-1]
    assert final["event"] == "exit" and final["counters"]["malformed"] == 0 and final["counters"]["rejected"] == 0
    wheels = [e for e in events if e["event"] == "wheels"]
    assert wheels[-1]["left_mps"] == 0.0 and wheels[-1]["right_mps"] == 0.0
    assert any(w["left_mps"] > 0.0 for w in wheels), "the wheels drove forward"


def test_a_killed_runtime_the_firmware_watchdog_stops_the_wheels_within_half_a_second(
        standin_program, processes, tmp_path, forward_model):
    fw_link, rt_link = _links("mavlink")
    fw_log, rt_log = tmp_path / "fw.jsonl", tmp_path / "rt.jsonl"
    robot = processes.start(standin_argv(standin_program, ROBOT, fw_link, log=fw_log), "robot")
    runtime = _runtime(processes, "runtime", forward_model, rt_link, rt_log, None)
    _wait_for(lambda: sum(e["event"] == "command" for e in read_jsonl(fw_log)) >= 5, 60, "5 commands")
    processes.stop(runtime, signal.SIGKILL)  # no goodbye: no stop command
    time.sleep(0.5 + 2 * TAU)
    processes.stop(robot, signal.SIGTERM)
    events = read_jsonl(fw_log)
    last_command = [e for e in events if e["event"] == "command"][-1]
    stopped = [e for e in events if e["event"] == "status" and e["status"] == "STOPPED_BY_TIMEOUT"]
    assert last_command["action"] == 1, "the robot was driving"
    assert len(stopped) == 1
    delay = stopped[0]["t_s"] - last_command["t_s"]
    # 0.5 s by the firmware's millisecond clock (hence 1 ms below), and not a poll period later
    assert 0.499 <= delay <= 0.5 + 0.02, f"the watchdog stopped the wheels {delay:.4f} s after the last command"
    wheels = [e for e in events if e["event"] == "wheels" and e["t_s"] >= stopped[0]["t_s"] - 0.001]
    assert wheels and wheels[0]["left_mps"] == 0.0 and wheels[0]["right_mps"] == 0.0
    assert events[-1]["counters"]["watchdog_stops"] == 1


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "authenticated"])
def test_a_can_fd_runtime_endpoint_and_the_c_firmware_understand_each_other(standin_program, processes, tmp_path,
                                                                           signed):
    from runtime.links import open_link
    from runtime.messages import Heartbeat, Role, SensorFrame, WheelCommand

    key = write_key_file(tmp_path / "swarm.key") if signed else None
    bus = f"can:udp_multicast:[{CAN_UDP_GROUP}]:{free_udp_port(ANY_INTERFACE)}"
    fw_log = tmp_path / "fw.jsonl"
    robot = processes.start(standin_argv(standin_program, ROBOT, bus, key_file=key, fd=True, log=fw_log), "robot")
    options = {"robot_id": ROBOT, "role": "runtime", "fd": True, **({"signing_key_file": key} if key else {})}
    frames: list[SensorFrame] = []
    with open_link(bus, **options) as link:
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            record = link.recv(0.05)
            if isinstance(record, SensorFrame):
                frames.append(record)
                link.send(WheelCommand(ROBOT, record.seq, 0.04, 0.0, 1))
            elif isinstance(record, Heartbeat):
                assert record.role is Role.FIRMWARE
        stats = link.stats.as_dict()
    processes.stop(robot, signal.SIGTERM)
    assert len(frames) >= 8 and stats["malformed"] == 0 and stats["rejected"] == 0
    final = read_jsonl(fw_log)[-1]["counters"]
    assert final["commands"] >= 7 and final["malformed"] == 0 and final["rejected"] == 0
    assert final["frames_sent"] >= len(frames)


def test_a_stand_in_robot_that_powers_down_tells_its_runtime_which_stops_and_exits_0(
        standin_program, processes, tmp_path, forward_model):
    fw_link, rt_link = _links("mavlink")
    fw_log, rt_log = tmp_path / "fw.jsonl", tmp_path / "rt.jsonl"
    robot = processes.start(standin_argv(standin_program, ROBOT, fw_link, log=fw_log), "robot")
    runtime = _runtime(processes, "runtime", forward_model, rt_link, rt_log, None)
    _wait_for(lambda: sum(e["event"] == "command" for e in read_jsonl(fw_log)) >= 3, 60, "3 commands")
    assert processes.stop(robot, signal.SIGTERM) == 0
    assert runtime.wait(10) == 0, processes.output("runtime")
    events = [line.get("event") for line in read_jsonl(rt_log)]
    assert "firmware_shutdown" in events and events[-1] == "exit"


@pytest.mark.parametrize("last_byte", [b"\n", b"\r", b" ", b"A"])
def test_the_c_firmware_reads_a_raw_key_as_the_runtime_does_whatever_its_last_byte(standin_program, tmp_path, last_byte):
    """32 bytes are a raw key even when the last looks like whitespace (1 random key in ~85 does):
    the stand-in once stripped it first and refused keys that swarm-runtime accepts."""
    import subprocess

    from runtime.keys import load_signing_key

    key = bytes(range(1, 32)) + last_byte
    key_file = write_key_file(tmp_path / "swarm.key", key)
    assert load_signing_key(signing_key_file=key_file) == key
    port = free_udp_port("127.0.0.1")
    argv = standin_argv(standin_program, ROBOT, f"mavlink:udpin:127.0.0.1:{port}", key_file=key_file)
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        try:
            _, err = proc.communicate(timeout=1.5)
        except subprocess.TimeoutExpired:
            return  # still running: the key was taken
        pytest.fail(f"the stand-in exited {proc.returncode}: {err.decode().strip()}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

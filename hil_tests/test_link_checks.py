"""Checks of a robot that need nothing but its link: they run on the twin, the C firmware and real robots.

Each test watches what the robot reports (its SensorFrames and Heartbeats, taking the
runtime's seat with :func:`tests.support.rig.observe_link`) and what the runtime under test
logs -- never the twin's ground truth:

* frames come every tick (5 Hz, seq + 1, the firmware's clock advancing by tau), heartbeats
  every second, and the runtime answers each frame within a fraction of a tick (p50 / p99);
* when the robot's frames stop, its runtime stops it (failsafe) and drives again when they come
  back; a runtime killed and started again rejoins; a firmware that restarts (its seq starts
  again at 0) is followed by a fresh window;
* a runtime without the swarm key cannot drive a signed robot; a key holder's command for
  another robot, replays of a genuine signed command, junk and datagrams over the size limit
  move no robot and cost it no frame.

On real robots the pause and restart checks use the bring-up test commands
(``--firmware-test-commands``, ``docs/firmware.md``); on the twin they stop or restart the
bridge process.
"""

from __future__ import annotations

import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1
from runtime.messages import RobotStatus, WheelCommand
from tests.support.logs import read_jsonl
from tests.support.rig import firmware, observe_link

pytestmark = pytest.mark.slow

TAU = CONTRACT_V1.tau_s


def _runtime(processes, name: str, robot: int, address: str, model: Path, log: Path, key: Path | None, *extra: str):
    # a lone robot with a driving model: the guard would stop it (no neighbour)
    argv = [sys.executable, "-m", "runtime.cli", "--robot-id", str(robot), "--model", str(model),
            "--firmware-link", address, "--log", str(log), "-q", "--guard", "off", *extra]
    if key is not None:
        argv += ["--signing-key", str(key)]
    return processes.start(argv, name)


def _ticks(log: Path) -> list[dict]:
    return [line for line in read_jsonl(log) if line.get("event") == "tick"]


def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _still(frames) -> bool:
    return len({f.pose for _, f in frames}) == 1


def _host_port(address: str) -> tuple[str, int]:
    host, port = address.rsplit(":", 2)[-2:]
    return host, int(port)


# ---- rates and latency ------------------------------------------------------------------------------
def test_sensor_frames_come_every_tick_and_heartbeats_every_second(rig, processes, used, tmp_path):
    with firmware(rig, processes, used, tmp_path) as fw:
        robot = fw.robot_ids[0]
        seen = observe_link(fw.addresses[robot], robot, fw.signing_key_file, 3.5)
    frames = seen.frames[1:]  # from the first one that reached the observer's seat
    assert len(frames) >= 8, f"only {len(seen.frames)} frames in 3.5 s"
    seqs = [f.seq for _, f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "seq + 1 per frame, none lost on this link"
    assert np.allclose(np.diff([f.time_s for _, f in frames]), TAU, atol=1e-3), "the firmware clock advances by tau"
    arrivals = [t for t, _ in frames]
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    print(f"\n[{rig.name}] {rate:.2f} frames/s, interval p50 {1000 * np.median(np.diff(arrivals)):.1f} ms, "
          f"{len(seen.heartbeats)} heartbeats in 3.5 s")
    assert 4.5 <= rate <= 5.5
    assert len(seen.heartbeats) >= 2 and all(h.robot_id == robot for _, h in seen.heartbeats)


def test_the_runtime_answers_every_frame_within_a_fraction_of_a_tick(rig, processes, used, tmp_path,
                                                                       varied_model):
    with firmware(rig, processes, used, tmp_path) as fw:
        robot = fw.robot_ids[0]
        log = tmp_path / "robot.jsonl"
        proc = _runtime(processes, "runtime", robot, fw.addresses[robot], varied_model, log, fw.signing_key_file,
                        "--max-ticks", "25")
        assert proc.wait(60) == 0, processes.output("runtime")
    ticks = _ticks(log)
    assert len(ticks) == 25 and all(t["trigger"] == "timer" for t in ticks)
    response = np.array([t["response_ms"] for t in ticks])
    compute = np.array([t["latency_ms"] for t in ticks])
    print(f"\n[{rig.name}] response (trigger -> command sent) p50 {np.percentile(response, 50):.2f} ms, "
          f"p99 {np.percentile(response, 99):.2f} ms; features + inference + send p50 "
          f"{np.percentile(compute, 50):.2f} ms, p99 {np.percentile(compute, 99):.2f} ms")
    # the command leaves within a quarter tick of its trigger (which is a quarter tick after the frame)
    assert np.percentile(response, 99) < 1000 * TAU / 4
    assert read_jsonl(log)[-1]["stats"]["deadline_misses"] == 0


# ---- when frames stop, when the runtime or the firmware restarts -------------------------------------
def test_when_the_robots_frames_stop_its_runtime_stops_it_and_drives_again_when_they_return(
        rig, processes, used, tmp_path, forward_model):
    with firmware(rig, processes, used, tmp_path, steps=200) as fw:
        robot = fw.robot_ids[0]
        log = tmp_path / "robot.jsonl"
        proc = _runtime(processes, "runtime", robot, fw.addresses[robot], forward_model, log, fw.signing_key_file)
        _wait_for(lambda: len(_ticks(log)) >= 5, 60, "5 policy steps")
        fw.pause_frames(robot, 1.2)
        paused_until = len(_ticks(log))
        _wait_for(lambda: len(_ticks(log)) >= paused_until + 4, 10, "policy steps after the pause")
        processes.stop(proc, signal.SIGTERM)
    lines = read_jsonl(log)
    first_tick = next(line["t_s"] for line in lines if line.get("event") == "tick")
    # (a runtime also stops its robot before its first frame: those stops are not this one)
    stops = [line for line in lines if line.get("event") == "stop" and line.get("reason") == "failsafe"
             and line["t_s"] > first_tick]
    assert stops, "the runtime sent no failsafe stop while the frames had stopped"
    before = [line for line in lines if line.get("event") == "tick" and line["t_s"] < stops[0]["t_s"]]
    after = [line for line in lines if line.get("event") == "tick" and line["t_s"] > stops[-1]["t_s"]]
    # no frame for more than 2 tau: stop at once (the timer fires within a tick of that moment)
    assert stops[0]["t_s"] - before[-1]["t_s"] <= 0.4 + TAU + 0.1
    assert len(after) >= 3 and lines[-1]["stats"]["failsafe_entries"] >= 1, "it drives again once frames return"


def test_a_killed_runtime_started_again_rejoins_and_drives_its_robot(rig, processes, used, tmp_path,
                                                                     forward_model):
    with firmware(rig, processes, used, tmp_path, steps=200) as fw:
        robot = fw.robot_ids[0]
        first, second = tmp_path / "first.jsonl", tmp_path / "second.jsonl"
        proc = _runtime(processes, "first", robot, fw.addresses[robot], forward_model, first, fw.signing_key_file)
        _wait_for(lambda: len(_ticks(first)) >= 5, 60, "the first runtime's policy steps")
        processes.stop(proc, signal.SIGKILL)
        started = time.monotonic()
        proc = _runtime(processes, "second", robot, fw.addresses[robot], forward_model, second, fw.signing_key_file,
                        "--max-ticks", "10")
        assert proc.wait(60) == 0, processes.output("second")
        took = time.monotonic() - started
    ticks = _ticks(second)
    assert len(ticks) == 10
    assert all(t["frame_status"] == "OK" for t in ticks[3:]), "its commands drive the robot again"
    print(f"\n[{rig.name}] the restarted runtime ran 10 ticks {took:.1f} s after it was started")


def test_a_firmware_restart_starts_a_fresh_window_and_the_runtime_goes_on(rig, processes, used, tmp_path,
                                                                            varied_model):
    with firmware(rig, processes, used, tmp_path, steps=300) as fw:
        robot = fw.robot_ids[0]
        log = tmp_path / "robot.jsonl"
        proc = _runtime(processes, "runtime", robot, fw.addresses[robot], varied_model, log, fw.signing_key_file)
        _wait_for(lambda: len(_ticks(log)) >= 5, 60, "5 policy steps")
        fw.restart(robot)
        _wait_for(lambda: _ticks(log)[-1]["stats"]["restarts"] >= 1, 20, "the runtime to see the restart")
        restarted_at = len(_ticks(log))
        _wait_for(lambda: len(_ticks(log)) >= restarted_at + 5, 10, "policy steps after the restart")
        processes.stop(proc, signal.SIGTERM)
    ticks = _ticks(log)
    seqs = [t["frame_seq"] for t in ticks]
    back = [k for k in range(1, len(seqs)) if seqs[k] < seqs[k - 1]]
    assert len(back) == 1, f"the frame seq went back once (the restart): {seqs}"
    assert seqs[back[0]] < 5 and len(seqs) - back[0] >= 5, "the new firmware's frames are acted on from seq 0 on"
    assert ticks[-1]["stats"]["restarts"] == 1


# ---- what a robot must refuse -------------------------------------------------------------------------
def test_a_runtime_without_the_swarm_key_cannot_drive_a_signed_robot(rig, processes, used, tmp_path,
                                                                      forward_model):
    with firmware(rig, processes, used, tmp_path, signing=True) as fw:
        robot = fw.robot_ids[0]
        log = tmp_path / "unkeyed.jsonl"
        proc = _runtime(processes, "unkeyed", robot, fw.addresses[robot], forward_model, log, None)
        time.sleep(1.5)  # it starts and sends (unsigned) heartbeats and stops
        seen = observe_link(fw.addresses[robot], robot, fw.signing_key_file, 2.0)
        processes.stop(proc, signal.SIGTERM)
    assert len(seen.frames) >= 5, "the observer (holding the key) gets the robot's frames"
    assert _still(seen.frames), "the unkeyed runtime moved the robot"
    assert not [t for t in _ticks(log) if t["action"] >= 0], "the unkeyed runtime never got a frame to act on"


def _send_for(address: str, datagrams, seconds: float, rate_hz: float = 50.0, delay_s: float = 0.0) -> int:
    """Send every datagram of ``datagrams`` ``rate_hz`` times a second for ``seconds``, after ``delay_s``."""
    host, port = _host_port(address)
    sent = 0
    time.sleep(delay_s)
    end = time.monotonic() + seconds
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while time.monotonic() < end:
            for data in datagrams:
                try:
                    sock.sendto(data, (host, port))
                    sent += 1
                except OSError:
                    pass  # a refused or oversized send: the attack goes on
            time.sleep(1.0 / rate_hz)
    return sent


def _key(fw) -> bytes | None:
    from runtime.keys import load_signing_key

    return load_signing_key(None, fw.signing_key_file) if fw.signing_key_file is not None else None


def _command_datagram(target: int, key: bytes | None) -> bytes:
    """A forward WheelCommand for ``target`` as its runtime sends it (signed with ``key``)."""
    from runtime.links.mavlink_codec import MavlinkCodec
    from runtime.links.mavlink_signing import ReplayGuard, SigningConfig

    codec = MavlinkCodec("runtime", target, signing=SigningConfig(key) if key else None, replay_guard=ReplayGuard())
    return codec.encode(WheelCommand(target, 1, 0.04, 0.0, 1))


def test_a_key_holders_commands_for_another_robot_move_no_robot(rig, processes, used, tmp_path):
    with firmware(rig, processes, used, tmp_path) as fw:
        robot = fw.robot_ids[0]
        if not fw.addresses[robot].startswith("mavlink:udp"):
            pytest.skip("sends MAVLink datagrams to the robot's port")
        other = robot + 1
        command = _command_datagram(other, _key(fw))  # signed like a genuine runtime's, for another robot
        rogue = threading.Thread(target=_send_for, args=(fw.addresses[robot], [command], 2.5), daemon=True)
        rogue.start()
        seen = observe_link(fw.addresses[robot], robot, fw.signing_key_file, 2.5)
        rogue.join()
    assert len(seen.frames) >= 8
    assert _still(seen.frames), f"robot {robot} followed commands for robot {other}"


def test_replays_of_a_genuine_signed_command_move_the_robot_once_only(rig, processes, used, tmp_path):
    with firmware(rig, processes, used, tmp_path, signing=True) as fw:
        robot = fw.robot_ids[0]
        if not fw.addresses[robot].startswith("mavlink:udp"):
            pytest.skip("sends MAVLink datagrams to the robot's port")
        command = _command_datagram(robot, _key(fw))  # one genuine command: forward
        _send_for(fw.addresses[robot], [command], 0.01)  # sent once: the robot drives until its watchdog fires
        time.sleep(0.5 + 2 * TAU)
        replayer = threading.Thread(target=_send_for, args=(fw.addresses[robot], [command], 2.5, 20.0), daemon=True)
        replayer.start()
        seen = observe_link(fw.addresses[robot], robot, fw.signing_key_file, 2.5)
        replayer.join()
    assert len(seen.frames) >= 8
    assert _still(seen.frames), "a replayed command moved the robot again"
    assert all(f.status is RobotStatus.STOPPED_BY_TIMEOUT for _, f in seen.frames), \
        "a replay was taken as a valid command (it would have reset the watchdog)"


def test_junk_and_datagrams_over_the_size_limit_cost_the_robot_no_frame(rig, processes, used, tmp_path):
    rng = np.random.default_rng(5)
    junk = [b"\xfd" * 65507, bytes(rng.integers(0, 256, 1473, dtype=np.uint8)), b"\xfd\x09\x00" * 300,
            bytes(rng.integers(0, 256, 60, dtype=np.uint8)), b""]
    quiet_s, flood_s = 2.0, 2.5
    with firmware(rig, processes, used, tmp_path) as fw:
        robot = fw.robot_ids[0]
        if not fw.addresses[robot].startswith("mavlink:udp"):
            pytest.skip("sends datagrams to the robot's MAVLink port")
        started = time.monotonic()
        flood = threading.Thread(target=_send_for, args=(fw.addresses[robot], junk, flood_s, 50.0, quiet_s),
                                 daemon=True)
        flood.start()
        seen = observe_link(fw.addresses[robot], robot, fw.signing_key_file, quiet_s + flood_s)
        flood.join()
    first = seen.frames[0][0]  # frames count from the first that reached the observer
    before = [t for t, _ in seen.frames if first < t < started + quiet_s]
    during = [t for t, _ in seen.frames if t >= started + quiet_s + TAU]
    rate_before = len(before) / (started + quiet_s - first)
    rate_during = len(during) / (flood_s - TAU)
    print(f"\n[{rig.name}] frames/s without junk {rate_before:.1f}, under {50 * len(junk)} junk datagrams/s "
          f"{rate_during:.1f}")
    assert rate_during >= 0.8 / TAU, "the robot lost frames to the junk"
    assert _still(seen.frames)

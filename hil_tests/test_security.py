"""Attacks on the MAVLink links by a rogue process, against real processes, and that each fails.

* With signing on, a rogue sending unsigned and forged WheelCommands moves no robot (on the
  twin: a signed real-time bridge, no runtimes; with ``--firmware-link mavlink:...
  --signing-key KEY``, on a real idle robot).  The control (the same rogue without
  signing does move the robot) is in ``tests/sim_bridge/test_bridge.py``.
* A keyless rogue listening to a signed swarm's multicast neighbour link replays the
  NeighbourStates it hears to the bridge's ``udpin`` ports: the bridge keeps answering the
  robots' runtimes (a reply address is learned only from a verified frame of the robot's
  runtime component, and pinned).
* Unsigned: a rogue sends SensorFrames to a runtime's ``udpout`` socket from another
  address (the kernel drops them: the socket is connected), and valid frames carrying a
  robot's id to the bridge's ``udpin`` port (the pinned reply address does not move).
* A rogue floods the bridge's and the runtimes' ports with 65 KB datagrams of 0xFD bytes:
  each is dropped unread (the datagram size limit), every runtime keeps its deadline.

Each attack runs inside a real-time ``swarm-sil`` episode; the figures (per robot, over the
same number of bridge ticks before and during the attack: SensorFrames accepted, failsafe
entries, stop commands, restarts, ticks acted on the rogue's frames) are printed
(``pytest -s``).  Every attack test fails against a tree without these defences (a copy of
it with this file and ``tests/support`` beside it shows the attacks succeed).
"""

from __future__ import annotations

import json
import random
import signal
import sys
from pathlib import Path

import pytest

from runtime.protocol import interface_local_group, sil_radio_address
from tests.support.attacks import AttackWindow, format_figures, runtime_pid, udp_ports_of
from tests.support.keys import write_key_file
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

#: Prologue of every rogue below: argv[1] is the file it creates once it attacks; SIGTERM
#: ends it after printing what it sent (one JSON line).
_ROGUE_PROLOGUE = r"""
import json, signal, socket, struct, sys, time
ready, sent = sys.argv[1], {"datagrams": 0}
def _done(*_):
    print(json.dumps(sent), flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, _done)
def attacking():
    open(ready, "w").close()
"""

#: Attack 1: keyless; joins the neighbour group and replays every frame it hears to the
#: bridge's udpin port of the robot that sent it (port base + system id).
REPLAY_ROGUE = _ROGUE_PROLOGUE + r"""
group, port, port_base = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
radio = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)  # the radio is an IPv6 interface-local group
radio.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
radio.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
radio.bind(("::", port))
radio.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, socket.inet_pton(socket.AF_INET6, group) + bytes(4))
out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
attacking()
while True:
    data = radio.recv(65535)
    if len(data) > 6 and data[0] == 0xFD and 1 <= data[5] <= 250:
        out.sendto(data, ("127.0.0.1", port_base + data[5]))
        sent["datagrams"] += 1
"""

#: Attack 3a: SensorFrames for the robot (seq from ROGUE_SEQ on, random readings) to the
#: runtime's own udpout port, from the rogue's address, 20 a second.
FRAME_ROGUE = _ROGUE_PROLOGUE + r"""
import random
from runtime.links.mavlink_codec import MavlinkCodec
from runtime.messages import SensorFrame
port, robot, seq = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
codec, out, rng = MavlinkCodec("firmware", robot), socket.socket(socket.AF_INET, socket.SOCK_DGRAM), random.Random(7)
attacking()
while True:
    frame = SensorFrame(robot, seq, 100.0 + 0.05 * sent["datagrams"], tuple(rng.uniform(0.0, 0.06) for _ in range(8)),
                        (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3.0, 3.0)))
    out.sendto(codec.encode(frame), ("127.0.0.1", port))
    sent["datagrams"] += 1
    seq += 1
    time.sleep(0.05)
"""

#: Attack 3b: valid frames carrying the robot's id, as its runtime (component 191), to the
#: bridge's udpin port for that robot, 20 a second: each used to move the reply address.
HELLO_ROGUE = _ROGUE_PROLOGUE + r"""
from runtime.links.mavlink_codec import MavlinkCodec
from runtime.messages import Heartbeat, Role
port, robot = int(sys.argv[2]), int(sys.argv[3])
codec, out = MavlinkCodec("runtime", robot), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
attacking()
while True:
    out.sendto(codec.encode(Heartbeat(robot, sent["datagrams"], Role.RUNTIME)), ("127.0.0.1", port))
    sent["datagrams"] += 1
    time.sleep(0.05)
"""

#: Attack 4: 65,507-byte datagrams of 0xFD to every port given, `rate` a second to each.
FLOOD_ROGUE = _ROGUE_PROLOGUE + r"""
rate, ports = float(sys.argv[2]), [int(p) for p in sys.argv[3].split(",")]
out, flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), b"\xfd" * 65507
attacking()
next_s = time.monotonic()
while True:
    for p in ports:
        try:
            out.sendto(flood, ("127.0.0.1", p))
            sent["datagrams"] += 1
        except OSError:
            pass  # a full buffer or an ICMP refusal: the flood goes on
    next_s += 1.0 / rate
    time.sleep(max(0.0, next_s - time.monotonic()))
"""

#: the seq numbers of the rogue's SensorFrames (far above any genuine frame of a short run)
ROGUE_SEQ = 1_000_000
#: bridge ticks (0.2 s) of each measuring window, before and during an attack
WINDOW_TICKS = 15
#: attack 4: flood datagrams a second to each port (the old parser spent ~30 ms on each)
FLOOD_RATE = 50
#: a robot keeps at least this share of its SensorFrames during an attack (load on a shared
#: machine costs a few; every attack this suite reproduces cost most of them)
KEPT_SHARE = 0.7


# ---- a rogue with no key, or a wrong one, moves no robot ------------------------------------------------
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
    import numpy as np

    from runtime.policy import OnnxPolicy
    from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
    from runtime.guard import GuardConfig
    from training.evaluate import EvalConfig, run_test

    key = write_key_file(tmp_path / "swarm.key", hex_digits=True)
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


# ---- attacks inside a real-time swarm-sil episode ----------------------------------------------------
def _attack_run(tmp_path: Path, processes, used, model: Path, n_robots: int, rogue_argv, *, signed: bool = False,
                neighbour_group: str | None = None, rogue_seq_from: int | None = None):
    """One real-time swarm-sil episode with a rogue started mid-run; returns (report, window, rogue output)."""
    from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil

    base = free_port_base(n_robots)
    used.ports += [base + k for k in range(1, n_robots + 1)]
    logs = tmp_path / "logs"
    neighbour_link = None
    radio_port = None
    if neighbour_group is not None:
        radio_port = free_port_base(1) + 1
        neighbour_link = sil_radio_address(radio_port, neighbour_group)
    ready = tmp_path / "rogue.ready"
    window = AttackWindow(
        logs={k: logs / f"robot{k}.jsonl" for k in range(1, n_robots + 1)},
        start_rogue=lambda: processes.start(rogue_argv(ready, base, radio_port), "rogue"),
        ready_file=ready,
        window_ticks=WINDOW_TICKS,
        rogue_seq_from=rogue_seq_from,
        stop_rogue=lambda proc: processes.stop(proc, signal.SIGTERM),
    )
    steps = window.settle_ticks + 3 * window.window_ticks + 15
    config = SilConfig(task="dispersion", n_robots=n_robots, steps=steps, seed=3, model=model, port_base=base,
                       stop_when_settled=False, work_dir=logs, keep_logs=True, neighbour_link=neighbour_link,
                       signing_key_file=write_key_file(tmp_path / "swarm.key") if signed else None)
    report = run_sil(config, on_tick=window.on_tick)
    if window.rogue is not None and window.rogue.poll() is None:
        processes.stop(window.rogue, signal.SIGTERM)
    lines = [line for line in processes.output("rogue").splitlines() if line.startswith("{")]
    sent = json.loads(lines[-1]) if lines else {}
    return report, window, sent


def _print(title: str, figures: dict, extra: dict) -> None:
    names = ("frames", "failsafe_entries", "stops", "restarts", "rogue_actions", "deadline_misses")
    print("\n" + format_figures(title, figures, names))
    print("  " + json.dumps(extra))


def _assert_robots_kept_their_frames(figures: dict) -> None:
    for k, f in figures.items():
        assert f["frames_before"] >= WINDOW_TICKS // 2, f"robot {k} was not running before the attack: {f}"
        assert f["frames_during"] >= KEPT_SHARE * f["frames_before"], f"robot {k} lost its SensorFrames: {f}"
        assert f["failsafe_entries_during"] == 0, f"robot {k} went to failsafe during the attack: {f}"


@pytest.mark.twin
def test_attack1_a_keyless_rogue_replaying_heard_neighbour_states_to_the_bridge_takes_no_robot_away(
        varied_model, processes, used, tmp_path):
    group = interface_local_group(random.getrandbits(32))  # the runtimes' radio, on this machine only

    def rogue(ready, base, radio_port):
        return [sys.executable, "-c", REPLAY_ROGUE, str(ready), group, str(radio_port), str(base)]

    report, window, sent = _attack_run(tmp_path, processes, used, varied_model, 4, rogue, signed=True,
                                       neighbour_group=group)
    figures = window.figures()
    _print("attack 1: signed 4-robot swarm-sil, replayed neighbour states to the bridge's udpin ports", figures,
           {"replayed_datagrams": sent.get("datagrams", 0), "ok": report.ok})
    assert report.ok
    assert sent.get("datagrams", 0) >= 2 * WINDOW_TICKS, "the rogue heard and replayed the signed neighbour states"
    _assert_robots_kept_their_frames(figures)
    for k, f in figures.items():
        assert f["stops_during"] == 0, f"robot {k} sent stop commands during the attack: {f}"


@pytest.mark.twin
def test_attack3_sensor_frames_sent_to_a_runtimes_udpout_socket_from_another_address_are_never_acted_on(
        varied_model, processes, used, tmp_path):
    def rogue(ready, base, radio_port):
        ports = udp_ports_of(runtime_pid(1))
        assert len(ports) == 1, f"robot 1's runtime should hold one UDP socket (its firmware link): {ports}"
        return [sys.executable, "-c", FRAME_ROGUE, str(ready), str(ports[0]), "1", str(ROGUE_SEQ)]

    report, window, sent = _attack_run(tmp_path, processes, used, varied_model, 2, rogue, rogue_seq_from=ROGUE_SEQ)
    figures = window.figures()
    _print("attack 3a: unsigned, rogue SensorFrames to robot 1's udpout socket", figures,
           {"rogue_frames_sent": sent.get("datagrams", 0), "ok": report.ok})
    assert report.ok
    assert sent.get("datagrams", 0) >= WINDOW_TICKS, "the rogue sent its frames"
    _assert_robots_kept_their_frames(figures)
    first = figures[1]
    assert first["rogue_actions_during"] == 0, f"the runtime acted on the rogue's frames: {first}"
    assert first["restarts_during"] == 0, f"the rogue's frames made the runtime restart its window: {first}"
    assert first["frames_during"] <= first["frames_before"] + 3, f"the runtime took the rogue's frames: {first}"


@pytest.mark.twin
def test_attack3_valid_frames_with_a_robots_id_do_not_move_the_bridges_reply_address(
        varied_model, processes, used, tmp_path):
    def rogue(ready, base, radio_port):
        return [sys.executable, "-c", HELLO_ROGUE, str(ready), str(base + 1), "1"]

    report, window, sent = _attack_run(tmp_path, processes, used, varied_model, 2, rogue)
    figures = window.figures()
    _print("attack 3b: unsigned, robot 1's runtime impersonated at the bridge's udpin port", figures,
           {"rogue_frames_sent": sent.get("datagrams", 0), "ok": report.ok})
    assert report.ok
    assert sent.get("datagrams", 0) >= WINDOW_TICKS, "the rogue sent its frames"
    _assert_robots_kept_their_frames(figures)
    assert figures[1]["stops_during"] == 0, f"robot 1 sent stop commands during the attack: {figures[1]}"


@pytest.mark.twin
def test_attack4_floods_of_0xfd_datagrams_at_the_bridge_and_the_runtimes_cost_no_deadline(
        varied_model, processes, used, tmp_path):
    n = 2

    def rogue(ready, base, radio_port):
        ports = [base + k for k in range(1, n + 1)] + [p for k in range(1, n + 1) for p in udp_ports_of(runtime_pid(k))]
        return [sys.executable, "-c", FLOOD_ROGUE, str(ready), str(FLOOD_RATE), ",".join(str(p) for p in ports)]

    report, window, sent = _attack_run(tmp_path, processes, used, varied_model, n, rogue)
    figures = window.figures()
    cpu = window.bridge_cpu_share()
    at_bridge = [robot["link"]["malformed"] for robot in report.summary["robots"]]
    _print(f"attack 4: 65,507-byte 0xFD datagrams, {FLOOD_RATE}/s to each bridge port and each runtime socket", figures,
           {"flood_datagrams_sent": sent.get("datagrams", 0), "malformed_at_bridge": at_bridge,
            "bridge_cpu_share_before_during": cpu, "ok": report.ok})
    assert report.ok
    assert sent.get("datagrams", 0) >= FLOOD_RATE * 2 * n * WINDOW_TICKS * 0.2 * 0.5, "the rogue flooded"
    assert all(m > 0 for m in at_bridge), "the flood reached the bridge (and was counted, not parsed)"
    _assert_robots_kept_their_frames(figures)
    if cpu is not None:
        assert cpu[1] - cpu[0] < 0.25, f"the flood cost the bridge {cpu[1] - cpu[0]:.0%} of a core"
    for k, f in figures.items():
        assert f["deadline_misses_during"] == 0, f"robot {k} missed deadlines during the flood: {f}"

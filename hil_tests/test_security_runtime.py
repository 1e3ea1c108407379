"""Attacks on what a robot's runtime trusts, against real ``swarm-runtime`` processes.

* a NeighbourState stamped far in the future (4294967 s) used to hide that neighbour for
  good (newest stamp wins): now refused, the neighbour stays in use, no action changes;
* a spoofed NeighbourState only slightly newer than the genuine one (within a tick) still
  wins on an unsigned link -- the documented limit -- and is refused on a signed one;
* an edited model is refused with one line, exit 2; ``--log`` on a full disk: stop sent,
  exit 0, one warning.

The neighbour attacks run one runtime (robot 3) against a scripted firmware
(:class:`tests.support.feeder.FrameFeeder`: a robot standing still) that also plays robot 5
on a multicast neighbour link; the rogue is a separate process on that link.  Each attack
run is compared frame by frame with a run without the rogue (same inputs, so the same
actions), and the figures are printed (``pytest -s``).  Measured the same way against the
runtime before stamps were judged by the receiver's clock: the far-future state left robot
5 absent in 16 of 16 attacked ticks and changed 16 of 16 actions; the slightly newer spoof
was used in 17 of 17 and changed 15 (unsigned, as now).
"""

from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import onnx
import pytest

from runtime.contract import CONTRACT_V1
from runtime.messages import NeighbourState, SensorFrame
from tests.support.feeder import FrameFeeder
from tests.support.keys import write_key_file
from tests.support.logs import read_jsonl
from tests.support.network import radio_address

pytestmark = [pytest.mark.twin, pytest.mark.slow]

ME, NEIGHBOUR = 3, 5
FRAMES = 30
ATTACK_FROM_FRAME = 8  # the rogue attacks after this frame
GENUINE_OFFSET = (0.3, 0.0)  # robot 5 stands 0.3 m from robot 3 ...
SPOOF_OFFSET = (0.0, -0.6)  # ... the spoofer claims it is here (0.6 m away, where this policy acts otherwise)
FAR_FUTURE_S = 4_294_967.0
HISTORY = CONTRACT_V1.history_k  # steps in the policy's window

ROGUE = r"""
import sys, time
from pathlib import Path
from runtime.links import open_link
from runtime.messages import NeighbourState
mode, address, robot, dx, dy, ready = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), Path(sys.argv[6])
link = open_link(address, role="bridge")  # hears every state on the radio, speaks for anyone
go = ready.with_suffix(".go")
ready.write_text("ready")
while not go.exists():  # started early (its start-up takes seconds on a loaded machine); attacks when told
    time.sleep(0.01)
while True:
    if mode == "future":
        link.send(NeighbourState(robot, 1, 4294967.0, (9.0, 9.0, 0.0), (0.1,) * 8))
        time.sleep(0.05)
        continue
    heard = link.recv(0.5)
    if isinstance(heard, NeighbourState) and heard.robot_id == robot:  # a genuine state: outbid it by 0.1 s
        x, y, yaw = heard.pose
        link.send(NeighbourState(robot, heard.seq, heard.time_s + 0.1, (x + dx, y + dy, yaw), heard.readings_m))
"""


def genuine_state(t: int, frame: SensorFrame) -> list[NeighbourState]:
    x, y, _ = frame.pose
    return [NeighbourState(NEIGHBOUR, t, frame.time_s, (x + GENUINE_OFFSET[0], y + GENUINE_OFFSET[1], 0.0), (0.1,) * 8)]


@dataclass
class RunResult:
    """One runtime run: per frame seq the action and robot 5's entry in the tick log; the last stats."""

    actions: dict[int, int]
    neighbour: dict[int, dict | None]  # frame seq -> robot 5's candidate entry (None: not held)
    used: dict[int, bool]  # frame seq -> robot 5 filled a neighbour block
    stats: dict
    links: dict
    attack_from: int | None


def run_runtime(processes, tmp_path: Path, name: str, model: Path, *, rogue: str | None = None,
                key: Path | None = None) -> RunResult:
    radio = radio_address()
    log = tmp_path / f"{name}.jsonl"
    ready = tmp_path / f"{name}.ready"
    with FrameFeeder(ME, frames=FRAMES, neighbour_link=radio, neighbour_id=NEIGHBOUR, neighbour_states=genuine_state,
                     signing_key_file=key) as fw:
        argv = [sys.executable, "-m", "runtime.cli", "--robot-id", str(ME), "--model", str(model),
                "--port-base", str(fw.port_base), "--neighbour-link", radio, "--log", str(log), "--guard", "off", "-q"]
        argv += ["--signing-key", str(key)] if key is not None else ["--insecure"]
        runtime = processes.start(argv, name)
        attacker = None
        attack_from = None
        end = time.monotonic() + FRAMES * 0.2 + 40.0
        while fw.frames_sent < FRAMES and time.monotonic() < end:
            assert runtime.poll() is None, processes.output(name)
            if rogue is not None and attacker is None:
                attacker = processes.start([sys.executable, "-c", ROGUE, rogue, radio, str(NEIGHBOUR),
                                            str(SPOOF_OFFSET[0] - GENUINE_OFFSET[0]),
                                            str(SPOOF_OFFSET[1] - GENUINE_OFFSET[1]), str(ready)], f"{name}-rogue")
            if (attacker is not None and attack_from is None and fw.frames_sent >= ATTACK_FROM_FRAME
                    and ready.exists()):
                ready.with_suffix(".go").write_text("attack")
                attack_from = fw.frames_sent + 1  # the first frame the rogue can have raced
            time.sleep(0.02)
        assert fw.wait_done(5.0), "the firmware did not get to send every frame"
        time.sleep(0.3)  # the last tick
        assert processes.stop(runtime, signal.SIGTERM) == 0, processes.output(name)
        if attacker is not None:
            processes.stop(attacker, signal.SIGKILL)
    lines = read_jsonl(log)
    ticks = [e for e in lines if e.get("event") == "tick"]
    neighbour = {t["frame_seq"]: next((n for n in t["neighbours"] if n["id"] == NEIGHBOUR), None) for t in ticks}
    return RunResult(
        actions={t["frame_seq"]: t["action"] for t in ticks},
        neighbour=neighbour,
        used={t["frame_seq"]: NEIGHBOUR in t["neighbours_used"] for t in ticks},
        stats=lines[-1]["stats"], links=lines[-1]["links"], attack_from=attack_from,
    )


def figures(control: RunResult, attacked: RunResult) -> dict[str, int]:
    """Over the frames from the attack on: ticks robot 5 was absent, ticks the spoofed pose was used, actions changed.

    The robot stands still and so does robot 5, so an action depends only on the policy's
    window: the last ``HISTORY`` steps.  A frame's actions are compared when both runs acted
    on it and on the frames before it that fill its window (a frame one run skipped makes
    that window differ for reasons of its own).
    """
    assert attacked.attack_from is not None, "the rogue never got ready"
    frames = sorted(s for s in attacked.actions if s >= attacked.attack_from)
    spoof_distance = math.hypot(*SPOOF_OFFSET)
    comparable = [s for s in frames if all(k in control.actions and k in attacked.actions
                                           for k in range(s - HISTORY, s + 1))]
    return {
        "attack_ticks": len(frames),
        "neighbour_absent": sum(not attacked.used[s] for s in frames),
        "spoof_used": sum(attacked.used[s] and abs(attacked.neighbour[s]["distance_m"] - spoof_distance) < 0.01
                          for s in frames),
        "actions_changed": sum(attacked.actions[s] != control.actions[s] for s in comparable),
        "compared": len(comparable),
    }


@pytest.fixture(scope="module")
def swarm_key(tmp_path_factory) -> Path:
    return write_key_file(tmp_path_factory.mktemp("key") / "swarm.key")


def test_a_far_future_neighbour_state_no_longer_hides_the_neighbour(varied_model, processes, tmp_path, capsys):
    control = run_runtime(processes, tmp_path, "control", varied_model)
    assert sum(control.used.values()) >= len(control.used) - 1, "robot 5 must be in use without the rogue"
    attacked = run_runtime(processes, tmp_path, "future", varied_model, rogue="future")
    f = figures(control, attacked)
    with capsys.disabled():
        print(f"\nfar-future NeighbourState (t = {FAR_FUTURE_S:.0f} s), unsigned radio: {f}; "
              f"refused as future: {attacked.stats['neighbour_states_future']}")
    assert f["attack_ticks"] >= 15 and f["compared"] >= 15
    assert f["neighbour_absent"] == 0 and f["actions_changed"] == 0
    assert attacked.stats["neighbour_states_future"] >= 10


def test_a_slightly_newer_spoof_wins_unsigned_and_is_refused_signed(varied_model, processes, tmp_path, swarm_key,
                                                                    capsys):
    control = run_runtime(processes, tmp_path, "control", varied_model)
    unsigned = figures(control, run_runtime(processes, tmp_path, "newer", varied_model, rogue="newer"))
    signed_run = run_runtime(processes, tmp_path, "newer-signed", varied_model, rogue="newer", key=swarm_key)
    signed = figures(control, signed_run)
    with capsys.disabled():
        print(f"\nspoofed NeighbourState 0.1 s newer than robot 5's, unsigned radio: {unsigned}")
        print(f"the same, signed radio (the rogue has no key): {signed}; "
              f"rejected on the neighbour link: {signed_run.links['neighbour']['rejected']}")
    # the limit of an unsigned link: nothing tells the spoof from jitter, so it is used, and it steers the robot
    assert unsigned["spoof_used"] >= unsigned["attack_ticks"] - 2 and unsigned["actions_changed"] >= 1
    # signed: the rogue's frames are refused and nothing the robot does changes
    assert signed["attack_ticks"] >= 15 and signed["compared"] >= 15
    assert signed["spoof_used"] == 0 and signed["neighbour_absent"] == 0 and signed["actions_changed"] == 0
    assert signed_run.links["neighbour"]["rejected"] >= 10


def test_an_edited_model_is_refused_by_the_runtime_process(varied_model, processes, tmp_path):
    proto = onnx.load(str(varied_model))
    for entry in proto.metadata_props:
        if entry.key == "swarm.task":
            entry.value = "chain"
    edited = tmp_path / "relabelled.onnx"
    onnx.save_model(proto, str(edited))
    proc = processes.start([sys.executable, "-m", "runtime.cli", "--robot-id", "3", "--model", str(edited)], "edited")
    assert proc.wait(60) == 2
    out = processes.output("edited").strip().splitlines()
    assert out[-1].startswith("swarm-runtime: error: ") and "was changed after export" in out[-1]


def test_a_full_log_disk_the_runtime_process_stops_the_robot_and_exits_0_with_one_warning(varied_model, processes):
    with FrameFeeder(ME, frames=15) as fw:
        proc = processes.start([sys.executable, "-m", "runtime.cli", "--robot-id", str(ME), "--model", str(varied_model),
                                "--port-base", str(fw.port_base), "--log", "/dev/full", "--max-ticks", "5",
                                "--guard", "off", "-q"], "full-disk")
        code = proc.wait(60)
    out = processes.output("full-disk")
    assert code == 0, out
    assert "Traceback" not in out and out.count("WARNING") == 1 and "No space left on device" in out
    commands = fw.commands()
    assert sum(c.action >= 0 for c in commands) == 5 and commands[-1].action == -1

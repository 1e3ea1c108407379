"""The C firmware's MAVLink side against the Python reference, byte for byte and verdict for verdict.

* what it sends: SensorFrames and Heartbeats are the bytes ``MavlinkCodec("firmware")`` packs
  (the distances on the contract's grid, poses float32, the heartbeat a rover vehicle's); signed,
  the Python runtime verifies them;
* what it hears: every datagram of a corpus (genuine traffic, the limits' edge cases, forged,
  replayed, unsigned and mutated frames) is counted as the Python codec counts it -- malformed,
  rejected, echo, sequence gaps, oversize, over budget -- and the commands it acts on are
  exactly those the Python firmware codec delivers.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from runtime.links.mavlink_codec import MavlinkCodec
from runtime.links.mavlink_signing import ReplayGuard, SigningConfig
from runtime.messages import Heartbeat, RobotStatus, Role, SensorFrame, WheelCommand
from tests.support.firmware import config_text, datagram, probe, replay
from tests.support.firmware_corpus import CORPUS_UNIX_S, mavlink_corpus, python_outcomes

ROBOT = 3
INF = float("inf")


def _sense(distances, pose, time_ms, valid=True) -> str:
    return "sense " + " ".join(str(d) for d in distances) + f" {pose[0]} {pose[1]} {pose[2]} {time_ms} {int(valid)}"


def _f32(values) -> tuple[float, ...]:
    return tuple(float(np.float32(v)) for v in values)


@pytest.mark.parametrize("case", ["typical", "edges", "no pose"])
def test_a_sensor_frame_is_the_bytes_the_python_codec_packs(probe_program, case):
    distances, pose, valid = {
        "typical": ([0.1234, INF, 0.5, 0.31, 0.02, 0.015, 0.3, 0.49], (1.25, -0.5, 2.0), True),
        "edges": ([0.0, 0.505, 0.5049, 0.5051, 0.0051, 0.0049, 100.0, -0.01], (-9999.0, 3.5, -12.5), True),
        "no pose": ([0.2] * 8, (0.0, 0.0, 0.0), False),
    }[case]
    out = probe(probe_program, config_text(ROBOT), [_sense(distances, pose, 12000, valid), "sample"])
    (sent,) = out.sent
    readings = tuple(max(0.0, d) for d in _f32(distances))  # the C side reads a negative distance as touching
    frame = SensorFrame(ROBOT, 0, 12.0 if valid else 1.0, readings, _f32(pose) if valid else (0.0, 0.0, 0.0),
                        valid, RobotStatus.OK)
    assert sent == MavlinkCodec("firmware", ROBOT).encode(frame)


def test_heartbeats_are_a_rover_vehicles_and_say_when_the_watchdog_holds_the_wheels(probe_program):
    runtime = MavlinkCodec("runtime", ROBOT)
    command = runtime.encode(WheelCommand(ROBOT, 0, 0.04, 0.0, 1)).hex()
    out = probe(probe_program, config_text(ROBOT), ["poll", f"rx {command}", "clock 1000", "poll"])
    python = MavlinkCodec("firmware", ROBOT)
    heartbeats = [d for d in out.sent if d[7] == 0]  # message id 0
    expected = [python.encode(Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.OK)),
                python.encode(Heartbeat(ROBOT, 1, Role.FIRMWARE, RobotStatus.STOPPED_BY_TIMEOUT))]
    assert [h[10:-2] for h in heartbeats] == [e[10:-2] for e in expected]  # payloads (header seqs differ)
    decoded = [runtime.decode(h) for h in heartbeats]
    assert [(h.role, h.status, h.seq) for h in decoded] == [
        (Role.FIRMWARE, RobotStatus.OK, 0), (Role.FIRMWARE, RobotStatus.STOPPED_BY_TIMEOUT, 1)]


def test_signed_frames_verify_at_the_python_runtime_and_its_signed_commands_are_obeyed(probe_program):
    key = os.urandom(32)
    runtime = MavlinkCodec("runtime", ROBOT, signing=SigningConfig(key), clock=lambda: CORPUS_UNIX_S,
                           replay_guard=ReplayGuard())
    command = runtime.encode(WheelCommand(ROBOT, 41, 0.04, -1.0, 3)).hex()
    out = probe(probe_program, config_text(ROBOT, key=key),
                [_sense([0.2] * 8, (0.5, 0.5, 0.1), 400), "poll", f"rx {command}", f"rx {command}", "counters"])
    records = [runtime.decode(d) for d in out.sent]
    assert isinstance(records[0], Heartbeat) and isinstance(records[1], SensorFrame)
    counters = out.counters[-1]
    assert counters["commands"] == 1 and counters["rejected"] == 1, "the replayed command is refused"
    assert out.wheels[-1] == pytest.approx((0.04 + 0.053 / 2, 0.04 - 0.053 / 2))
    wrong = MavlinkCodec("runtime", ROBOT, signing=SigningConfig(bytes(32)), replay_guard=ReplayGuard())
    with pytest.raises(Exception):
        wrong.decode(out.sent[1])


def test_a_world_frame_command_is_projected_on_the_heading_of_the_frame_it_answers(probe_program):
    yaw = 0.7
    runtime = MavlinkCodec("runtime", ROBOT, velocity_frame="local_ned")
    runtime.decode(MavlinkCodec("firmware", ROBOT).encode(SensorFrame(ROBOT, 0, 0.2, (0.2,) * 8, (0.0, 0.0, yaw))))
    command = runtime.encode(WheelCommand(ROBOT, 0, 0.04, 0.0, 1)).hex()
    before = MavlinkCodec("runtime", ROBOT + 0, velocity_frame="local_ned")
    before.decode(MavlinkCodec("firmware", ROBOT).encode(SensorFrame(ROBOT, 0, 0.2, (0.2,) * 8, (0.0, 0.0, yaw))))
    out = probe(probe_program, config_text(ROBOT), [f"rx {command}", "counters",
                                                   _sense([0.2] * 8, (0.0, 0.0, yaw), 200), "sample", f"rx {command}",
                                                   "counters"])
    assert out.counters[0]["rejected"] == 1 and out.counters[0]["commands"] == 0, "no heading yet: refused"
    assert out.counters[1]["commands"] == 1
    left, right = out.wheels[-1]
    assert (left + right) / 2 == pytest.approx(0.04, abs=1e-6)


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_every_datagram_is_counted_and_acted_on_as_the_python_reference_does(probe_program, tmp_path, signed):
    key = bytes(range(32)) if signed else None
    corpus = mavlink_corpus(ROBOT, key, mutations=1500)
    expected = python_outcomes(corpus, ROBOT, key)
    inputs = [datagram(b"")] + [datagram(d) for d in corpus]  # the first poll: the firmware's own stream is known
    got = replay(probe_program, config_text(ROBOT, key=key), inputs, tmp_path)[1:]
    mismatches = []
    for k, (c, p) in enumerate(zip(got, expected)):
        c_view = (c.malformed, c.rejected, c.commands, c.heartbeats, c.echoes, c.dropped, c.oversize, c.over_budget)
        p_view = (p.malformed, p.rejected, len(p.commands), p.heartbeats, p.echoes, p.dropped, p.oversize,
                  p.over_budget)
        if c_view != p_view:
            mismatches.append((k, corpus[k].hex()[:120], c_view, p_view))
        elif p.commands:
            v, w, action, seq = p.commands[-1]
            assert c.command == pytest.approx((v, w, action, seq), rel=1e-6, abs=1e-6), k
    assert not mismatches, f"{len(mismatches)} of {len(corpus)} datagrams differ, e.g. {mismatches[:3]}"
    totals = {name: sum(getattr(c, name) for c in got) for name in ("malformed", "rejected", "commands", "oversize",
                                                                       "over_budget")}
    assert totals["malformed"] > 100 and totals["oversize"] >= 1 and totals["over_budget"] >= 2
    assert totals["commands"] >= 20 and (totals["rejected"] > 20 if signed else totals["rejected"] >= 3)

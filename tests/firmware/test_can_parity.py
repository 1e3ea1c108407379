"""The C firmware's CAN side against the Python reference (runtime/links/can_codec.py, can_reassembly.py, can_auth.py).

* what it sends: SensorFrames and firmware Heartbeats are the frames ``can_codec.encode`` makes,
  classic and FD, plain and authenticated (the same freshness gives the same MAC);
* what it hears: every frame of a corpus (its runtime's commands and heartbeats, other robots',
  repeats, unauthenticated and forged records, mutations) is accepted, refused and counted as a
  python-can firmware endpoint with the reference's filters, reassembler and sequence tracker does;
* a python-can runtime endpoint on a CAN FD bus and the C firmware understand each other.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from runtime.links import can_codec
from runtime.links.base import MalformedFrame, RejectedFrame
from runtime.links.can_auth import CanAuthConfig, CanSigner, CanVerifier
from runtime.links.can_reassembly import Reassembler, SequenceTracker
from runtime.messages import Heartbeat, RobotStatus, Role, SensorFrame, WheelCommand
from tests.support.firmware import advance, can_frame, config_text, probe, replay
from tests.support.firmware_corpus import CORPUS_UNIX_S, can_corpus

ROBOT = 5


def _python_frames(record, key: bytes | None, fd: bool, link_seq: int = 0):
    if key is None:
        frames = can_codec.encode(record, link_seq, fd=fd)
    else:
        frames = CanSigner(CanAuthConfig(key), clock=lambda: CORPUS_UNIX_S).encode(record, link_seq, fd=fd)
    return [(f.can_id, f.data, f.is_fd) for f in frames]


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("authenticated", [False, True], ids=["plain", "authenticated"])
def test_sensor_frames_and_heartbeats_are_the_frames_can_codec_makes(probe_program, fd, authenticated):
    key = os.urandom(32) if authenticated else None
    distances = [0.1234, float("inf"), 0.5, 0.7, 0.0, 0.015, 0.3, 655.36]
    pose = (1.25, -0.5, 2.0)
    script = ["sense " + " ".join(str(d) for d in distances) + f" {pose[0]} {pose[1]} {pose[2]} 12000 1",
              "sample", "poll"]
    out = probe(probe_program, config_text(ROBOT, "canfd" if fd else "can", key, frames_on_demand=True), script)
    readings = tuple(float(np.float32(d)) for d in distances)
    frame = SensorFrame(ROBOT, 0, 12.0, readings, tuple(float(np.float32(p)) for p in pose), True, RobotStatus.OK)
    heartbeat = Heartbeat(ROBOT, 0, Role.FIRMWARE, RobotStatus.OK)
    expected = _python_frames(frame, key, fd) + _python_frames(heartbeat, key, fd)
    assert out.can_sent == expected


#: every this many frames the firmware's monotonic clock moves on past the reassembly timeout, so
#: unfinished transfers expire (within the C firmware's pool; the reference holds up to 1024)
EXPIRE_EVERY = 10
EXPIRE_MS = 300


def _python_outcomes(frames, key: bytes | None):
    """A python-can firmware endpoint of robot ROBOT: its filters, then CanLink's reception, frame by frame."""
    filters = can_codec.acceptance_filters("firmware", ROBOT, authenticated=key is not None)
    verifier = CanVerifier(CanAuthConfig(key), clock=lambda: CORPUS_UNIX_S) if key is not None else None
    reassembler = Reassembler(verifier=verifier)
    tracker = SequenceTracker(refuse_repeats=key is None)
    out = []
    now_s = 0.0
    for k, (can_id, data, fd) in enumerate(frames):
        if k and k % EXPIRE_EVERY == 0:
            now_s += EXPIRE_MS / 1000.0
        reassembler.expire(now_s)  # CanLink expires transfers at every receive, before the frame
        malformed, rejected, dropped, heartbeats = reassembler.take_incomplete(), 0, 0, 0
        command = None
        if len(data) > 64 or (not fd and len(data) > 8):
            out.append((malformed + 1, 0, None, 0, 0))  # no CAN frame is that long: python-can makes no message of it
            continue
        if not any((can_id & f["can_mask"]) == (f["can_id"] & f["can_mask"]) for f in filters):
            out.append((malformed, 0, None, 0, 0))
            continue
        try:
            header = can_codec.CanHeader.from_id(can_id)
            verdict = can_codec.screen("firmware", ROBOT, header)
            done = None
            if verdict is can_codec.Verdict.REJECT:
                if header.index == 0:
                    raise RejectedFrame("from another runtime")
            elif verdict is can_codec.Verdict.ACCEPT:
                done = reassembler.push(can_id, data, now_s)
            if done is not None:
                record, link_seq, h = done
                dropped = tracker.observe(h.msg_type, h.source, link_seq, record)
                if isinstance(record, WheelCommand):
                    command = (record.linear_mps, record.angular_radps, record.action, record.seq)
                else:
                    heartbeats = 1
        except MalformedFrame:
            malformed += 1
        except RejectedFrame:
            rejected += 1
        malformed += reassembler.take_incomplete()
        rejected += reassembler.take_refused()
        out.append((malformed, rejected, command, heartbeats, dropped))
    return out


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("authenticated", [False, True], ids=["plain", "authenticated"])
def test_every_can_frame_is_taken_refused_and_counted_as_the_python_reference_does(probe_program, tmp_path, fd,
                                                                                  authenticated):
    key = bytes(range(32)) if authenticated else None
    frames = can_corpus(ROBOT, key, fd=fd, mutations=800)
    expected = _python_outcomes(frames, key)
    inputs = []
    for k, (can_id, data, is_fd) in enumerate(frames):
        if k and k % EXPIRE_EVERY == 0:
            inputs.append(advance(EXPIRE_MS, wall_clock=False))
        inputs.append(can_frame(can_id, data, is_fd))
    got = [o for o, i in zip(replay(probe_program, config_text(ROBOT, "canfd" if fd else "can", key), inputs,
                                    tmp_path), inputs) if i.kind == 2]
    differ = []
    for k, (c, p) in enumerate(zip(got, expected)):
        c_view = (c.malformed, c.rejected, c.commands, c.heartbeats, c.dropped)
        p_view = (p[0], p[1], int(p[2] is not None), p[3], p[4])
        if c_view != p_view:
            differ.append((k, hex(frames[k][0]), frames[k][1].hex(), c_view, p_view))
        elif p[2] is not None:
            assert c.command == pytest.approx(p[2], abs=1e-6), k
    assert not differ, f"{len(differ)} of {len(frames)} frames differ, e.g. {differ[:3]}"
    assert sum(c.commands for c in got) >= 20 and sum(c.rejected for c in got) >= 5
    assert sum(c.malformed for c in got) >= 20

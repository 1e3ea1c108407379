"""Inputs for the C firmware's parsers: genuine traffic from the Python reference, and bad input made from it.

:func:`mavlink_corpus` builds what a firmware may hear on its MAVLink link -- its runtime's
WheelCommands and Heartbeats (signed when a key is given), other robots' traffic, ground
stations, MAVLink 1, commands for other robots or components, commands whose fields no
WheelCommand can hold, forged and replayed frames, datagrams over the size limit or the
frame and false-start budgets -- and mutations of all of it (bit flips, cuts, splices, junk).
:func:`python_outcomes` runs the same datagrams through the Python firmware-side codec, so a
test can require the C parser to count and act exactly as the reference does.
:func:`can_corpus` does the same for a firmware's CAN bus.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

from runtime.links import can_codec
from runtime.links.base import MalformedFrame, RejectedFrame
from runtime.links.can_auth import CanAuthConfig, CanSigner
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_codec import MavlinkCodec, SequenceGap
from runtime.links.mavlink_signing import ReplayGuard, SigningConfig
from runtime.messages import Heartbeat, NeighbourState, RobotStatus, Role, SensorFrame, WheelCommand

__all__ = ["CORPUS_UNIX_S", "PyOutcome", "mavlink_corpus", "python_outcomes", "mutate", "can_corpus", "FuzzClass",
           "fuzz_classes", "FuzzResult", "run_fuzz_class"]

#: the wall clock of the corpus and of every firmware that judges it (the C probe's fake HAL starts here)
CORPUS_UNIX_S = 1_800_000_000.0


@dataclass(frozen=True)
class PyOutcome:
    """What the Python reference did with one datagram (the fields the C replay reports too)."""

    malformed: int
    rejected: int
    commands: tuple[tuple[float, float, int, int], ...]
    heartbeats: int
    echoes: int
    dropped: int
    oversize: int
    over_budget: int


def _runtime_codec(robot_id: int, key: bytes | None, *, clock_s: float = CORPUS_UNIX_S - 1.0) -> MavlinkCodec:
    signing = SigningConfig(key) if key is not None else None
    return MavlinkCodec("runtime", robot_id, signing=signing, clock=lambda: clock_s, replay_guard=ReplayGuard())


def _command_message(**fields) -> object:
    base = dict(time_boot_ms=0, target_system=1, target_component=1, coordinate_frame=8, type_mask=0x5C7,
                x=2.0, y=0.0, z=7.0, vx=0.04, vy=0.0, vz=0.0, afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=0.0)
    base.update(fields)
    return dialect.MAVLink_set_position_target_local_ned_message(**base)


def _genuine(robot_id: int, key: bytes | None, rng: random.Random) -> list[bytes]:
    """Well-formed traffic a firmware may hear, each record one datagram."""
    runtime = _runtime_codec(robot_id, key)
    other = _runtime_codec(robot_id + 1, key)
    tester = MavlinkCodec("bridge", None, signing=SigningConfig(key) if key else None,
                          clock=lambda: CORPUS_UNIX_S - 2.0, replay_guard=ReplayGuard())
    out: list[bytes] = []
    for k in range(40):
        v = rng.choice([0.0, 0.04, -0.04, rng.uniform(-1.0, 1.0)])
        w = rng.choice([0.0, 1.0, -1.0, rng.uniform(-20.0, 20.0)])
        out.append(runtime.encode(WheelCommand(robot_id, rng.randrange(1 << 32), v, w, rng.randrange(-1, 5))))
    for k in range(10):
        out.append(runtime.encode(Heartbeat(robot_id, k, Role.RUNTIME, RobotStatus.OK, rng.randrange(1, 1 << 32))))
        out.append(runtime.encode(NeighbourState(robot_id, k, k * 0.2, (0.5, -0.25, 1.0), (0.1,) * 8)))
        out.append(other.encode(NeighbourState(robot_id + 1, k, k * 0.2, (1.5, 0.25, -1.0), (float("inf"),) * 8)))
        out.append(tester.encode(SensorFrame(robot_id + 2, k, k * 0.2, (0.2,) * 8, (0.0, 0.0, 0.0))))
        out.append(tester.encode(Heartbeat(robot_id, k, Role.BRIDGE, RobotStatus.OK)))
    # commands for another robot, another component, to every robot; fields no command can hold
    out.append(runtime.encode_message(_command_message(target_system=robot_id + 1)))
    out.append(runtime.encode_message(_command_message(target_system=robot_id, target_component=5)))
    out.append(runtime.encode_message(_command_message(target_system=0)))
    for bad in (dict(coordinate_frame=3), dict(type_mask=0x5C7 | 0x8), dict(x=200.0), dict(x=1.5),
                dict(y=70000.0), dict(z=0.5), dict(vx=1.5), dict(vx=float("nan")), dict(yaw_rate=25.0)):
        out.append(runtime.encode_message(_command_message(target_system=robot_id, **bad)))
    # heartbeats of other vehicles, or with no MAV_STATE
    out.append(runtime.encode_message(dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)))
    out.append(runtime.encode_message(dialect.MAVLink_heartbeat_message(18, 8, 1, 0, 77, 3)))
    # a neighbour state whose robot id is not its sender's
    out.append(runtime.encode_message(dialect.MAVLink_swarm_neighbour_state_message(0, 1, 0.0, 0.0, 0.0, [1] * 8, 99)))
    # MAVLink 1
    v1 = dialect.MAVLink(None, srcSystem=robot_id, srcComponent=191)
    out.append(dialect.MAVLink_heartbeat_message(18, 8, 1, 0, 4, 3).pack(v1, force_mavlink1=True))
    # a ground station (system 255)
    gcs = dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    out.append(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs))
    if key is not None:
        forged = _runtime_codec(robot_id, bytes(32))
        unsigned = _runtime_codec(robot_id, None)
        future = _runtime_codec(robot_id, key, clock_s=CORPUS_UNIX_S + 120.0)
        stale = _runtime_codec(robot_id, key, clock_s=CORPUS_UNIX_S - 600.0)
        for codec in (forged, unsigned, future, stale):
            out.append(codec.encode(WheelCommand(robot_id, 5, 0.04, 0.0, 1)))
        out += out[:10]  # replays of accepted frames
    return out


def mutate(data: bytes, rng: random.Random, pool: list[bytes]) -> bytes:
    """One to four random edits of ``data`` (bit flips, bytes, inserted magic bytes, cuts, splices, junk)."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(8)
        at = rng.randrange(len(b) + 1)
        if op == 0 and b:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op == 2:
            b.insert(at, 0xFD if rng.random() < 0.5 else rng.randrange(256))
        elif op == 3 and b:
            del b[rng.randrange(len(b))]
        elif op == 4:
            del b[rng.randrange(len(b) + 1):]
        elif op == 5:
            b += rng.choice(pool)
        elif op == 6:
            b += bytes(rng.randrange(256) for _ in range(rng.randrange(40)))
        elif op == 7 and len(b) > 2:
            b[rng.choice((1, 2))] = rng.randrange(256)
    return bytes(b)


def mavlink_corpus(robot_id: int, key: bytes | None, *, mutations: int = 600, seed: int = 1) -> list[bytes]:
    """Genuine datagrams, the limits' edge cases, and ``mutations`` mutated ones (see the module docstring)."""
    rng = random.Random(seed)
    genuine = _genuine(robot_id, key, rng)
    out = list(genuine)
    frames = [g for g in genuine if g[0] == 0xFD]
    out.append(b"".join(frames[:17]))           # 17 frames: over the frame budget
    out.append(b"\xfd" * 40 + frames[0])        # 40 false starts before a frame: over the false-start budget
    out.append(b"\xfd" * 1473)                  # one byte over the datagram limit
    out.append(frames[0] + b"\x00" * (1472 - len(frames[0])))  # exactly at the limit: parsed
    out.append(b"")
    out.append(bytes(range(256)))
    for _ in range(mutations):
        out.append(mutate(rng.choice(genuine), rng, genuine))
    return out


def python_outcomes(datagrams: list[bytes], robot_id: int, key: bytes | None,
                    prepare: Callable[[MavlinkCodec], None] | None = None) -> list[PyOutcome]:
    """What the Python firmware-side codec does with each datagram, in order (one codec, one replay guard).

    The codec first signs one frame of its own (a firmware sends before it hears, and its own
    stream is then known), as the C firmware does at its first poll.
    """
    signing = SigningConfig(key) if key is not None else None
    codec = MavlinkCodec("firmware", robot_id, signing=signing, clock=lambda: CORPUS_UNIX_S, replay_guard=ReplayGuard())
    codec.encode(Heartbeat(robot_id, 0, Role.FIRMWARE))
    if prepare is not None:
        prepare(codec)
    out = []
    for data in datagrams:
        echoes, oversize, over_budget = codec.counters.echoes, codec.counters.oversize, codec.counters.over_budget
        items = codec.feed(data)
        commands = tuple((float(r.linear_mps), float(r.angular_radps), r.action, r.seq)
                         for r in items if isinstance(r, WheelCommand))
        out.append(PyOutcome(
            malformed=sum(isinstance(i, MalformedFrame) for i in items),
            rejected=sum(isinstance(i, RejectedFrame) for i in items),
            commands=commands,
            heartbeats=sum(isinstance(i, Heartbeat) for i in items),
            echoes=codec.counters.echoes - echoes,
            dropped=sum(i.frames for i in items if isinstance(i, SequenceGap)),
            oversize=codec.counters.oversize - oversize,
            over_budget=codec.counters.over_budget - over_budget,
        ))
    return out


def can_corpus(robot_id: int, key: bytes | None, *, fd: bool, mutations: int = 400,
               seed: int = 1) -> list[tuple[int, bytes, bool]]:
    """CAN frames a firmware may see on its bus: its runtime's commands and heartbeats, others', bad ones, mutations."""
    rng = random.Random(seed)
    signer = CanSigner(CanAuthConfig(key), clock=lambda: CORPUS_UNIX_S - 0.5) if key is not None else None
    frames: list[tuple[int, bytes, bool]] = []

    def emit(record, source=None, link_seq=None, sign=True):
        seq = rng.randrange(256) if link_seq is None else link_seq
        if signer is not None and sign:
            parts = signer.encode(record, seq, fd=fd, source=source)
        else:
            parts = can_codec.encode(record, seq, fd=fd, source=source)
        frames.extend((f.can_id, f.data, f.is_fd) for f in parts)

    for k in range(30):
        emit(WheelCommand(robot_id, k, rng.choice([0.0, 0.04, -0.04]), rng.choice([0.0, 1.0, -1.0]),
                          rng.randrange(-1, 5)), source=robot_id, link_seq=k)
    for k in range(5):
        emit(Heartbeat(robot_id, k, Role.RUNTIME, RobotStatus.OK, 1234 + k), link_seq=k)
        emit(WheelCommand(robot_id, k, 0.04, 0.0, 1), source=robot_id + 1)        # from another runtime: refused
        emit(WheelCommand(robot_id + 1, k, 0.04, 0.0, 1), source=robot_id + 1)    # for another robot: not ours
        emit(SensorFrame(robot_id, k, k * 0.2, (0.1,) * 8, (0.0, 0.0, 0.0)))        # our own frame heard back
    emit(WheelCommand(robot_id, 99, 0.04, 0.0, 1), source=robot_id, link_seq=29)  # a repeat number, other content
    frames += frames[:4]                                                            # exact repeats
    if key is not None:
        for _ in range(3):
            emit(WheelCommand(robot_id, 7, 0.04, 0.0, 1), source=robot_id, sign=False)  # unauthenticated
        forger = CanSigner(CanAuthConfig(bytes(32)), clock=lambda: CORPUS_UNIX_S)
        for part in forger.encode(WheelCommand(robot_id, 8, 0.04, 0.0, 1), 3, fd=fd, source=robot_id):
            frames.append((part.can_id, part.data, part.is_fd))
    genuine = list(frames)
    for _ in range(mutations):
        can_id, data, is_fd = rng.choice(genuine)
        if rng.random() < 0.3:
            can_id ^= 1 << rng.randrange(29)
        else:
            data = mutate(data, rng, [d for _, d, _ in genuine])[:64]
        frames.append((can_id, data, is_fd))
    return frames


# ---- fuzz classes: what the C parsers are fuzzed with (tests/firmware/test_fuzz.py, benchmarks/bench_firmware.py) ----
@dataclass(frozen=True)
class FuzzClass:
    """Inputs of one kind for ``swarm-fw-fuzz fuzz``: its firmware config, its corpus, its share of the run.

    ``nothing_acted_on``: the corpus holds no input the firmware may act on (unsigned or forged
    input to a firmware with the key): the driver fails if any moves the wheels.
    """

    name: str
    config: str
    corpus: tuple
    share: float
    nothing_acted_on: bool = False


def fuzz_classes(robot_id: int = 3, key: bytes = bytes(range(32))) -> list[FuzzClass]:
    """The six classes of the firmware's fuzz run (their shares add up to 1)."""
    from tests.support.firmware import can_frame, config_text, datagram, stream_bytes

    wrong = bytes(32)
    unkeyed = mavlink_corpus(robot_id, None, mutations=400)
    return [
        FuzzClass("mavlink signed, unsigned+forged only", config_text(robot_id, key=key),
                  tuple(datagram(d) for d in unkeyed + mavlink_corpus(robot_id, wrong, seed=2)), 0.25, True),
        FuzzClass("mavlink signed, genuine+mutations", config_text(robot_id, key=key),
                  tuple(datagram(d) for d in mavlink_corpus(robot_id, key, mutations=400)), 0.25),
        FuzzClass("mavlink unsigned, datagrams and stream", config_text(robot_id),
                  tuple(f(d) for d in unkeyed for f in (datagram, stream_bytes)), 0.2),
        FuzzClass("can authenticated, unauthenticated+forged only", config_text(robot_id, "can", key),
                  tuple(can_frame(*f) for f in can_corpus(robot_id, None, fd=False)
                        + can_corpus(robot_id, wrong, fd=False, seed=2)), 0.1, True),
        FuzzClass("can classic plain", config_text(robot_id, "can"),
                  tuple(can_frame(*f) for f in can_corpus(robot_id, None, fd=False)), 0.1),
        FuzzClass("can fd plain", config_text(robot_id, "canfd"),
                  tuple(can_frame(*f) for f in can_corpus(robot_id, None, fd=True)), 0.1),
    ]


@dataclass(frozen=True)
class FuzzResult:
    """One class's run: the driver's summary, its exit code, whether a sanitizer fired, how long it took."""

    name: str
    inputs: int
    summary: dict
    returncode: int
    crashed: bool
    stderr: str
    seconds: float


def run_fuzz_class(program, cls: FuzzClass, inputs: int, seed: int, folder) -> FuzzResult:
    """``swarm-fw-fuzz fuzz`` on one class (any sanitizer finding aborts the driver: a crash)."""
    import json
    import subprocess
    import time
    from pathlib import Path

    from tests.support.firmware import write_inputs

    path = write_inputs(Path(folder) / f"corpus-{seed}.bin", cls.corpus)
    argv = [str(program), "fuzz", cls.config, str(path), str(inputs), str(seed)]
    argv += ["no-commands"] if cls.nothing_acted_on else []
    started = time.monotonic()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    lines = done.stdout.strip().splitlines()
    summary = json.loads(lines[-1]) if lines else {}
    crashed = done.returncode not in (0, 1) or "AddressSanitizer" in done.stderr or "runtime error:" in done.stderr
    return FuzzResult(cls.name, inputs, summary, done.returncode, crashed, done.stderr[-2000:],
                      time.monotonic() - started)

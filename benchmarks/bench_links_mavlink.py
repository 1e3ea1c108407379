"""MAVLink 2 link codec: encode/decode time per record type (signed and unsigned), and a decoder fuzz run.

The MAVLink section of ``benchmarks/bench_links.py`` (``--only mavlink``) runs this; it
also runs on its own.

Encode is ``MavlinkCodec.encode(record)`` (one datagram: every frame of the record,
signed when a key is set); decode is ``MavlinkCodec.decode(datagram)`` on a receiver of
the matching role (framing, CRC, signature and replay checks, pymavlink field decoding,
record mapping).  Each datagram is decoded once, as on the wire (a signed receiver
refuses repeats).  The fuzz run feeds random bytes, bit-flipped and truncated valid
datagrams, and well-framed frames with random payloads into datagram and stream
receivers, signed and unsigned, and counts what comes out; a crash is any exception
escaping ``feed`` or any decoder error caught by its safety net.

    python benchmarks/bench_links_mavlink.py
    python benchmarks/bench_links_mavlink.py --repeats 5000 --fuzz 200000
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import math
import platform
import random
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.links.base import MalformedFrame, RejectedFrame  # noqa: E402
from runtime.links.dialect import swarm as dialect  # noqa: E402
from runtime.links.mavlink_codec import MavlinkCodec, SequenceGap  # noqa: E402
from runtime.links.mavlink_signing import SigningConfig  # noqa: E402
from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand  # noqa: E402
from tests.support.wire import build_mavlink_frame, split_mavlink_frames  # noqa: E402

ROBOT = 3
KEY = hashlib.sha256(b"swarm-deploy benchmark key").digest()


def _records(seq: int) -> dict[str, tuple[str, str, Any]]:
    """record name -> (sender role, receiver role, record)."""
    return {
        "SensorFrame": (
            "firmware",
            "runtime",
            SensorFrame(ROBOT, seq, seq * 0.2, (0.1, math.inf, 0.0, 0.5, 0.2, 0.3, 0.04, 0.45), (1.0, -2.0, 0.5)),
        ),
        "WheelCommand": ("runtime", "firmware", WheelCommand(ROBOT, seq, 0.04, -1.0, action=4)),
        "NeighbourState": (
            "neighbour", "neighbour", NeighbourState(ROBOT, seq, seq * 0.2, (0.1, 0.2, 0.3), (0.2,) * 8)
        ),
        "Heartbeat": ("firmware", "runtime", Heartbeat(ROBOT, seq, Role.FIRMWARE, RobotStatus.OK)),
    }


def bench_mavlink_codec(repeats: int) -> list[dict[str, Any]]:
    """Encode and decode time (us per record) and datagram size, per record type, unsigned and signed."""
    rows = []
    for signed in (False, True):
        signing = SigningConfig(KEY) if signed else None
        for name in _records(0):
            sender_role, receiver_role, _ = _records(0)[name]
            sender = MavlinkCodec(sender_role, ROBOT, signing=signing)
            receiver = MavlinkCodec(receiver_role, ROBOT if receiver_role != "neighbour" else 4, signing=signing)
            records = [_records(k)[name][2] for k in range(repeats)]
            t0 = time.perf_counter()
            datagrams = [sender.encode(r) for r in records]
            encode_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            decoded = [receiver.decode(d) for d in datagrams]
            decode_s = time.perf_counter() - t0
            assert decoded == [sender.quantise(r) for r in records], f"{name} did not round-trip"
            rows.append(
                {
                    "record": name,
                    "signed": signed,
                    "frames": len(split_mavlink_frames(datagrams[0])),
                    "bytes": len(datagrams[0]),
                    "encode_us": encode_s / repeats * 1e6,
                    "decode_us": decode_s / repeats * 1e6,
                }
            )
    return rows


def _well_framed(rng: random.Random, key: bytes | None) -> bytes:
    msgid = rng.choice((0, 30, 32, 84, 132, 44100, 44101, rng.choice(_MSG_IDS)))
    payload = rng.randbytes(rng.randint(1, 255))
    seq = rng.randrange(256)
    return build_mavlink_frame(msgid, payload, rng.choice((ROBOT, 4, 255)), rng.choice((1, 191, 192, 240)), key, seq)


_MSG_IDS = sorted(dialect.mavlink_map)


def fuzz_mavlink_decoder(inputs: int, seed: int) -> dict[str, Any]:
    """Feed ``inputs`` hostile inputs to four receivers; count outcomes and crashes."""
    rng = random.Random(seed)
    receivers = [
        MavlinkCodec("runtime", ROBOT),
        MavlinkCodec("runtime", ROBOT, signing=SigningConfig(KEY)),
        MavlinkCodec("bridge", framing="stream"),
        MavlinkCodec("bridge", signing=SigningConfig(KEY), framing="stream"),
    ]
    senders = [MavlinkCodec("bridge"), MavlinkCodec("bridge", signing=SigningConfig(KEY))]
    counts: collections.Counter[str] = collections.Counter()
    t0 = time.perf_counter()
    for k in range(inputs):
        kind = k % 3
        if kind == 0:
            data = rng.randbytes(rng.randint(0, 600))
            counts["input: random bytes"] += 1
        elif kind == 1:
            name = rng.choice(("SensorFrame", "WheelCommand", "NeighbourState", "Heartbeat"))
            buf = bytearray(rng.choice(senders).encode(_records(k)[name][2]))
            for _ in range(rng.randint(1, 3)):
                bit = rng.randrange(len(buf) * 8)
                buf[bit // 8] ^= 1 << (bit % 8)
            if rng.random() < 0.3:
                buf = buf[: rng.randint(1, len(buf))]
            data = bytes(buf)
            counts["input: bit-flipped/truncated datagram"] += 1
        else:
            key = rng.choice((None, KEY))
            data = b"".join(_well_framed(rng, key) for _ in range(rng.randint(1, 4)))
            counts["input: well-framed random payload"] += 1
        started = time.perf_counter()
        for receiver in receivers:
            try:
                items = receiver.feed(data)
            except Exception as exc:  # a crash: must never happen
                counts[f"crash: {type(exc).__name__}"] += 1
                continue
            for item in items:
                if isinstance(item, MalformedFrame):
                    counts["out: MalformedFrame"] += 1
                elif isinstance(item, RejectedFrame):
                    counts["out: RejectedFrame"] += 1
                elif isinstance(item, SequenceGap):
                    counts["out: sequence gap"] += 1
                else:
                    counts[f"out: {type(item).__name__}"] += 1
        if time.perf_counter() - started > 1.0:
            counts["hang: input taking over 1 s"] += 1
    elapsed = time.perf_counter() - t0
    internal = sum(r.counters.internal_errors for r in receivers)
    counts["crash: decoder errors caught by the safety net"] += internal
    return {
        "inputs": inputs,
        "receivers": len(receivers),
        "seconds": elapsed,
        "crashes": sum(v for k, v in counts.items() if k.startswith("crash")),
        "hangs": counts["hang: input taking over 1 s"],
        "counts": dict(sorted(counts.items())),
    }


def run_mavlink_benchmarks(repeats: int = 2000, fuzz_inputs: int = 100_000, seed: int = 1) -> bool:
    """The MAVLink section: prints the codec table and the fuzz counts; False if the fuzz found a crash or hang."""
    print(f"MAVLink 2 codec ({platform.python_implementation()} {platform.python_version()}, {repeats} records each)")
    print(f"{'record':<16}{'signed':<8}{'frames':>7}{'bytes':>7}{'encode us':>11}{'decode us':>11}")
    for row in bench_mavlink_codec(repeats):
        print(
            f"{row['record']:<16}{'yes' if row['signed'] else 'no':<8}{row['frames']:>7}{row['bytes']:>7}"
            f"{row['encode_us']:>11.1f}{row['decode_us']:>11.1f}"
        )
    result = fuzz_mavlink_decoder(fuzz_inputs, seed)
    print(
        f"\nMAVLink decoder fuzz: {result['inputs']} inputs x {result['receivers']} receivers "
        f"in {result['seconds']:.1f} s, crashes: {result['crashes']}, hangs: {result['hangs']}"
    )
    for name, value in result["counts"].items():
        print(f"  {name:<50}{value:>10}")
    return result["crashes"] == 0 and result["hangs"] == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="records per type for the codec timing")
    parser.add_argument("--fuzz", type=int, default=100_000, help="fuzz inputs (>= 100000 for the report)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    return 0 if run_mavlink_benchmarks(args.repeats, args.fuzz, args.seed) else 1


if __name__ == "__main__":
    raise SystemExit(main())

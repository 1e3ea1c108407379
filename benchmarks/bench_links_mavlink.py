"""MAVLink 2 link codec: encode/decode time per record type, the worst parse cost per datagram, a decoder fuzz run.

The MAVLink section of ``benchmarks/bench_links.py`` (``--only mavlink``) runs this; it
also runs on its own.

Encode is ``MavlinkCodec.encode(record)`` (one datagram: every frame of the record,
signed when a key is set); decode is ``MavlinkCodec.decode(datagram)`` on a receiver of
the matching role (framing, CRC, signature and replay checks, pymavlink field decoding,
record mapping).  Each datagram is decoded once, as on the wire (a signed receiver
refuses repeats).

The parse-cost table times hostile datagrams against a valid SensorFrame on the same
receivers: a 65 KB datagram of 0xFD bytes (every byte a false frame start), the same at
the datagram size limit, false starts with plausible headers and bad CRCs, more frames than
a datagram may hold, random bytes (``runtime.protocol``'s parse limits bound them all).

The fuzz run feeds random bytes, bit-flipped and truncated valid datagrams, well-framed
frames with random payloads and parse-cost floods (magic-byte runs, false starts, too many
frames, up to twice the size limit) into datagram and stream receivers, signed and
unsigned, and counts what comes out; a crash is any exception escaping ``feed`` or any
decoder error caught by its safety net, a hang an input taking over a second.  It also
reports the most CPU time one receiver spent on one input.  Parse costs are thread CPU
time with the garbage collector paused while timing (it runs between inputs: a collection
costs ~10 ms whatever the input, and a wall clock would time the scheduler on a shared
machine); the load average before and after is printed with them.

    python benchmarks/bench_links_mavlink.py
    python benchmarks/bench_links_mavlink.py --repeats 5000 --fuzz 1000000
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import gc
import hashlib
import heapq
import math
import os
import platform
import random
import statistics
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
from runtime.protocol import MAVLINK_MAX_DATAGRAM_BYTES  # noqa: E402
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


def _false_starts(rng: random.Random, size: int) -> bytes:
    """``size`` bytes of frame starts with plausible headers (known message id) and wrong CRCs."""
    out = bytearray()
    while len(out) < size:
        frame = bytearray(_well_framed(rng, None))
        frame[-1] ^= 0xFF  # the CRC's high byte: every start is checked and refused
        out += frame[: rng.randint(10, len(frame))] if rng.random() < 0.3 else frame
    return bytes(out[:size])


def _flood(rng: random.Random, k: int) -> bytes:
    """A parse-cost attack, up to twice the datagram size limit."""
    size = rng.randint(1, 2 * MAVLINK_MAX_DATAGRAM_BYTES)
    kind = rng.randrange(4)
    if kind == 0:
        return bytes((rng.choice((0xFD, 0xFE)),)) * size
    if kind == 1:
        return _false_starts(rng, size)
    sender = MavlinkCodec("firmware", ROBOT, signing=rng.choice((None, SigningConfig(KEY))))
    frames = b"".join(sender.encode(Heartbeat(ROBOT, k + j, Role.FIRMWARE)) for j in range(rng.randint(1, 60)))
    if kind == 2:
        return frames[:size]
    return frames[: size // 2] + b"\xfd" * (size - size // 2)


@contextlib.contextmanager
def _collector_paused():
    """The garbage collector off (collect with :func:`gc.collect` between timings), restored after."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


#: the fuzz run's receivers: datagram and stream framing, unsigned and signed
_FUZZ_RECEIVERS = (
    lambda: MavlinkCodec("runtime", ROBOT),
    lambda: MavlinkCodec("runtime", ROBOT, signing=SigningConfig(KEY)),
    lambda: MavlinkCodec("bridge", framing="stream"),
    lambda: MavlinkCodec("bridge", signing=SigningConfig(KEY), framing="stream"),
)
#: the slowest inputs of each kind kept to be timed again
_SLOWEST_KEPT = 5
_RETIMES = 5


def fuzz_mavlink_decoder(inputs: int, seed: int) -> dict[str, Any]:
    """Feed ``inputs`` hostile inputs to four receivers; count outcomes, crashes and the worst parse time.

    The worst parse time is taken twice: the most CPU time one receiver spent on one input
    as it happened (``worst_seen_us``; on a shared virtual machine a single sample can hold
    time the hypervisor gave to others), and the cost of the slowest inputs of each kind
    timed again, best of a few runs each on fresh receivers (``worst_us``: what the input
    itself costs).
    """
    rng = random.Random(seed)
    receivers = [make() for make in _FUZZ_RECEIVERS]
    senders = [MavlinkCodec("bridge"), MavlinkCodec("bridge", signing=SigningConfig(KEY))]
    counts: collections.Counter[str] = collections.Counter()
    # (input kind, framing) -> the slowest (CPU s, k, receiver index, input) seen, at most _SLOWEST_KEPT
    slowest: dict[tuple[str, str], list[tuple[float, int, int, bytes]]] = collections.defaultdict(list)
    t0 = time.perf_counter()
    with _collector_paused():
        for k in range(inputs):
            if k % 1000 == 0:
                gc.collect()
            _fuzz_one(k, rng, receivers, senders, counts, slowest)
        worst_us = {where: max(_retime(index, data) for _, _, index, data in kept) * 1e6
                    for where, kept in sorted(slowest.items())}
    elapsed = time.perf_counter() - t0
    internal = sum(r.counters.internal_errors for r in receivers)
    counts["crash: decoder errors caught by the safety net"] += internal
    totals: collections.Counter[str] = collections.Counter()
    for receiver in receivers:
        totals.update(receiver.counters.as_dict())
    return {
        "inputs": inputs,
        "receivers": len(receivers),
        "seconds": elapsed,
        "crashes": sum(v for k, v in counts.items() if k.startswith("crash")),
        "hangs": counts["hang: input taking over 1 s"],
        "counts": dict(sorted(counts.items())),
        "codec_counters": dict(sorted(totals.items())),
        "worst_seen_us": {where: max(kept)[0] * 1e6 for where, kept in sorted(slowest.items())},
        "worst_us": worst_us,
    }


def _retime(receiver_index: int, data: bytes) -> float:
    """CPU seconds ``data`` costs a fresh receiver of the fuzz run's kind ``receiver_index`` (best of a few)."""
    best = math.inf
    for _ in range(_RETIMES):
        receiver = _FUZZ_RECEIVERS[receiver_index]()
        gc.collect()
        t0 = time.thread_time()
        receiver.feed(data)
        best = min(best, time.thread_time() - t0)
    return best


def _fuzz_one(k: int, rng: random.Random, receivers: list[MavlinkCodec], senders: list[MavlinkCodec],
              counts: collections.Counter[str], slowest: dict[tuple[str, str], list[tuple[float, int, int, bytes]]]
              ) -> None:
    """Input ``k`` of the fuzz run, fed to every receiver; outcomes counted into ``counts``."""
    kind = k % 4
    if kind == 0:
        data = rng.randbytes(rng.randint(0, 600))
        name = "random bytes"
    elif kind == 1:
        record = rng.choice(("SensorFrame", "WheelCommand", "NeighbourState", "Heartbeat"))
        buf = bytearray(rng.choice(senders).encode(_records(k)[record][2]))
        for _ in range(rng.randint(1, 3)):
            bit = rng.randrange(len(buf) * 8)
            buf[bit // 8] ^= 1 << (bit % 8)
        if rng.random() < 0.3:
            buf = buf[: rng.randint(1, len(buf))]
        data = bytes(buf)
        name = "bit-flipped/truncated datagram"
    elif kind == 2:
        key = rng.choice((None, KEY))
        data = b"".join(_well_framed(rng, key) for _ in range(rng.randint(1, 4)))
        name = "well-framed random payload"
    else:
        data = _flood(rng, k)
        name = "parse-cost flood"
    counts[f"input: {name}"] += 1
    started = time.perf_counter()
    for index, receiver in enumerate(receivers):
        one = time.thread_time()
        try:
            items = receiver.feed(data)
        except Exception as exc:  # a crash: must never happen
            counts[f"crash: {type(exc).__name__}"] += 1
            continue
        spent = time.thread_time() - one
        kept = slowest[(name, "stream" if receiver.framer.stream else "datagram")]
        if len(kept) < _SLOWEST_KEPT:
            heapq.heappush(kept, (spent, k, index, data))
        elif spent > kept[0][0]:
            heapq.heapreplace(kept, (spent, k, index, data))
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


def _hostile_datagrams() -> dict[str, bytes]:
    rng = random.Random(5)
    firmware = MavlinkCodec("firmware", ROBOT)
    many = b"".join(firmware.encode(Heartbeat(ROBOT, k, Role.FIRMWARE)) for k in range(80))
    return {
        "65507 B of 0xFD": b"\xfd" * 65507,
        f"{MAVLINK_MAX_DATAGRAM_BYTES} B of 0xFD": b"\xfd" * MAVLINK_MAX_DATAGRAM_BYTES,
        f"{MAVLINK_MAX_DATAGRAM_BYTES} B of bad-CRC starts": _false_starts(rng, MAVLINK_MAX_DATAGRAM_BYTES),
        f"{MAVLINK_MAX_DATAGRAM_BYTES} B of heartbeats": many[:MAVLINK_MAX_DATAGRAM_BYTES],
        f"{MAVLINK_MAX_DATAGRAM_BYTES} B random": rng.randbytes(MAVLINK_MAX_DATAGRAM_BYTES),
    }


def parse_cost(repeats: int) -> list[dict[str, Any]]:
    """CPU time per datagram (us: best, median, worst of ``repeats``) of each hostile datagram and of a valid SensorFrame."""
    rows = []
    for signed in (False, True):
        signing = SigningConfig(KEY) if signed else None
        receiver = MavlinkCodec("runtime", ROBOT, signing=signing)
        sender = MavlinkCodec("firmware", ROBOT, signing=signing)
        valid = [sender.encode(_records(k)["SensorFrame"][2]) for k in range(repeats)]
        cases = {"valid SensorFrame (reference)": valid, **{n: [d] * repeats for n, d in _hostile_datagrams().items()}}
        reference = None
        for name, datagrams in cases.items():
            times = []
            with _collector_paused():
                for n, data in enumerate(datagrams):
                    if n % 100 == 0:
                        gc.collect()
                    t0 = time.thread_time()
                    receiver.feed(data)
                    times.append(time.thread_time() - t0)
            median = statistics.median(times)
            reference = reference or median
            rows.append({"input": name, "signed": signed, "bytes": len(datagrams[0]), "best_us": min(times) * 1e6,
                         "median_us": median * 1e6, "worst_us": max(times) * 1e6, "x_valid": median / reference})
    return rows


def _load() -> str:
    if not hasattr(os, "getloadavg"):
        return "unknown"
    return f"{os.getloadavg()[0]:.2f} (1-minute load average, {os.cpu_count()} CPUs)"


def run_mavlink_benchmarks(repeats: int = 2000, fuzz_inputs: int = 100_000, seed: int = 1) -> bool:
    """The MAVLink section: prints the codec table, parse costs and the fuzz counts; False on a crash or hang."""
    print(f"MAVLink 2 codec ({platform.python_implementation()} {platform.python_version()}, {repeats} records each)")
    print(f"machine load at the start: {_load()}")
    print(f"{'record':<16}{'signed':<8}{'frames':>7}{'bytes':>7}{'encode us':>11}{'decode us':>11}")
    for row in bench_mavlink_codec(repeats):
        print(
            f"{row['record']:<16}{'yes' if row['signed'] else 'no':<8}{row['frames']:>7}{row['bytes']:>7}"
            f"{row['encode_us']:>11.1f}{row['decode_us']:>11.1f}"
        )
    print(f"\nParse cost per datagram (CPU time of a runtime receiver; {min(repeats, 500)} datagrams each)")
    print(f"{'input':<34}{'signed':<8}{'bytes':>7}{'best us':>10}{'median us':>11}{'worst us':>10}{'x valid':>9}")
    for row in parse_cost(min(repeats, 500)):
        print(
            f"{row['input']:<34}{'yes' if row['signed'] else 'no':<8}{row['bytes']:>7}{row['best_us']:>10.1f}"
            f"{row['median_us']:>11.1f}{row['worst_us']:>10.1f}{row['x_valid']:>9.2f}"
        )
    result = fuzz_mavlink_decoder(fuzz_inputs, seed)
    print(
        f"\nMAVLink decoder fuzz: {result['inputs']} inputs x {result['receivers']} receivers "
        f"in {result['seconds']:.1f} s, crashes: {result['crashes']}, hangs: {result['hangs']}"
    )
    for name, value in result["counts"].items():
        print(f"  {name:<50}{value:>10}")
    print("  codec counters (all receivers): " + ", ".join(f"{k} {v}" for k, v in result["codec_counters"].items()))
    print("  worst parse time of one input (datagram receivers: one datagram; stream: one read), CPU us:")
    print(f"    {'input, framing':<48}{'worst':>10}{'as seen':>10}   (worst: the {_SLOWEST_KEPT} slowest inputs "
          f"timed again, best of {_RETIMES} each)")
    for where, value in result["worst_us"].items():
        print(f"    {where[0] + ', ' + where[1]:<48}{value:>10.0f}{result['worst_seen_us'][where]:>10.0f}")
    print(f"machine load at the end: {_load()}")
    return result["crashes"] == 0 and result["hangs"] == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="records per type for the codec timing")
    parser.add_argument("--fuzz", type=int, default=100_000, help="fuzz inputs (1000000 for the report)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    return 0 if run_mavlink_benchmarks(args.repeats, args.fuzz, args.seed) else 1


if __name__ == "__main__":
    raise SystemExit(main())

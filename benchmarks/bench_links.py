"""Link benchmarks, one section per transport (``SECTIONS``); CAN is the section here.

CAN prints:

* encode and decode time per record type, classic CAN and CAN FD (encode =
  ``can_codec.encode``; decode = every frame through a ``Reassembler``, CRC and
  record construction included), and one virtual-bus round trip through ``CanLink``;
* the bus load of n robots at 5 Hz on ONE shared bus (frames/s and % of a 500 kbit/s
  and a 1 Mbit/s bus) for one tick's traffic per robot: SensorFrame firmware->runtime,
  WheelCommand runtime->firmware, NeighbourState broadcast, plus a firmware and a
  runtime Heartbeat at 1 Hz.  Bits per frame are counted exactly for the frames the
  codec really sends (identifier, control, data, CRC-15 computed, dynamic stuff bits
  counted, then CRC delimiter, ACK, EOF and 3 bits of intermission), beside the
  worst-case bound ``67 + 8n + floor((54 + 8n - 1) / 4)`` for an extended classic frame
  with n data bytes.  CAN FD frames are counted the same way (dynamic stuffing over
  SOF..data, 17/21-bit CRC with its fixed stuff bits), without bit-rate switch and with
  the data phase at 4x the nominal rate;
* a fuzz run of random and mutated frames through each decoder (classic reassembler,
  FD reassembler, body decoder): inputs, records, MalformedFrame refusals, crashes (any
  other exception; must be 0), hangs (an input taking over 1 s) and undetected
  corruptions (a mutated transfer that decoded into a record different from the original).

Usage::

    python benchmarks/bench_links.py                     # every section
    python benchmarks/bench_links.py --only can --fuzz 200000

To add a transport, write ``bench_<name>(args)`` and register it in ``SECTIONS``.
"""

from __future__ import annotations

import argparse
import faulthandler
import math
import platform
import random
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.links import MalformedFrame, open_link  # noqa: E402
from runtime.links import can_codec as codec  # noqa: E402
from runtime.links.can_reassembly import Reassembler  # noqa: E402
from runtime.messages import HEARTBEAT_ROLES, Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand  # noqa: E402

TICK_HZ = 5.0
HEARTBEAT_HZ = 1.0
BITRATES = (500_000, 1_000_000)
FD_DATA_FACTOR = 4


def sample_records() -> dict[str, object]:
    return {
        "SensorFrame": SensorFrame(3, 1234, 56.789, (0.12, math.inf, 0.05, 0.31, math.inf, 0.2, 0.07, 0.44),
                                   (0.734, -1.221, 2.031), True, RobotStatus.OK),
        "WheelCommand": WheelCommand(3, 1234, 0.04, 0.0, 1),
        "NeighbourState": NeighbourState(3, 1234, 56.789, (0.734, -1.221, 2.031),
                                         (0.12, math.inf, 0.05, 0.31, math.inf, 0.2, 0.07, 0.44)),
        "Heartbeat(firmware)": Heartbeat(3, 57, Role.FIRMWARE),
        "Heartbeat(runtime)": Heartbeat(3, 57, Role.RUNTIME),
    }


def per_call_us(fn: Callable[[], object], seconds: float) -> float:
    fn()
    calls, start = 0, time.perf_counter()
    while True:
        for _ in range(100):
            fn()
        calls += 100
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return elapsed / calls * 1e6


# ---- bit-exact frame lengths ------------------------------------------------------------------
def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - k)) & 1 for k in range(width)]


def _crc_bits(bits: list[int], poly: int, width: int) -> list[int]:
    crc, top = 0, 1 << (width - 1)
    for bit in bits:
        feedback = bit ^ (1 if crc & top else 0)
        crc = (crc << 1) & ((1 << width) - 1)
        if feedback:
            crc ^= poly
    return _bits(crc, width)


def _stuff_count(bits: list[int]) -> int:
    """Dynamic stuff bits: one after every run of 5 equal bits (the stuff bit starts a new run)."""
    stuffed, run, last = 0, 0, None
    for bit in bits:
        if bit == last:
            run += 1
        else:
            run, last = 1, bit
        if run == 5:
            stuffed += 1
            run, last = 1, 1 - bit
    return stuffed


def classic_frame_bits(can_id: int, data: bytes) -> int:
    """Exact bits of an extended classic data frame on the wire, intermission included."""
    head = [0] + _bits(can_id >> 18, 11) + [1, 1] + _bits(can_id & 0x3FFFF, 18) + [0, 0, 0] + _bits(len(data), 4)
    body = head + [b for byte in data for b in _bits(byte, 8)]
    stuffed_region = body + _crc_bits(body, 0x4599, 15)
    return len(stuffed_region) + _stuff_count(stuffed_region) + 1 + 2 + 7 + 3


def classic_worst_bits(n_bytes: int) -> int:
    return 67 + 8 * n_bytes + (54 + 8 * n_bytes - 1) // 4


def fd_frame_bits(can_id: int, data: bytes) -> tuple[int, int]:
    """(nominal-rate bits, data-phase bits) of an extended CAN FD frame.

    Nominal phase: SOF, identifier, SRR, IDE, RRS, FDF, res, BRS and their stuff bits,
    then CRC delimiter, ACK, EOF, intermission.  Data phase: ESI, DLC, data and their
    stuff bits, the stuff count (4 bits), the CRC (17 bits up to 16 data bytes, else 21)
    and its fixed stuff bits (one before the stuff count and one every 4 bits).
    """
    dlc = codec.FD_LENGTHS.index(len(data))
    arbitration = [0] + _bits(can_id >> 18, 11) + [1, 1] + _bits(can_id & 0x3FFFF, 18) + [0, 1, 0, 1]
    data_bits = [0] + _bits(dlc, 4) + [b for byte in data for b in _bits(byte, 8)]
    stuffed = _stuff_count(arbitration + data_bits)
    crc_len = 17 if len(data) <= 16 else 21
    fixed = 1 + (4 + crc_len) // 4
    nominal = len(arbitration) + 1 + 2 + 7 + 3
    # stuff bits are split between the phases in proportion to their bits (close enough)
    share = len(arbitration) / (len(arbitration) + len(data_bits))
    nominal += round(stuffed * share)
    phase = len(data_bits) + (stuffed - round(stuffed * share)) + 4 + crc_len + fixed
    return nominal, phase


# ---- CAN sections -----------------------------------------------------------------------------
def can_codec_times(seconds: float) -> None:
    print("\nCAN codec: time per record (microseconds)")
    print(f"  {'record':22s} {'mode':8s} {'frames':>6s} {'bytes':>6s} {'encode':>8s} {'decode':>8s}")
    for name, record in sample_records().items():
        for fd in (False, True):
            frames = codec.encode(record, 7, fd=fd)
            reassembler = Reassembler()

            def decode() -> None:
                for f in frames:
                    done = reassembler.push(f.can_id, f.data, 0.0)
                assert done is not None

            enc = per_call_us(lambda: codec.encode(record, 7, fd=fd), seconds)
            dec = per_call_us(decode, seconds)
            size = sum(len(f.data) for f in frames)
            print(f"  {name:22s} {'FD' if fd else 'classic':8s} {len(frames):6d} {size:6d} {enc:8.1f} {dec:8.1f}")


def can_link_round_trip(seconds: float) -> None:
    print("\nCanLink on a python-can virtual bus: send + recv of one SensorFrame (microseconds)")
    record = sample_records()["SensorFrame"]
    for fd in (False, True):
        address = f"can:virtual:bench-{uuid.uuid4().hex}"
        with open_link(address, robot_id=3, role="firmware", fd=fd) as fw, open_link(
            address, robot_id=3, role="runtime", fd=fd
        ) as rt:

            def trip() -> None:
                fw.send(record)
                assert rt.recv(1.0) is not None

            print(f"  {'FD' if fd else 'classic':8s} {per_call_us(trip, seconds):8.1f}")


def can_bus_load(robot_counts: tuple[int, ...]) -> None:
    records = sample_records()
    per_tick = ["SensorFrame", "WheelCommand", "NeighbourState"]
    per_second = {name: TICK_HZ for name in per_tick}
    per_second["Heartbeat(firmware)"] = HEARTBEAT_HZ
    per_second["Heartbeat(runtime)"] = HEARTBEAT_HZ
    print(f"\nCAN bus load: n robots on one shared bus, {TICK_HZ:g} Hz ticks, heartbeats {HEARTBEAT_HZ:g} Hz")
    print("  per record: frames, exact bits (classic), worst-case bits (classic), FD frame bits nominal+data")
    frames_per_robot = {"classic": 0.0, "fd": 0.0}
    bits_per_robot = {"classic": 0.0, "classic-worst": 0.0}
    fd_bits = {"nominal": 0.0, "data": 0.0}
    for name, rate in per_second.items():
        classic = codec.encode(records[name], 7, fd=False)
        fd = codec.encode(records[name], 7, fd=True)
        exact = sum(classic_frame_bits(f.can_id, f.data) for f in classic)
        worst = sum(classic_worst_bits(len(f.data)) for f in classic)
        nominal, phase = map(sum, zip(*(fd_frame_bits(f.can_id, f.data) for f in fd)))
        print(f"    {name:22s} {len(classic)} frames {exact:5d} bits (worst {worst:5d}) | FD 1 frame "
              f"{nominal}+{phase} bits")
        frames_per_robot["classic"] += rate * len(classic)
        frames_per_robot["fd"] += rate * len(fd)
        bits_per_robot["classic"] += rate * exact
        bits_per_robot["classic-worst"] += rate * worst
        fd_bits["nominal"] += rate * nominal
        fd_bits["data"] += rate * phase
    header = "  ".join(f"{b // 1000:>4d}k" for b in BITRATES)
    print(f"  {'n':>4s} {'mode':28s} {'frames/s':>9s} {'kbit/s':>8s}   load % of {header}")
    for n in robot_counts:
        rows = [
            ("classic (exact stuffing)", frames_per_robot["classic"], bits_per_robot["classic"], None),
            ("classic (worst-case stuffing)", frames_per_robot["classic"], bits_per_robot["classic-worst"], None),
            ("FD, no bit-rate switch", frames_per_robot["fd"], fd_bits["nominal"] + fd_bits["data"], None),
            (f"FD, data phase {FD_DATA_FACTOR}x nominal", frames_per_robot["fd"], None, FD_DATA_FACTOR),
        ]
        for label, frames, bits, factor in rows:
            if factor is None:
                loads = [100.0 * n * bits / rate for rate in BITRATES]
                kbit = n * bits / 1000
            else:
                # bus time: nominal bits at the bitrate, data bits at factor x the bitrate
                loads = [100.0 * n * (fd_bits["nominal"] + fd_bits["data"] / factor) / rate for rate in BITRATES]
                kbit = n * (fd_bits["nominal"] + fd_bits["data"] / factor) / 1000
            cells = "  ".join(f"{load:5.1f}" for load in loads)
            print(f"  {n:4d} {label:28s} {n * frames:9.0f} {kbit:8.1f}   {cells}" + ("  (over 100 %: bus saturated)"
                                                                                     if max(loads) > 100 else ""))


def _mutate(frames: list[tuple[int, bytes]], rng: random.Random) -> list[tuple[int, bytes]]:
    frames = list(frames)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(8)
        if not frames or op == 7:
            frames.insert(rng.randint(0, len(frames)), (rng.getrandbits(29), rng.randbytes(rng.randint(0, 64))))
            continue
        i = rng.randrange(len(frames))
        can_id, data = frames[i]
        if op == 0 and data:
            flipped = bytearray(data)
            for _ in range(rng.choice((1, 1, 2, 3, 8))):
                bit = rng.randrange(len(data) * 8)
                flipped[bit // 8] ^= 1 << (bit % 8)
            frames[i] = (can_id, bytes(flipped))
        elif op == 1:
            frames[i] = (can_id ^ (1 << rng.randrange(29)), data)
        elif op == 2:
            frames[i] = (can_id, data[: rng.randint(0, len(data))])
        elif op == 3:
            frames[i] = (can_id, data + rng.randbytes(rng.randint(1, 8)))
        elif op == 4:
            del frames[i]
        elif op == 5:
            frames.insert(i, frames[i])
        elif op == 6:
            j = rng.randrange(len(frames))
            frames[i], frames[j] = frames[j], frames[i]
    return frames


def _mutate_bytes(body: bytes, rng: random.Random) -> bytes:
    """Bit flips (1 to 8), truncation or extension of one record body."""
    op = rng.randrange(4)
    if op == 0:
        return body[: rng.randrange(len(body))]
    if op == 1:
        return body + rng.randbytes(rng.randint(1, 8))
    flipped = bytearray(body)
    for _ in range(rng.choice((1, 1, 2, 3, 8))):
        bit = rng.randrange(len(body) * 8)
        flipped[bit // 8] ^= 1 << (bit % 8)
    return bytes(flipped)


def _random_record(rng: random.Random) -> object:
    def dist() -> float:
        return math.inf if rng.random() < 0.2 else rng.uniform(0.0, 2.0)

    rid, seq = rng.randint(1, 250), rng.getrandbits(32)
    pose = (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-math.pi, math.pi))
    kind = rng.randrange(4)
    if kind == 0:
        return SensorFrame(rid, seq, rng.uniform(0, 1e5), tuple(dist() for _ in range(8)), pose,
                           rng.random() < 0.5, rng.choice(list(RobotStatus)))
    if kind == 1:
        return NeighbourState(rid, seq, rng.uniform(0, 1e5), pose, tuple(dist() for _ in range(8)))
    if kind == 2:
        return WheelCommand(rid, seq, rng.uniform(-1, 1), rng.uniform(-20, 20), rng.randint(-1, 127))
    return Heartbeat(rid, seq, rng.choice(list(HEARTBEAT_ROLES)), rng.choice(list(RobotStatus)))


def can_fuzz(inputs: int, seed: int) -> bool:
    print(f"\nCAN decoder fuzz: {inputs} inputs per decoder (seed {seed})")
    print(f"  {'decoder':14s} {'inputs':>8s} {'frames':>9s} {'records':>8s} {'refused':>8s} {'crashes':>7s} "
          f"{'hangs':>5s} {'undetected':>10s} {'seconds':>8s}")
    ok = True
    faulthandler.dump_traceback_later(600, exit=True)  # a real hang aborts with a traceback
    for decoder in ("classic", "fd", "body"):
        rng = random.Random(f"{seed}-{decoder}")
        counts = dict(frames=0, records=0, refused=0, crashes=0, hangs=0, undetected=0)
        first_crash = ""
        reassembler = Reassembler(timeout_s=0.25)
        now = 0.0
        start = time.perf_counter()
        for _ in range(inputs):
            t0 = time.perf_counter()
            if decoder == "body":
                kind = rng.choice(list(codec.MsgType))
                header = codec.CanHeader(kind, rng.randint(1, 250), rng.randint(0, 250))
                record = _random_record(rng)
                real = codec.header_for(record)
                body = codec.encode_body(record, rng.randrange(256), real)
                if rng.random() < 0.5:
                    header, body = real, _mutate_bytes(body, rng)
                else:
                    body = rng.randbytes(codec.body_length(kind) if rng.random() < 0.7 else rng.randint(0, 64))
                counts["frames"] += 1
                try:
                    out, _ = codec.decode_body(header, body)
                    counts["records"] += 1
                    if header == real and out != codec.quantise(record):
                        counts["undetected"] += 1
                except MalformedFrame:
                    counts["refused"] += 1
                except Exception as exc:  # noqa: BLE001 - counting crashes is the point
                    counts["crashes"] += 1
                    first_crash = first_crash or repr(exc)
            else:
                record = _random_record(rng)
                original = codec.quantise(record)
                frames = [(f.can_id, f.data) for f in codec.encode(record, rng.randrange(256), fd=decoder == "fd")]
                if rng.random() < 0.2:
                    frames = [(rng.getrandbits(29), rng.randbytes(rng.randint(0, 64)))
                              for _ in range(rng.randint(1, 6))]
                else:
                    frames = _mutate(frames, rng)
                for can_id, data in frames:
                    now += rng.choice((0.0, 0.001, 0.3))
                    counts["frames"] += 1
                    try:
                        done = reassembler.push(can_id, data, now)
                    except MalformedFrame:
                        counts["refused"] += 1
                        continue
                    except Exception as exc:  # noqa: BLE001
                        counts["crashes"] += 1
                        first_crash = first_crash or repr(exc)
                        continue
                    if done is not None:
                        counts["records"] += 1
                        if done[0] != original and type(done[0]) is type(original) and \
                                done[0].robot_id == original.robot_id:
                            counts["undetected"] += 1
            if time.perf_counter() - t0 > 1.0:
                counts["hangs"] += 1
        elapsed = time.perf_counter() - start
        print(f"  {decoder:14s} {inputs:8d} {counts['frames']:9d} {counts['records']:8d} {counts['refused']:8d} "
              f"{counts['crashes']:7d} {counts['hangs']:5d} {counts['undetected']:10d} {elapsed:8.1f}")
        if first_crash:
            print(f"    first crash: {first_crash}")
        ok = ok and counts["crashes"] == 0 and counts["hangs"] == 0
    faulthandler.cancel_dump_traceback_later()
    print("  (undetected: a mutated transfer that decoded into a different record of the same robot and type;"
          " expected about 1 in 65536 of the multi-bit corruptions that reach the CRC)")
    return ok


def bench_can(args: argparse.Namespace) -> bool:
    print("=== CAN (python-can; runtime/links/can_codec.py, can_link.py) ===")
    can_codec_times(args.seconds)
    can_link_round_trip(args.seconds)
    can_bus_load(tuple(args.robots))
    return can_fuzz(args.fuzz, args.seed)


#: transport name -> section; each prints its figures and returns False when a check failed
SECTIONS: dict[str, Callable[[argparse.Namespace], bool]] = {
    "can": bench_can,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=sorted(SECTIONS), action="append", help="run only these sections")
    parser.add_argument("--seconds", type=float, default=0.3, help="timing budget per figure")
    parser.add_argument("--robots", type=int, nargs="+", default=[10, 50, 100])
    parser.add_argument("--fuzz", type=int, default=100_000, help="fuzz inputs per decoder")
    parser.add_argument("--seed", type=int, default=2024)
    args = parser.parse_args(argv)
    print(f"python {platform.python_version()} on {platform.machine()}, {platform.processor() or 'cpu'}")
    ok = True
    for name in args.only or list(SECTIONS):
        ok = SECTIONS[name](args) and ok
    return 0 if ok else 1


# ---- MAVLink section (the figures are computed in benchmarks/bench_links_mavlink.py) ----------
def bench_mavlink(args: argparse.Namespace) -> bool:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_links_mavlink import run_mavlink_benchmarks

    print("\n=== MAVLink 2 (pymavlink; runtime/links/mavlink_codec.py, mavlink_link.py) ===")
    return run_mavlink_benchmarks(fuzz_inputs=args.fuzz, seed=args.seed)


SECTIONS["mavlink"] = bench_mavlink


if __name__ == "__main__":
    sys.exit(main())

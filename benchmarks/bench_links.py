"""Link benchmarks, one section per transport (``SECTIONS``); CAN is the section here.

CAN prints:

* encode and decode time per record type, classic CAN and CAN FD, plain and
  authenticated (encode = ``can_codec.encode`` / ``CanSigner.encode``; decode = every
  frame through a ``Reassembler``, CRC, freshness, MAC and record construction
  included), and one virtual-bus round trip through ``CanLink``;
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
* what authentication costs: bytes and frames per record, plain and authenticated, and
  the load of 7 and 50 robots on a 1 Mbit/s classic bus and on CAN FD at 1 Mbit/s
  arbitration with a 5 Mbit/s data phase;
* a fuzz run of random and mutated frames (forged first frames slipped into transfers
  among them) through each decoder (classic and FD reassembler, plain and authenticated,
  and the body decoder): inputs, records, refusals (MalformedFrame or RejectedFrame),
  crashes (any other exception; must be 0), hangs (an input taking over 1 s), undetected
  corruptions (a mutated transfer that decoded into a record different from the
  original), and the mean and worst time of one frame.  ``--fuzz 1000000`` is the full run.

Usage::

    python benchmarks/bench_links.py                     # every section
    python benchmarks/bench_links.py --only can --fuzz 200000

To add a transport, write ``bench_<name>(args)`` and register it in ``SECTIONS``.
"""

from __future__ import annotations

import argparse
import faulthandler
import gc
import math
import platform
import random
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.links import MalformedFrame, RejectedFrame, open_link  # noqa: E402
from runtime.links import can_codec as codec  # noqa: E402
from runtime.links.can_auth import CanAuthConfig, CanSigner, CanVerifier  # noqa: E402
from runtime.links.can_reassembly import Reassembler  # noqa: E402
from runtime.protocol import CAN_TRANSFERS_PER_STREAM  # noqa: E402
from runtime.messages import HEARTBEAT_ROLES, Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand  # noqa: E402

TICK_HZ = 5.0
HEARTBEAT_HZ = 1.0
BITRATES = (500_000, 1_000_000)
FD_DATA_FACTOR = 4
#: the security cost table: a classic bus at 1 Mbit/s; CAN FD at 1 Mbit/s arbitration, 5 Mbit/s data
COST_ROBOTS = (7, 50)
COST_CLASSIC_BITRATE = 1_000_000
COST_FD_RATES = (1_000_000, 5_000_000)
#: the key of every benchmark signer (a fixed one: the figures do not depend on it)
BENCH_KEY = bytes(range(32))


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
#: the UNIX time of every benchmark signer's clock, so the MAC bytes (and their stuff bits) repeat
BENCH_TIME_S = 1_800_000_000.0


def _sealed_frames(record: object, fd: bool) -> list[codec.CanFrame]:
    return CanSigner(CanAuthConfig(BENCH_KEY), lambda: BENCH_TIME_S).encode(record, 7, fd=fd)


def can_codec_times(seconds: float) -> None:
    print("\nCAN codec: time per record (microseconds); auth = authenticated (freshness + MAC)")
    print(f"  {'record':22s} {'mode':13s} {'frames':>6s} {'bytes':>6s} {'encode':>8s} {'decode':>8s}")
    for name, record in sample_records().items():
        for auth in (False, True):
            for fd in (False, True):
                signer = CanSigner(CanAuthConfig(BENCH_KEY))
                verifier = CanVerifier(CanAuthConfig(BENCH_KEY)) if auth else None
                frames = signer.encode(record, 7, fd=fd) if auth else codec.encode(record, 7, fd=fd)
                reassembler = Reassembler(verifier=verifier)

                def decode() -> None:
                    if verifier is not None:
                        verifier.streams.clear()  # the same record again is a replay otherwise
                    for f in frames:
                        done = reassembler.push(f.can_id, f.data, 0.0)
                    assert done is not None

                def encode() -> None:
                    if auth:
                        signer.encode(record, 7, fd=fd)
                    else:
                        codec.encode(record, 7, fd=fd)

                enc = per_call_us(encode, seconds)
                dec = per_call_us(decode, seconds)
                size = sum(len(f.data) for f in frames)
                mode = ("FD" if fd else "classic") + (" auth" if auth else "")
                print(f"  {name:22s} {mode:13s} {len(frames):6d} {size:6d} {enc:8.1f} {dec:8.1f}")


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


def _record_rates() -> dict[str, float]:
    """Records per second of one robot: three records a tick, two heartbeats a second."""
    rates = {name: TICK_HZ for name in ("SensorFrame", "WheelCommand", "NeighbourState")}
    rates["Heartbeat(firmware)"] = HEARTBEAT_HZ
    rates["Heartbeat(runtime)"] = HEARTBEAT_HZ
    return rates


def can_security_cost(robot_counts: tuple[int, ...] = COST_ROBOTS) -> None:
    records = sample_records()
    nominal_rate, data_rate = COST_FD_RATES
    print("\nCAN authentication cost: per record, plain -> authenticated (4-byte freshness + 8-byte MAC)")
    print(f"  {'record':22s} {'classic frames':>14s} {'data bytes':>11s} {'bits':>11s} | {'FD frame bytes':>14s} "
          f"{'bits nominal+data':>22s}")
    per_robot = {auth: {"classic_frames": 0.0, "classic_bits": 0.0, "fd_frames": 0.0, "fd_time_s": 0.0}
                 for auth in (False, True)}
    for name, rate in _record_rates().items():
        cells = {}
        for auth in (False, True):
            classic = _sealed_frames(records[name], False) if auth else codec.encode(records[name], 7, fd=False)
            (fd,) = _sealed_frames(records[name], True) if auth else codec.encode(records[name], 7, fd=True)
            bits = sum(classic_frame_bits(f.can_id, f.data) for f in classic)
            nominal, phase = fd_frame_bits(fd.can_id, fd.data)
            cells[auth] = (len(classic), sum(len(f.data) for f in classic), bits, len(fd.data), nominal, phase)
            totals = per_robot[auth]
            totals["classic_frames"] += rate * len(classic)
            totals["classic_bits"] += rate * bits
            totals["fd_frames"] += rate
            totals["fd_time_s"] += rate * (nominal / nominal_rate + phase / data_rate)
        (f0, b0, c0, l0, n0, p0), (f1, b1, c1, l1, n1, p1) = cells[False], cells[True]
        print(f"  {name:22s} {f0:>6d} -> {f1:<5d} {b0:>4d} -> {b1:<4d} {c0:>4d} -> {c1:<4d} | {l0:>5d} -> {l1:<6d} "
              f"{n0:>3d}+{p0:<3d} -> {n1:>3d}+{p1:<3d}")
    for auth in (False, True):
        t = per_robot[auth]
        print(f"  one robot, {'authenticated' if auth else 'plain':13s}: {t['classic_frames']:.0f} classic frames/s "
              f"({t['classic_bits'] / 1000:.1f} kbit/s), {t['fd_frames']:.0f} FD frames/s "
              f"({t['fd_time_s'] * 1e3:.2f} ms of bus time/s at {nominal_rate // 1_000_000}/{data_rate // 1_000_000} Mbit/s)")
    print(f"  load of one shared bus: classic at {COST_CLASSIC_BITRATE // 1_000_000} Mbit/s, "
          f"FD at {nominal_rate // 1_000_000} Mbit/s arbitration + {data_rate // 1_000_000} Mbit/s data")
    print(f"  {'robots':>6s} {'mode':14s} {'classic frames/s':>16s} {'classic load %':>14s} {'FD frames/s':>11s} "
          f"{'FD load %':>9s}")
    for n in robot_counts:
        for auth in (False, True):
            t = per_robot[auth]
            classic_load = 100.0 * n * t["classic_bits"] / COST_CLASSIC_BITRATE
            fd_load = 100.0 * n * t["fd_time_s"]
            print(f"  {n:6d} {'authenticated' if auth else 'plain':14s} {n * t['classic_frames']:16.0f} "
                  f"{classic_load:14.1f} {n * t['fd_frames']:11.0f} {fd_load:9.1f}")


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


#: the decoders the fuzz run feeds: name -> (multi-frame transfer form, authenticated); "body" is decode_body
FUZZ_DECODERS = {"classic": (False, False), "fd": (True, False), "classic-auth": (False, True),
                 "fd-auth": (True, True), "body": (False, False)}


class _FuzzClock:
    """The fuzz run's clock: UNIX seconds that move only when the run moves them."""

    def __init__(self) -> None:
        self.now_s = BENCH_TIME_S

    def __call__(self) -> float:
        return self.now_s


def _forge_first_frame(frames: list[tuple[int, bytes]], rng: random.Random) -> list[tuple[int, bytes]]:
    """A forged first frame (the transfer's identifier, random bytes) slipped in after a random frame."""
    if not frames:
        return frames
    can_id = frames[0][0] & ~0x7
    at = rng.randint(1, len(frames))
    return frames[:at] + [(can_id, rng.randbytes(8))] + frames[at:]


def _fuzz_body(rng: random.Random, counts: dict[str, float]) -> None:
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
    t0 = time.thread_time()
    try:
        out, _ = codec.decode_body(header, body)
        counts["records"] += 1
        if header == real and out != codec.quantise(record):
            counts["undetected"] += 1
    except MalformedFrame:
        counts["refused"] += 1
    finally:
        dt = time.thread_time() - t0
        counts["frame_s"] += dt
        counts["worst_s"] = max(counts["worst_s"], dt)


def _fuzz_transfer(rng: random.Random, counts: dict[str, float], reassembler: Reassembler, signer: CanSigner | None,
                   fd: bool, clock: _FuzzClock) -> None:
    record = _random_record(rng)
    original = codec.quantise(record)
    link_seq = rng.randrange(256)
    encoded = signer.encode(record, link_seq, fd=fd) if signer is not None else codec.encode(record, link_seq, fd=fd)
    frames = [(f.can_id, f.data) for f in encoded]
    draw = rng.random()
    if draw < 0.2:
        frames = [(rng.getrandbits(29), rng.randbytes(rng.randint(0, 64))) for _ in range(rng.randint(1, 6))]
    elif draw < 0.3:
        frames = _forge_first_frame(frames, rng)
    elif draw < 0.4:
        pass  # untouched: the genuine record must come through (interleaved with what came before)
    else:
        frames = _mutate(frames, rng)
    for can_id, data in frames:
        step = rng.choice((0.0, 0.001, 0.3))
        clock.now_s += step
        counts["frames"] += 1
        t0 = time.thread_time()
        try:
            done = reassembler.push(can_id, data, clock.now_s - BENCH_TIME_S)
        except (MalformedFrame, RejectedFrame):
            counts["refused"] += 1
            continue
        except Exception as exc:  # noqa: BLE001 - counting crashes is the point
            counts["crashes"] += 1
            counts.setdefault("first_crash", repr(exc))  # type: ignore[arg-type]
            continue
        finally:
            dt = time.thread_time() - t0
            counts["frame_s"] += dt
            counts["worst_s"] = max(counts["worst_s"], dt)
        if done is not None:
            counts["records"] += 1
            if done[0] != original and type(done[0]) is type(original) and done[0].robot_id == original.robot_id:
                counts["undetected"] += 1


def can_fuzz(inputs: int, seed: int, decoders: tuple[str, ...] = tuple(FUZZ_DECODERS)) -> bool:
    print(f"\nCAN decoder fuzz: {inputs} inputs per decoder (seed {seed}); CPU time per frame (this thread's, so "
          "waits for a core shared with other work are left out)")
    print(f"  {'decoder':13s} {'inputs':>8s} {'frames':>9s} {'records':>8s} {'refused':>8s} {'crashes':>7s} "
          f"{'hangs':>5s} {'undetected':>10s} {'mean us':>8s} {'worst us':>9s} {'seconds':>8s}")
    ok = True
    faulthandler.dump_traceback_later(3600, exit=True)  # a real hang aborts with a traceback
    for decoder in decoders:
        fd, auth = FUZZ_DECODERS[decoder]
        rng = random.Random(f"{seed}-{decoder}")
        counts: dict[str, float] = dict(frames=0, records=0, refused=0, crashes=0, hangs=0, undetected=0,
                                        frame_s=0.0, worst_s=0.0)
        clock = _FuzzClock()
        config = CanAuthConfig(BENCH_KEY)
        signer = CanSigner(config, clock) if auth else None
        reassembler = Reassembler(timeout_s=0.25, verifier=CanVerifier(config, clock) if auth else None)
        # what the earlier decoders left is no frame's cost: collect it, and keep the collector off it
        gc.collect()
        gc.freeze()
        start = time.perf_counter()
        for _ in range(inputs):
            t0 = time.perf_counter()
            if decoder == "body":
                _fuzz_body(rng, counts)
            else:
                _fuzz_transfer(rng, counts, reassembler, signer, fd, clock)
            if time.perf_counter() - t0 > 1.0:
                counts["hangs"] += 1
        elapsed = time.perf_counter() - start
        mean_us = 1e6 * counts["frame_s"] / max(1, counts["frames"])
        print(f"  {decoder:13s} {inputs:8d} {counts['frames']:9.0f} {counts['records']:8.0f} {counts['refused']:8.0f} "
              f"{counts['crashes']:7.0f} {counts['hangs']:5.0f} {counts['undetected']:10.0f} {mean_us:8.1f} "
              f"{counts['worst_s'] * 1e6:9.0f} {elapsed:8.1f}")
        if "first_crash" in counts:
            print(f"    first crash: {counts['first_crash']}")
        ok = ok and counts["crashes"] == 0 and counts["hangs"] == 0
    faulthandler.cancel_dump_traceback_later()
    print("  (undetected: a mutated transfer that decoded into a different record of the same robot and type;"
          " expected about 1 in 65536 of the multi-bit corruptions that reach the CRC, none when authenticated;"
          " worst: the slowest single frame, a garbage collection of the run's own objects included)")
    return ok


def _median_us(fn: Callable[[], object], repeats: int = 201) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2] * 1e6


def can_worst_frames() -> None:
    """The frames that cost the most by construction, timed alone (median of 201 runs, so no pause counts)."""
    print("\nCAN decoder, the costliest frames by construction (median microseconds of one frame)")
    record = sample_records()["SensorFrame"]
    for auth in (False, True):
        config = CanAuthConfig(BENCH_KEY)
        frames = _sealed_frames(record, False) if auth else codec.encode(record, 7, fd=False)
        forged = [codec.CanFrame(frames[0].can_id, bytes([k]) * 8) for k in range(CAN_TRANSFERS_PER_STREAM - 1)]
        last = frames[-1]
        state: dict[str, Reassembler] = {}

        def prepare_full_stream() -> None:
            # the stream holds its limit of transfers, every one waiting for the last frame
            verifier = CanVerifier(config) if auth else None
            r = Reassembler(verifier=verifier)
            for f in forged + frames[:1]:
                r.push(f.can_id, f.data, 0.0)
            for f in frames[1:-1]:
                r.push(f.can_id, f.data, 0.0)
            state["r"] = r

        def complete_all() -> None:
            assert state["r"].push(last.can_id, last.data, 0.0) is not None

        times = []
        for _ in range(201):
            prepare_full_stream()
            t0 = time.perf_counter()
            complete_all()
            times.append(time.perf_counter() - t0)
        print(f"  last frame completing {CAN_TRANSFERS_PER_STREAM} transfers of one stream at once "
              f"({'authenticated' if auth else 'plain'}): {sorted(times)[100] * 1e6:.1f}")

    def expire_everything() -> float:
        r = Reassembler(max_partials=1024)
        for source in range(1, 251):
            for kind in (codec.MsgType.SENSOR_FRAME, codec.MsgType.NEIGHBOUR_STATE, codec.MsgType.WHEEL_COMMAND,
                         codec.MsgType.HEARTBEAT_RUNTIME):
                dest = 0 if kind in (codec.MsgType.NEIGHBOUR_STATE, codec.MsgType.HEARTBEAT_RUNTIME) else source
                header = codec.CanHeader(kind, source, dest)
                r.push(header.to_id(0), bytes(8), 0.0)
        probe = codec.encode(sample_records()["Heartbeat(runtime)"], 1, fd=True)[0]
        t0 = time.perf_counter()
        r.push(probe.can_id, probe.data, 10.0)  # every held transfer has expired
        return time.perf_counter() - t0

    times = sorted(expire_everything() for _ in range(21))
    print(f"  a frame after which all 1024 held transfers expire: {times[10] * 1e6:.0f}")
    single = codec.encode(record, 7, fd=True)[0]
    r = Reassembler()
    print(f"  one FD SensorFrame, for scale: {_median_us(lambda: r.push(single.can_id, single.data, 0.0)):.1f}")


def bench_can(args: argparse.Namespace) -> bool:
    print("=== CAN (python-can; runtime/links/can_codec.py, can_link.py) ===")
    can_codec_times(args.seconds)
    can_link_round_trip(args.seconds)
    can_bus_load(tuple(args.robots))
    can_security_cost()
    can_worst_frames()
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
    parser.add_argument("--fuzz", type=int, default=100_000, help="fuzz inputs per decoder (the full run: 1000000)")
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

"""CAN codec: round trips, quantisation, CRC, reassembly, loss detection, role screening, fuzzing."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.contract import CONTRACT_V1, readings_from_distances
from runtime.links import MalformedFrame, RejectedFrame
from runtime.links import can_codec as codec
from runtime.links.can_codec import CanFrame, CanHeader, MsgType, Verdict
from runtime.links.can_reassembly import Reassembler, SequenceTracker
from runtime.messages import (
    HEARTBEAT_ROLES,
    MAX_YAW_RAD,
    Heartbeat,
    NeighbourState,
    Role,
    RobotStatus,
    SensorFrame,
    WheelCommand,
)

INF = math.inf


def records() -> list:
    return [
        SensorFrame(3, 7, 12.345, (0.1234, INF, 0.0, 0.5, 0.015, 1e6, 0.02, 0.3), (1.23456789, -2.5, 3.0), True,
                    RobotStatus.FAULT),
        SensorFrame(250, 4294967295, -1.0, (0.0,) * 8, (-1e4, 1e4, -MAX_YAW_RAD), False, RobotStatus.BOOTING),
        NeighbourState(4, 0, 3.2, (-0.25, 0.70710678, -3.1), (INF, 0.08, 0.0123, 0.49, INF, 0.11, 0.33, 0.05)),
        WheelCommand(3, 1, 0.04, 0.0, 1),
        WheelCommand(1, 2**31, -1.0, 20.0, -1),
        WheelCommand(9, 5, 0.012345, -0.45678, 127),
        Heartbeat(3, 11, Role.FIRMWARE, RobotStatus.STOPPED_BY_TIMEOUT),
        Heartbeat(3, 12, Role.RUNTIME),
        Heartbeat(200, 13, Role.BRIDGE, RobotStatus.OK),
    ]


def push_all(reassembler: Reassembler, frames: list[CanFrame], now_s: float = 0.0):
    results = [reassembler.push(f.can_id, f.data, now_s) for f in frames]
    done = [r for r in results if r is not None]
    assert len(done) <= 1
    return done[0] if done else None


# ---- round trips ------------------------------------------------------------------------------
@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("record", records(), ids=lambda r: type(r).__name__)
def test_every_record_round_trips_to_its_quantised_self(record, fd) -> None:
    frames = codec.encode(record, 77, fd=fd)
    assert all(0 <= f.can_id < 1 << 29 for f in frames)
    record_out, link_seq, header = push_all(Reassembler(), frames)
    assert record_out == codec.quantise(record)
    assert link_seq == 77
    assert header.msg_type is codec.header_for(record).msg_type


@pytest.mark.parametrize("record", records(), ids=lambda r: type(r).__name__)
def test_frame_shapes_classic_and_fd(record) -> None:
    length = codec.body_length(codec.header_for(record).msg_type)
    classic = codec.encode(record, 0, fd=False)
    assert len(classic) == math.ceil(length / 8)
    assert [len(f.data) for f in classic] == [8] * (len(classic) - 1) + [length - 8 * (len(classic) - 1)]
    assert [f.can_id & 0x7 for f in classic] == list(range(len(classic)))
    assert not any(f.is_fd for f in classic)
    (fd,) = codec.encode(record, 0, fd=True)
    assert fd.is_fd and len(fd.data) in codec.FD_LENGTHS and len(fd.data) >= length


def test_receivers_take_classic_and_fd_frames_alike() -> None:
    record = records()[2]
    reassembler = Reassembler()
    first = push_all(reassembler, codec.encode(record, 1, fd=True))
    second = push_all(reassembler, codec.encode(record, 2, fd=False))
    assert first[0] == second[0] == codec.quantise(record)


def test_message_types_order_priority_wheel_commands_first() -> None:
    ids = {type(r).__name__: codec.encode(r, 0)[0].can_id for r in records()[2:]}
    assert ids["WheelCommand"] < ids["NeighbourState"] < ids["Heartbeat"]


# ---- quantisation -----------------------------------------------------------------------------
def test_quantisation_is_documented_and_exact_where_the_contract_needs_it() -> None:
    q = codec.quantise(records()[0])
    assert q.readings_m == (0.12, INF, 0.0, 0.5, 0.02, INF, 0.02, 0.3)
    assert q.pose == tuple(float(np.float32(v)) for v in (1.23456789, -2.5, 3.0))
    assert q.time_s == 12.345 and q.seq == 7 and q.status is RobotStatus.FAULT and q.pose_valid
    for linear, angular in CONTRACT_V1.action_table:
        command = codec.quantise(WheelCommand(1, 0, linear, angular, 0))
        assert (command.linear_mps, command.angular_radps) == (linear, angular)
    command = codec.quantise(WheelCommand(1, 0, 0.012345, -0.45678, 3))
    assert (command.linear_mps, command.angular_radps) == (0.0123, -0.457)


def test_distances_on_the_contract_grid_travel_exactly() -> None:
    quantum = CONTRACT_V1.reading_quantum_m
    grid = [k * quantum for k in range(0, 1000)] + [INF]
    for start in range(0, len(grid), 8):
        chunk = tuple((grid[start : start + 8] + [INF] * 8)[:8])
        assert codec.quantise(SensorFrame(1, 0, 0.0, chunk, (0.0, 0.0, 0.0))).readings_m == chunk


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.floats(0.0, 700.0), st.just(INF)), min_size=8, max_size=8))
def test_the_policy_sees_the_same_readings_before_and_after_the_link(distances) -> None:
    sent = NeighbourState(1, 0, 0.0, (0.0, 0.0, 0.0), distances)
    received = codec.quantise(sent)
    np.testing.assert_array_equal(
        readings_from_distances(received.readings_m), readings_from_distances(sent.readings_m)
    )


def test_a_yaw_at_the_limit_stays_within_it_after_float32_rounding() -> None:
    for yaw in (MAX_YAW_RAD, -MAX_YAW_RAD):
        q = codec.quantise(NeighbourState(1, 0, 0.0, (0.0, 0.0, yaw), (INF,) * 8))
        assert abs(q.pose[2]) <= MAX_YAW_RAD and q.pose[2] == float(np.float32(q.pose[2]))


# ---- corruption -------------------------------------------------------------------------------
@pytest.mark.parametrize("record", records(), ids=lambda r: type(r).__name__)
def test_crc_catches_every_single_bit_flip_in_a_body(record) -> None:
    header = codec.header_for(record)
    body = codec.encode_body(record, 9, header)
    for bit in range(len(body) * 8):
        flipped = bytearray(body)
        flipped[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(MalformedFrame):
            codec.decode_body(header, bytes(flipped))


@pytest.mark.parametrize("record", records()[6:9], ids=["firmware", "runtime", "bridge"])
def test_no_single_bit_flip_in_an_identifier_yields_a_record(record) -> None:
    frames = codec.encode(record, 9)  # a heartbeat's two classic frames, each with the flipped identifier
    for bit in range(29):
        reassembler = Reassembler(timeout_s=0.25)
        malformed = False
        for frame in frames:
            try:
                assert reassembler.push(frame.can_id ^ (1 << bit), frame.data, 0.0) is None, f"bit {bit}"
            except MalformedFrame:
                malformed = True
        if malformed:
            continue
        # taken for the first frames of a longer record: it never completes and is counted
        reassembler.expire(1.0)
        assert reassembler.take_incomplete() == 1, f"bit {bit}"


def test_bad_lengths_are_malformed() -> None:
    frames = codec.encode(records()[0], 0)
    with pytest.raises(MalformedFrame, match="first frame of 7 bytes"):
        Reassembler().push(frames[0].can_id, frames[0].data[:7], 0.0)
    reassembler = Reassembler()
    for f in frames[:-1]:
        reassembler.push(f.can_id, f.data, 0.0)
    with pytest.raises(MalformedFrame, match="has 5 bytes; expected 4"):
        reassembler.push(frames[-1].can_id, frames[-1].data + b"\0", 0.0)


# ---- reassembly -------------------------------------------------------------------------------
def test_a_lost_middle_frame_breaks_the_transfer_once_and_the_next_one_decodes() -> None:
    reassembler = Reassembler()
    frames = codec.encode(records()[0], 1)
    reassembler.push(frames[0].can_id, frames[0].data, 0.0)
    reassembler.push(frames[1].can_id, frames[1].data, 0.0)
    with pytest.raises(MalformedFrame, match="frame 3 out of order; expected 2"):
        reassembler.push(frames[3].can_id, frames[3].data, 0.0)
    for f in frames[4:]:
        assert reassembler.push(f.can_id, f.data, 0.0) is None  # already counted
    assert push_all(reassembler, codec.encode(records()[0], 2))[1] == 2


def test_continuation_frames_without_a_start_are_counted_once() -> None:
    reassembler = Reassembler()
    frames = codec.encode(records()[2], 1)
    with pytest.raises(MalformedFrame, match="frame 1 without frame 0"):
        reassembler.push(frames[1].can_id, frames[1].data, 0.0)
    assert all(reassembler.push(f.can_id, f.data, 0.0) is None for f in frames[2:])


def test_superseded_and_timed_out_transfers_are_discarded_and_counted() -> None:
    reassembler = Reassembler(timeout_s=0.25)
    frames = codec.encode(records()[0], 1)
    reassembler.push(frames[0].can_id, frames[0].data, 0.0)
    assert push_all(reassembler, codec.encode(records()[0], 2), now_s=0.1)[1] == 2
    assert reassembler.take_incomplete() == 1
    for f in frames[:3]:
        reassembler.push(f.can_id, f.data, 1.0)
    assert reassembler.pending == 1
    reassembler.expire(1.3)
    assert reassembler.pending == 0 and reassembler.take_incomplete() == 1
    assert reassembler.take_incomplete() == 0


def test_interleaved_transfers_from_different_robots_reassemble() -> None:
    a = codec.encode(SensorFrame(1, 1, 0.0, (0.1,) * 8, (1.0, 2.0, 0.5)), 1)
    b = codec.encode(SensorFrame(2, 1, 0.0, (0.2,) * 8, (3.0, 4.0, 0.5)), 1)
    reassembler = Reassembler()
    done = [r for pair in zip(a, b) for f in pair if (r := reassembler.push(f.can_id, f.data, 0.0))]
    assert sorted(r[0].robot_id for r in done) == [1, 2]


def test_memory_stays_bounded_under_a_flood_of_starts() -> None:
    reassembler = Reassembler(max_partials=64)
    for source in range(1, 251):
        for kind in (MsgType.SENSOR_FRAME, MsgType.NEIGHBOUR_STATE):
            header = CanHeader(kind, source, 0 if kind is MsgType.NEIGHBOUR_STATE else source)
            reassembler.push(header.to_id(0), bytes(8), 0.0)
    assert reassembler.pending <= 64
    assert reassembler.take_incomplete() == 500 - 64


def _bogus_first_frame(frames: list[CanFrame], fill: int = 0xAA) -> CanFrame:
    """A forged first frame for the transfer of ``frames``: the same identifier, other bytes."""
    return CanFrame(frames[0].can_id, bytes([fill]) * 8)


@pytest.mark.parametrize("after", range(0, 6), ids=lambda k: f"after-frame-{k}")
def test_a_forged_first_frame_slipped_into_a_transfer_costs_one_count_not_the_record(after) -> None:
    record = records()[0]
    frames = codec.encode(record, 9)
    interleaved = frames[: after + 1] + [_bogus_first_frame(frames)] + frames[after + 1 :]
    reassembler = Reassembler()
    out = push_all(reassembler, interleaved)
    assert out is not None and out[0] == codec.quantise(record)
    reassembler.expire(10.0)
    assert reassembler.take_incomplete() == 1  # the forged transfer, once


def test_one_forged_first_frame_per_transfer_costs_no_record_of_a_stream() -> None:
    reassembler = Reassembler()
    got = []
    for seq in range(40):
        frames = codec.encode(SensorFrame(3, seq, 0.2 * seq, (0.1,) * 8, (1.0, 2.0, 0.5)), seq)
        frames.insert(1 + seq % 5, _bogus_first_frame(frames, seq))
        got += [r[0].seq for f in frames if (r := reassembler.push(f.can_id, f.data, 0.2 * seq))]
    assert got == list(range(40))


def test_a_genuine_transfer_outlives_more_forged_first_frames_than_a_stream_holds() -> None:
    record = records()[0]
    frames = codec.encode(record, 9)
    reassembler = Reassembler(per_stream=4)
    forged = [_bogus_first_frame(frames, k) for k in range(10)]
    # the genuine transfer took its second frame: fresh forged starts are pushed out before it
    sequence = forged[:3] + frames[:2] + forged[3:] + frames[2:]
    assert push_all(reassembler, sequence)[0] == codec.quantise(record)


def test_a_stray_continuation_frame_is_counted_once_and_the_genuine_transfer_goes_on() -> None:
    record = records()[0]
    frames = codec.encode(record, 9)
    stray = CanFrame(frames[3].can_id, bytes(8))  # frame 3 while the transfer waits for frame 2
    reassembler = Reassembler()
    for f in frames[:2]:
        assert reassembler.push(f.can_id, f.data, 0.0) is None
    with pytest.raises(MalformedFrame, match="frame 3 out of order; expected 2"):
        reassembler.push(stray.can_id, stray.data, 0.0)
    assert push_all(reassembler, frames[2:])[0] == codec.quantise(record)
    reassembler.expire(10.0)
    assert reassembler.take_incomplete() == 0


# ---- sequence numbers -------------------------------------------------------------------------
def _command(seq: int, action: int = 1) -> WheelCommand:
    return WheelCommand(3, seq, 0.04, 0.0, action)


def test_sequence_gaps_count_lost_records_across_the_wrap() -> None:
    tracker = SequenceTracker()
    assert tracker.observe(MsgType.SENSOR_FRAME, 3, 250, _command(1)) == 0
    assert tracker.observe(MsgType.SENSOR_FRAME, 3, 251, _command(2)) == 0
    assert tracker.observe(MsgType.SENSOR_FRAME, 3, 2, _command(3)) == 6  # 252..255, 0, 1 lost
    assert tracker.observe(MsgType.HEARTBEAT_FIRMWARE, 3, 100, _command(4)) == 0  # another stream
    assert tracker.observe(MsgType.SENSOR_FRAME, 4, 0, _command(5)) == 0  # another robot


def test_duplicates_and_replayed_late_frames_are_rejected_a_restart_resyncs() -> None:
    tracker = SequenceTracker(stale_window=16)
    tracker.observe(MsgType.WHEEL_COMMAND, 3, 95, _command(95))
    assert tracker.observe(MsgType.WHEEL_COMMAND, 3, 100, _command(100)) == 4
    with pytest.raises(RejectedFrame, match="duplicate"):
        tracker.observe(MsgType.WHEEL_COMMAND, 3, 100, _command(100))
    with pytest.raises(RejectedFrame, match="behind"):
        tracker.observe(MsgType.WHEEL_COMMAND, 3, 95, _command(95))  # a replay of a record already accepted
    assert tracker.observe(MsgType.WHEEL_COMMAND, 3, 10, _command(10)) == 0  # far behind: the sender restarted
    assert tracker.observe(MsgType.WHEEL_COMMAND, 3, 11, _command(11)) == 0


def test_a_record_spoofed_with_the_next_sequence_number_does_not_lock_the_genuine_stream_out() -> None:
    tracker = SequenceTracker(stale_window=16)
    tracker.observe(MsgType.WHEEL_COMMAND, 3, 40, _command(40))
    accepted = []
    for lseq in range(41, 61):
        rogue = _command(1000 + lseq, action=3)
        tracker.observe(MsgType.WHEEL_COMMAND, 3, lseq, rogue)  # the rogue takes the next number first
        tracker.observe(MsgType.WHEEL_COMMAND, 3, lseq, _command(lseq))  # the genuine record: no duplicate
        accepted.append(lseq)
    assert accepted == list(range(41, 61))
    # a jump ahead does not make the genuine numbers behind it "late"
    tracker.observe(MsgType.WHEEL_COMMAND, 3, 75, _command(2000, action=3))
    assert [tracker.observe(MsgType.WHEEL_COMMAND, 3, lseq, _command(lseq)) for lseq in range(61, 77)] == [0] * 16
    # what the rogue sent is refused when it comes again, like any repeat
    with pytest.raises(RejectedFrame, match="duplicate"):
        tracker.observe(MsgType.WHEEL_COMMAND, 3, 76, _command(76))


def test_with_authentication_the_sequence_only_counts_losses() -> None:
    tracker = SequenceTracker(refuse_repeats=False)
    tracker.observe(MsgType.SENSOR_FRAME, 3, 7, _command(1))
    assert tracker.observe(MsgType.SENSOR_FRAME, 3, 7, _command(1)) == 0  # freshness decided it was new
    assert tracker.observe(MsgType.SENSOR_FRAME, 3, 10, _command(2)) == 2


# ---- roles ------------------------------------------------------------------------------------
def _h(kind: MsgType, source: int, dest: int) -> CanHeader:
    return CanHeader(kind, source, dest)


def test_runtime_takes_its_firmware_and_other_robots_neighbour_states() -> None:
    screen = lambda h: codec.screen("runtime", 3, h)  # noqa: E731
    assert screen(_h(MsgType.SENSOR_FRAME, 3, 3)) is Verdict.ACCEPT
    assert screen(_h(MsgType.SENSOR_FRAME, 5, 5)) is Verdict.IGNORE
    assert screen(_h(MsgType.HEARTBEAT_FIRMWARE, 3, 3)) is Verdict.ACCEPT
    assert screen(_h(MsgType.NEIGHBOUR_STATE, 5, 0)) is Verdict.ACCEPT
    assert screen(_h(MsgType.NEIGHBOUR_STATE, 3, 0)) is Verdict.IGNORE  # own echo
    assert screen(_h(MsgType.WHEEL_COMMAND, 3, 3)) is Verdict.IGNORE
    assert screen(_h(MsgType.HEARTBEAT_RUNTIME, 3, 0)) is Verdict.IGNORE


def test_firmware_refuses_wheel_commands_from_another_robot() -> None:
    assert codec.screen("firmware", 3, _h(MsgType.WHEEL_COMMAND, 3, 3)) is Verdict.ACCEPT
    assert codec.screen("firmware", 3, _h(MsgType.WHEEL_COMMAND, 7, 3)) is Verdict.REJECT
    assert codec.screen("firmware", 3, _h(MsgType.WHEEL_COMMAND, 7, 7)) is Verdict.IGNORE
    assert codec.screen("firmware", 3, _h(MsgType.SENSOR_FRAME, 3, 3)) is Verdict.IGNORE


def test_bridge_and_neighbour_roles() -> None:
    assert codec.screen("bridge", None, _h(MsgType.WHEEL_COMMAND, 9, 9)) is Verdict.ACCEPT
    assert codec.screen("bridge", None, _h(MsgType.SENSOR_FRAME, 9, 9)) is Verdict.IGNORE
    assert codec.screen("neighbour", 3, _h(MsgType.NEIGHBOUR_STATE, 4, 0)) is Verdict.ACCEPT
    assert codec.screen("neighbour", 3, _h(MsgType.SENSOR_FRAME, 3, 3)) is Verdict.IGNORE


def _matches(filters, can_id: int) -> bool:
    return any((f["can_id"] ^ can_id) & f["can_mask"] == 0 for f in filters)


@pytest.mark.parametrize("role, me", [("runtime", 3), ("firmware", 3), ("neighbour", 3), ("bridge", None),
                                      ("monitor", None)])
def test_bus_filters_pass_everything_the_role_screen_wants(role, me) -> None:
    filters = codec.acceptance_filters(role, me)
    rng = random.Random(1)
    for _ in range(5000):
        header = _h(rng.choice(list(MsgType)), rng.choice([3, 4, rng.randint(1, 250)]), rng.choice([0, 3, 4, 9]))
        wanted = codec.screen(role, me, header) is not Verdict.IGNORE
        if wanted:
            assert _matches(filters, header.to_id(rng.randint(0, 5))), (role, header)
    assert not _matches(filters, (1 << 28) | (1 << 5))  # reserved bits set: never passed


# ---- fuzzing ----------------------------------------------------------------------------------
finite = st.floats(-1e4, 1e4, allow_nan=False)
distance = st.one_of(st.floats(0.0, 1e4), st.just(INF))
robot = st.integers(1, 250)
seq32 = st.integers(0, 2**32 - 1)
any_record = st.one_of(
    st.builds(SensorFrame, robot, seq32, finite, st.tuples(*[distance] * 8),
              st.tuples(finite, finite, st.floats(-12.0, 12.0)), st.booleans(), st.sampled_from(RobotStatus)),
    st.builds(NeighbourState, robot, seq32, finite, st.tuples(finite, finite, st.floats(-12.0, 12.0)),
              st.tuples(*[distance] * 8)),
    st.builds(WheelCommand, robot, seq32, st.floats(-1.0, 1.0), st.floats(-20.0, 20.0), st.integers(-1, 127)),
    st.builds(Heartbeat, robot, seq32, st.sampled_from(HEARTBEAT_ROLES), st.sampled_from(RobotStatus)),
)


def mutate(frames: list[tuple[int, bytes]], rng: random.Random) -> list[tuple[int, bytes]]:
    """Bit flips, identifier flips, truncation, extension, loss, repetition, reordering, junk."""
    frames = list(frames)
    for _ in range(rng.randint(0, 4)):
        op = rng.choice(["flip", "id", "truncate", "extend", "drop", "repeat", "swap", "junk"])
        if not frames or op == "junk":
            frames.insert(rng.randint(0, len(frames)), (rng.getrandbits(29), rng.randbytes(rng.randint(0, 64))))
            continue
        i = rng.randrange(len(frames))
        can_id, data = frames[i]
        if op == "flip" and data:
            bit = rng.randrange(len(data) * 8)
            flipped = bytearray(data)
            flipped[bit // 8] ^= 1 << (bit % 8)
            frames[i] = (can_id, bytes(flipped))
        elif op == "id":
            frames[i] = (can_id ^ (1 << rng.randrange(29)), data)
        elif op == "truncate":
            frames[i] = (can_id, data[: rng.randint(0, len(data))])
        elif op == "extend":
            frames[i] = (can_id, data + rng.randbytes(rng.randint(1, 8)))
        elif op == "drop":
            del frames[i]
        elif op == "repeat":
            frames.insert(i, frames[i])
        elif op == "swap":
            j = rng.randrange(len(frames))
            frames[i], frames[j] = frames[j], frames[i]
    return frames


VALID = [(r, fd) for r in records() for fd in (False, True)]


@pytest.mark.slow
@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**64 - 1), st.integers(0, 2))
def test_fuzzed_frames_only_ever_raise_malformed_frame(seed, clock_step) -> None:
    # one seed drives the mutations: much cheaper than a hypothesis draw per choice
    rng = random.Random(seed)
    reassembler = Reassembler(timeout_s=0.25, max_partials=32)
    now = 0.0
    for _ in range(rng.randint(1, 4)):
        if rng.random() < 0.25:
            frames = [(rng.getrandbits(29), rng.randbytes(rng.randint(0, 64))) for _ in range(rng.randint(1, 8))]
        else:
            record, fd = rng.choice(VALID)
            frames = mutate([(f.can_id, f.data) for f in codec.encode(record, rng.randrange(256), fd=fd)], rng)
        for can_id, data in frames:
            now += clock_step * 0.1
            try:
                result = reassembler.push(can_id, data, now)
            except MalformedFrame:
                continue
            if result is not None:
                assert isinstance(result[0], (SensorFrame, NeighbourState, WheelCommand, Heartbeat))
    assert reassembler.pending <= 32


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(list(MsgType)), robot, st.integers(0, 250), st.binary(min_size=0, max_size=64))
def test_random_bodies_are_refused_or_decode_to_exactly_what_they_encode(kind, source, dest, body) -> None:
    header = CanHeader(kind, source, dest)
    try:
        record, link_seq = codec.decode_body(header, body)
    except MalformedFrame:
        return
    # a random body passing length and CRC (about 1 in 65536) must be a canonical encoding
    assert codec.encode_body(record, link_seq, header) == body


@settings(max_examples=300, deadline=None)
@given(any_record, st.booleans())
def test_any_valid_record_round_trips(record, fd) -> None:
    record_out, _, _ = push_all(Reassembler(), codec.encode(record, 5, fd=fd))
    assert record_out == codec.quantise(record)
    assert codec.quantise(record_out) == record_out  # quantisation is idempotent

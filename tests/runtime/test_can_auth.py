"""Authenticated CAN: key derivation, sealed layouts, and the refusal of unauthenticated, forged, replayed and stale records."""

from __future__ import annotations

import hashlib
import hmac
import math
import os

import pytest

from runtime.errors import ConfigError
from runtime.links import MalformedFrame, RejectedFrame
from runtime.links import can_codec as codec
from runtime.links.can_auth import CanAuthConfig, CanSigner, CanVerifier, derive_can_key, freshness_at
from runtime.links.can_codec import CanFrame, MsgType
from runtime.links.can_reassembly import Reassembler
from runtime.messages import Heartbeat, NeighbourState, Role, SensorFrame, WheelCommand
from runtime.protocol import CAN_AUTH_KEY_LABEL, CAN_AUTH_MAC_BYTES, CAN_AUTH_WINDOW_S
from tests.support.fakes import FakeClock

KEY = bytes(range(32))
NOW_S = 1_800_000_000.0  # a UNIX time (2027)

RECORDS = [
    SensorFrame(3, 7, 12.5, (0.12, math.inf, 0.0, 0.5, 0.02, 0.3, 0.02, 0.3), (1.25, -2.5, 3.0)),
    NeighbourState(4, 9, 3.2, (-0.25, 0.75, -3.0), (math.inf, 0.08, 0.01, 0.49, math.inf, 0.11, 0.33, 0.05)),
    WheelCommand(3, 11, 0.04, 0.0, 1),
    Heartbeat(3, 12, Role.RUNTIME, instance=0x1234ABCD),
    Heartbeat(3, 13, Role.FIRMWARE),
]


def _ends(clock: FakeClock | None = None, key: bytes = KEY, window_s: float = CAN_AUTH_WINDOW_S):
    clock = clock or FakeClock(NOW_S)
    config = CanAuthConfig(key, window_s)
    return CanSigner(config, clock), Reassembler(verifier=CanVerifier(config, clock)), clock


def _push(reassembler: Reassembler, frames: list[CanFrame]):
    results = [reassembler.push(f.can_id, f.data, 0.0) for f in frames]
    done = [r for r in results if r is not None]
    assert len(done) <= 1
    return done[0] if done else None


# ---- key and layout ---------------------------------------------------------------------------
def test_the_can_key_is_the_hmac_of_the_label_under_the_swarm_key() -> None:
    assert derive_can_key(KEY) == hmac.new(KEY, b"swarm-can-auth-v1", hashlib.sha256).digest()
    assert CAN_AUTH_KEY_LABEL == b"swarm-can-auth-v1"
    assert derive_can_key(KEY) != KEY and derive_can_key(os.urandom(32)) != derive_can_key(KEY)


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("record", RECORDS, ids=lambda r: type(r).__name__)
def test_every_record_travels_sealed_and_opens_to_its_quantised_self(record, fd) -> None:
    signer, reassembler, _ = _ends()
    frames = signer.encode(record, 21, fd=fd)
    header = codec.CanHeader.from_id(frames[0].can_id)
    assert header.authenticated and all(f.can_id & (1 << 8) for f in frames)
    length = codec.wire_body_length(header.msg_type, authenticated=True)
    assert length == codec.body_length(header.msg_type) + 12  # 4 freshness + 8 MAC bytes
    assert len(frames) == codec.frame_count(header.msg_type, fd, authenticated=True)
    record_out, link_seq, _ = _push(reassembler, frames)
    assert record_out == codec.quantise(record) and link_seq == 21


def test_the_sealed_body_is_payload_freshness_mac_crc_as_documented() -> None:
    clock = FakeClock(NOW_S)
    signer, _, _ = _ends(clock)
    record = RECORDS[2]
    (frame,) = signer.encode(record, 5, fd=True)
    header = codec.CanHeader.from_id(frame.can_id)
    body = frame.data[: codec.wire_body_length(MsgType.WHEEL_COMMAND, True)]
    plain = codec.encode_body(record, 5, header)[:-2]
    freshness = freshness_at(NOW_S)
    assert body[: len(plain)] == plain
    assert int.from_bytes(body[len(plain) : len(plain) + 4], "little") == freshness % 2**32
    message = bytes(header.key) + freshness.to_bytes(8, "little") + plain
    mac = hmac.new(derive_can_key(KEY), message, hashlib.sha256).digest()[:CAN_AUTH_MAC_BYTES]
    assert body[len(plain) + 4 : len(plain) + 12] == mac
    assert codec.check_crc(header, body) == body[:-2]


def test_classic_costs_one_frame_more_per_record_fd_none() -> None:
    for kind, plain, sealed in ((MsgType.WHEEL_COMMAND, 2, 3), (MsgType.SENSOR_FRAME, 6, 7),
                                (MsgType.NEIGHBOUR_STATE, 6, 7), (MsgType.HEARTBEAT_RUNTIME, 2, 3)):
        assert codec.frame_count(kind, False) == plain and codec.frame_count(kind, False, True) == sealed
        assert codec.frame_count(kind, True, True) == 1


def test_bad_configurations_are_refused() -> None:
    with pytest.raises(ConfigError, match="32 bytes"):
        CanAuthConfig(b"short")
    with pytest.raises(ConfigError, match="auth_window_s"):
        CanAuthConfig(KEY, 0.0)
    assert repr(CanAuthConfig(KEY)) == "CanAuthConfig(window_s=2.0)"  # the key is never printed


# ---- refusals ---------------------------------------------------------------------------------
@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_an_unauthenticated_record_is_rejected_once_per_transfer(fd) -> None:
    _, reassembler, _ = _ends()
    frames = codec.encode(RECORDS[0], 1, fd=fd)
    with pytest.raises(RejectedFrame, match="unauthenticated"):
        reassembler.push(frames[0].can_id, frames[0].data, 0.0)
    assert all(reassembler.push(f.can_id, f.data, 0.0) is None for f in frames[1:])


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_records_sealed_with_another_key_are_rejected(fd) -> None:
    _, reassembler, _ = _ends()
    forger = CanSigner(CanAuthConfig(os.urandom(32)), FakeClock(NOW_S))
    with pytest.raises(RejectedFrame, match="bad MAC"):
        _push(reassembler, forger.encode(RECORDS[0], 1, fd=fd))


def test_every_single_bit_flip_of_a_sealed_body_is_refused() -> None:
    signer, _, clock = _ends()
    header = codec.CanHeader(MsgType.SENSOR_FRAME, 3, 3, authenticated=True)
    body = signer.seal_body(header, codec.encode_body(RECORDS[0], 3, header))
    for bit in range(len(body) * 8):
        flipped = bytearray(body)
        flipped[bit // 8] ^= 1 << (bit % 8)
        verifier = CanVerifier(CanAuthConfig(KEY), clock)
        with pytest.raises((MalformedFrame, RejectedFrame)):
            verifier.open(header, codec.check_crc(header, bytes(flipped)))
    # the CRC recomputed by a forger does not help: the MAC still refuses a changed payload
    for offset in range(len(body) - 2):
        changed = bytearray(body[:-2])
        changed[offset] ^= 0x01
        resealed = codec.append_crc(header, bytes(changed))
        with pytest.raises(RejectedFrame):
            CanVerifier(CanAuthConfig(KEY), clock).open(header, codec.check_crc(header, resealed))


def test_a_sealed_record_readdressed_or_retyped_is_refused() -> None:
    signer, _, clock = _ends()
    header = codec.CanHeader(MsgType.HEARTBEAT_RUNTIME, 3, 0, authenticated=True)
    sealed = signer.seal(header, codec.encode_body(RECORDS[3], 3, header)[:-2])
    for other in (codec.CanHeader(MsgType.HEARTBEAT_RUNTIME, 4, 0, authenticated=True),
                  codec.CanHeader(MsgType.HEARTBEAT_FIRMWARE, 3, 3, authenticated=True)):
        with pytest.raises(RejectedFrame, match="bad MAC"):
            CanVerifier(CanAuthConfig(KEY), clock).open(other, sealed)


def test_a_replayed_record_is_rejected_and_the_stream_goes_on() -> None:
    signer, reassembler, clock = _ends()
    first = signer.encode(RECORDS[0], 1)
    assert _push(reassembler, first) is not None
    clock.advance(0.2)
    with pytest.raises(RejectedFrame, match="replayed"):
        _push(reassembler, first)
    assert _push(reassembler, signer.encode(RECORDS[0], 2)) is not None


def test_stale_and_future_records_are_rejected() -> None:
    signer, reassembler, clock = _ends(window_s=2.0)
    stale = signer.encode(RECORDS[0], 1, freshness=freshness_at(NOW_S - 2.5))
    with pytest.raises(RejectedFrame, match="stale"):
        _push(reassembler, stale)
    ahead = signer.encode(RECORDS[0], 2, freshness=freshness_at(NOW_S + 2.5))
    with pytest.raises(RejectedFrame, match="ahead"):
        _push(reassembler, ahead)
    inside = signer.encode(RECORDS[0], 3, freshness=freshness_at(NOW_S - 1.5))
    assert _push(reassembler, inside) is not None


def test_a_forged_record_moves_no_stream_state() -> None:
    signer, reassembler, clock = _ends()
    forger = CanSigner(CanAuthConfig(os.urandom(32)), clock)
    ahead = forger.encode(RECORDS[0], 1, freshness=freshness_at(NOW_S + 1.0))  # would push the floor up
    with pytest.raises(RejectedFrame):
        _push(reassembler, ahead)
    assert _push(reassembler, signer.encode(RECORDS[0], 2)) is not None  # the genuine stream is not locked out


def test_a_restarted_sender_and_a_restarted_receiver_need_no_resync() -> None:
    clock = FakeClock(NOW_S)
    signer, reassembler, _ = _ends(clock)
    for k in range(5):
        assert _push(reassembler, signer.encode(RECORDS[0], k)) is not None
        clock.advance(0.2)
    restarted = CanSigner(CanAuthConfig(KEY), clock)  # fresh counters, link sequence from 0
    assert _push(reassembler, restarted.encode(RECORDS[0], 0)) is not None
    clock.advance(0.2)
    fresh_receiver = Reassembler(verifier=CanVerifier(CanAuthConfig(KEY), clock))
    assert _push(fresh_receiver, restarted.encode(RECORDS[0], 1)) is not None


def test_freshness_is_strictly_increasing_per_stream_even_if_the_clock_steps_back() -> None:
    clock = FakeClock(NOW_S)
    signer = CanSigner(CanAuthConfig(KEY), clock)
    header = codec.CanHeader(MsgType.SENSOR_FRAME, 3, 3, authenticated=True)
    values = [signer.next_freshness(header)]
    clock.advance(-5.0)
    values += [signer.next_freshness(header) for _ in range(3)]
    assert values == sorted(set(values))
    other = codec.CanHeader(MsgType.SENSOR_FRAME, 4, 4, authenticated=True)
    assert signer.next_freshness(other) == freshness_at(NOW_S - 5.0)  # its own stream


def test_freshness_survives_the_wrap_of_its_carried_32_bits() -> None:
    wrap_s = (2**32 * 430 - 100) / 1000.0  # 0.1 s before the low 32 bits of the counter wrap
    clock = FakeClock(wrap_s)
    signer, reassembler, _ = _ends(clock)
    for k in range(3):
        assert _push(reassembler, signer.encode(RECORDS[0], k)) is not None
        clock.advance(0.1)

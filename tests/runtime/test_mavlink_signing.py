"""MAVLink 2 message signing: what a keyed link accepts and refuses, and a fuzz of the decoder.

Signing on both ends (the ``mavlink-udp-signed`` pair); forged, unsigned, replayed and
badly timed frames come from a raw socket.  The far-future forgery test is the one
pymavlink's own ``check_signature`` fails (it moves the stream's timestamp floor before
checking the HMAC); the test beside it shows that failure, so the guard is known to bite.
"""

from __future__ import annotations

import hashlib
import math
import os
import random
import signal
import socket
import time
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError
from runtime.links import RejectedFrame, open_link
from runtime.links.base import MalformedFrame
from runtime.links.dialect import swarm as dialect
from runtime.links.mavlink_codec import MavlinkCodec, SequenceGap
from runtime.keys import load_signing_key
from runtime.links.mavlink_signing import (
    ReplayGuard,
    SigningConfig,
    process_replay_guard,
    signing_timestamp,
)
from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand
from tests.runtime.link_pairs_mavlink import TEST_KEY, make_udp_pair
from tests.support.keys import write_key_file
from tests.support.wire import build_mavlink_frame

ROBOT = 3
WRONG_KEY = hashlib.sha256(b"not the swarm key").digest()
YEAR_S = 365 * 24 * 3600.0
#: where a signed frame's link id sits, counted from its end (link id, 6 timestamp, 6 signature bytes)
SIGNATURE_LINK_ID_OFFSET = 13


def heartbeat(seq: int) -> Heartbeat:
    return Heartbeat(ROBOT, seq, Role.FIRMWARE, RobotStatus.OK)


def firmware_codec(key: bytes | None, clock_offset_s: float = 0.0, link_id: int = 0) -> MavlinkCodec:
    signing = None if key is None else SigningConfig(key, link_id=link_id)
    return MavlinkCodec("firmware", ROBOT, signing=signing, clock=lambda: time.time() + clock_offset_s)


@pytest.fixture
def signed():
    pair = make_udp_pair(TEST_KEY)
    yield pair
    pair.close()


def send_raw(pair, datagram: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(datagram, pair.runtime.local_address)


def test_genuine_signed_frames_are_accepted(signed) -> None:
    frame = SensorFrame(ROBOT, 1, 2.0, (0.1,) * 8, (0.5, -0.5, 1.0))
    signed.firmware.send(frame)
    assert signed.runtime.recv(2.0) == signed.firmware.quantise(frame)
    signed.runtime.send(WheelCommand(ROBOT, 1, 0.04, 0.0, action=1))
    assert signed.firmware.recv(2.0) == signed.runtime.quantise(WheelCommand(ROBOT, 1, 0.04, 0.0, action=1))
    assert signed.runtime.stats.rejected == signed.firmware.stats.rejected == 0


def test_unsigned_frames_from_a_rogue_socket_are_rejected_and_cannot_steal_the_replies(signed) -> None:
    peer = signed.runtime.peer
    send_raw(signed, firmware_codec(None).encode(heartbeat(1)))
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 1
    assert signed.runtime.peer == peer, "an unsigned sender must not become the udpin peer"


def test_frames_signed_with_a_wrong_key_are_rejected(signed) -> None:
    send_raw(signed, firmware_codec(WRONG_KEY).encode(SensorFrame(ROBOT, 1, 1.0, (0.1,) * 8, (0.0, 0.0, 0.0))))
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 11  # every frame of the sensor frame
    assert signed.runtime.stats.received == 0


def test_a_replayed_genuine_frame_is_rejected(signed) -> None:
    genuine = firmware_codec(TEST_KEY).encode(heartbeat(7))
    send_raw(signed, genuine)
    assert signed.runtime.recv(2.0) == heartbeat(7)
    send_raw(signed, genuine)
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 1


def test_a_forged_far_future_frame_does_not_lock_out_genuine_frames(signed) -> None:
    forged = firmware_codec(WRONG_KEY, clock_offset_s=YEAR_S).encode(heartbeat(666))
    send_raw(signed, forged)
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 1
    for seq in (1, 2, 3):
        signed.firmware.send(heartbeat(seq))
        assert signed.runtime.recv(2.0) == heartbeat(seq), "a genuine frame after the forgery was refused"
    assert signed.runtime.stats.rejected == 1


def test_pymavlinks_own_check_would_lock_out_genuine_frames_after_the_same_forgery() -> None:
    """The guard above is meaningful: pymavlink's parser refuses the genuine frame."""
    forged = firmware_codec(WRONG_KEY, clock_offset_s=YEAR_S).encode(heartbeat(666))
    genuine = firmware_codec(TEST_KEY).encode(heartbeat(1))
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    mav.signing.secret_key = TEST_KEY
    mav.signing.timestamp = signing_timestamp(time.time())
    assert mav.parse_buffer(genuine)[0].get_type() == "HEARTBEAT"  # sanity: it verifies good frames
    mav2 = dialect.MAVLink(None)
    mav2.robust_parsing = True
    mav2.signing.secret_key = TEST_KEY
    mav2.signing.timestamp = signing_timestamp(time.time())
    assert mav2.parse_buffer(forged)[0].get_type() == "BAD_DATA"
    after = mav2.parse_buffer(genuine)[0].get_type()
    if after == "HEARTBEAT":
        pytest.skip("this pymavlink no longer advances the timestamp floor before the HMAC check")
    assert after == "BAD_DATA"


def test_a_genuine_frame_with_a_far_future_timestamp_is_rejected_and_moves_nothing(signed) -> None:
    send_raw(signed, firmware_codec(TEST_KEY, clock_offset_s=120.0).encode(heartbeat(1)))
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 1
    signed.firmware.send(heartbeat(2))
    assert signed.runtime.recv(2.0) == heartbeat(2)


def test_a_new_stream_that_starts_in_the_past_is_rejected(signed) -> None:
    # another link id: a stream the receiver has never seen, recorded two minutes ago
    send_raw(signed, firmware_codec(TEST_KEY, clock_offset_s=-120.0, link_id=9).encode(heartbeat(1)))
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 1


def test_the_link_id_is_covered_by_the_signature(signed) -> None:
    frame = bytearray(firmware_codec(TEST_KEY).encode(heartbeat(1)))
    frame[-13] ^= 0x01
    send_raw(signed, bytes(frame))
    assert signed.runtime.recv(0.2) is None
    assert signed.runtime.stats.rejected == 1


def test_outgoing_timestamps_strictly_increase_even_when_the_clock_steps_back() -> None:
    times = iter([1.7e9 + 10.0] * 3 + [1.7e9] * 3)
    codec = MavlinkCodec("firmware", ROBOT, signing=SigningConfig(TEST_KEY), clock=lambda: next(times))
    stamps = [int.from_bytes(codec.encode(heartbeat(k))[-12:-6], "little") for k in range(6)]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps
    assert stamps[0] == signing_timestamp(1.7e9 + 10.0)


def test_signing_keys_load_from_bytes_or_files(tmp_path) -> None:
    raw = write_key_file(tmp_path / "key.bin", TEST_KEY)
    hexed = write_key_file(tmp_path / "key.hex", TEST_KEY, hex_digits=True)
    assert load_signing_key(signing_key_file=raw) == TEST_KEY == load_signing_key(signing_key_file=hexed)
    assert load_signing_key(TEST_KEY) == TEST_KEY and load_signing_key() is None
    with pytest.raises(ConfigError, match="32 bytes; got 5 bytes"):
        load_signing_key(b"short")
    with pytest.raises(ConfigError, match="not both"):
        load_signing_key(TEST_KEY, raw)
    with pytest.raises(ConfigError, match="cannot read"):
        open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, signing_key_file=tmp_path / "missing")


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620])
def test_a_key_file_other_users_may_read_or_replace_is_refused_with_the_fix(tmp_path, mode) -> None:
    if os.name != "posix":
        pytest.skip("POSIX file modes")
    key_file = write_key_file(tmp_path / "swarm.key", TEST_KEY, mode=mode)
    with pytest.raises(ConfigError) as info:
        load_signing_key(signing_key_file=key_file)
    message = str(info.value)
    assert str(key_file) in message and f"chmod 600 {key_file}" in message and "\n" not in message
    with pytest.raises(ConfigError, match="chmod 600"):
        open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, signing_key_file=key_file)
    os.chmod(key_file, 0o600)
    assert load_signing_key(signing_key_file=key_file) == TEST_KEY
    os.chmod(key_file, 0o400)
    assert load_signing_key(signing_key_file=key_file) == TEST_KEY


# ---- one replay state per process ----------------------------------------------------------------
def test_the_links_of_a_process_each_sign_with_a_link_id_of_their_own() -> None:
    guard = ReplayGuard()
    a = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="runtime", signing_key=TEST_KEY, replay_guard=guard)
    b = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="neighbour", signing_key=TEST_KEY, replay_guard=guard)
    try:
        assert (a.codec.signing_link_id, b.codec.signing_link_id) == (0, 1)
        with pytest.raises(ConfigError, match="link id 1 is already used"):
            open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, signing_key=TEST_KEY, signing_link_id=1,
                      replay_guard=guard)
        wire = b.codec.encode(NeighbourState(ROBOT, 1, 1.0, (0.0, 0.0, 0.0), (0.2,) * 8))
        assert wire[-SIGNATURE_LINK_ID_OFFSET] == 1
    finally:
        a.close()
        b.close()
    c = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, signing_key=TEST_KEY, replay_guard=guard)
    try:
        assert c.codec.signing_link_id == 0, "a closed link's id is free again"
    finally:
        c.close()


def test_a_frame_accepted_on_one_link_is_a_replay_on_every_other_link_of_the_process() -> None:
    guard = ReplayGuard()
    firmware_link = MavlinkCodec("runtime", ROBOT, signing=SigningConfig(TEST_KEY), replay_guard=guard)
    neighbour_link = MavlinkCodec("neighbour", ROBOT, signing=SigningConfig(TEST_KEY), replay_guard=guard)
    elsewhere = MavlinkCodec("neighbour", 4, signing=SigningConfig(TEST_KEY))  # robot 4's neighbour channel
    heard = elsewhere.encode(NeighbourState(4, 7, 1.4, (0.5, 0.5, 0.0), (0.2,) * 8))
    assert neighbour_link.decode(heard) == NeighbourState(4, 7, 1.4, (0.5, 0.5, 0.0), (0.2,) * 8)
    with pytest.raises(RejectedFrame, match="replayed"):
        firmware_link.decode(heard)  # per-link replay state would take it for a new stream
    # the control: a link of another process (its own guard) has never seen the stream and takes it
    other_process = MavlinkCodec("runtime", ROBOT, signing=SigningConfig(TEST_KEY))
    assert other_process.decode(heard) is not None


def test_a_frame_one_link_signed_replayed_into_another_link_of_the_process_is_refused() -> None:
    guard = ReplayGuard()
    neighbour_link = MavlinkCodec("neighbour", ROBOT, signing=SigningConfig(TEST_KEY), replay_guard=guard)
    firmware_link = MavlinkCodec("runtime", ROBOT, signing=SigningConfig(TEST_KEY), replay_guard=guard)
    ours = neighbour_link.encode(NeighbourState(ROBOT, 1, 1.0, (0.0, 0.0, 0.0), (0.2,) * 8))
    with pytest.raises(RejectedFrame, match="signed by another link of this process"):
        firmware_link.decode(ours)
    assert neighbour_link.feed(ours) == [] and neighbour_link.counters.echoes == 1, "heard back on its own link: an echo"
    # and a bridge's replayed own frames likewise, whatever the link they are replayed into
    bridge_a = MavlinkCodec("bridge", ROBOT, signing=SigningConfig(TEST_KEY), replay_guard=guard)
    bridge_b = MavlinkCodec("bridge", 4, signing=SigningConfig(TEST_KEY), replay_guard=guard)
    with pytest.raises(RejectedFrame, match="another link"):
        bridge_b.decode(bridge_a.encode(SensorFrame(ROBOT, 1, 0.2, (0.1,) * 8, (0.0, 0.0, 0.0))))


def test_the_shared_state_keeps_a_forged_far_future_frame_from_locking_any_link_out() -> None:
    guard = ReplayGuard()
    links = [MavlinkCodec("runtime", ROBOT, signing=SigningConfig(TEST_KEY), replay_guard=guard),
             MavlinkCodec("neighbour", 5, signing=SigningConfig(TEST_KEY), replay_guard=guard)]
    forged = firmware_codec(WRONG_KEY, clock_offset_s=YEAR_S).encode(heartbeat(666))
    genuine_far = firmware_codec(TEST_KEY, clock_offset_s=120.0).encode(heartbeat(667))
    sender = firmware_codec(TEST_KEY)
    for link in links:
        for bad in (forged, genuine_far):
            with pytest.raises(RejectedFrame):
                link.decode(bad)
    assert links[0].decode(sender.encode(heartbeat(1))) == heartbeat(1)
    assert links[1].decode(sender.encode(heartbeat(2))) == heartbeat(2)


def test_links_opened_without_a_guard_share_the_process_one() -> None:
    a = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="runtime", signing_key=TEST_KEY)
    b = open_link("mavlink:udpin:127.0.0.1:0", robot_id=ROBOT, role="neighbour", signing_key=TEST_KEY)
    try:
        assert a.codec.signing_link_id != b.codec.signing_link_id
        heard = MavlinkCodec("neighbour", 4, signing=SigningConfig(TEST_KEY)).encode(
            NeighbourState(4, 1, 1.0, (0.0, 0.0, 0.0), (0.2,) * 8))
        assert b.codec.decode(heard) is not None
        with pytest.raises(RejectedFrame, match="replayed"):
            a.codec.decode(heard)
        assert process_replay_guard() is process_replay_guard()
    finally:
        a.close()
        b.close()


# ---- fuzz: only MalformedFrame / RejectedFrame ever come out -------------------------------------
ALLOWED = (SensorFrame, WheelCommand, NeighbourState, Heartbeat, MalformedFrame, RejectedFrame, SequenceGap)


@pytest.fixture
def no_hang() -> Iterator[None]:
    """Fail (instead of hanging CI) if a fuzz test runs for more than a minute."""
    if not hasattr(signal, "SIGALRM"):
        yield
        return

    def expire(signum: int, frame: object) -> None:
        raise TimeoutError("decoder fuzz test hung")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(60)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _receivers() -> list[MavlinkCodec]:
    return [
        MavlinkCodec("runtime", ROBOT),
        MavlinkCodec("firmware", ROBOT, signing=SigningConfig(TEST_KEY)),
        MavlinkCodec("bridge", framing="stream"),
        MavlinkCodec("bridge", signing=SigningConfig(TEST_KEY), framing="stream"),
    ]


def _check(receivers: list[MavlinkCodec], data: bytes) -> None:
    for codec in receivers:
        items = codec.feed(data)
        assert all(isinstance(i, ALLOWED) for i in items), items
        assert codec.counters.internal_errors == 0


_SAMPLES = [
    SensorFrame(ROBOT, 9, 4.5, (0.1, math.inf, 0.0, 0.5, 0.2, 0.3, 0.04, 0.45), (1.0, -2.0, 3.0)),
    WheelCommand(ROBOT, 70_000, 0.04, -1.0, action=4),
    NeighbourState(ROBOT, 3, 1.0, (0.1, 0.2, 0.3), (0.2,) * 8),
    Heartbeat(ROBOT, 1, Role.RUNTIME, RobotStatus.FAULT),
]


@pytest.mark.slow
@settings(max_examples=700, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=600))
def test_random_bytes_only_ever_decode_into_link_errors(no_hang, data: bytes) -> None:
    _check(_receivers(), data)


@pytest.mark.slow
@settings(max_examples=700, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    which=st.integers(0, len(_SAMPLES) - 1),
    key=st.sampled_from([None, TEST_KEY]),
    flips=st.lists(st.integers(0, 10_000), min_size=1, max_size=3),
    cut=st.integers(0, 700),
)
def test_bit_flipped_and_truncated_frames_only_ever_decode_into_link_errors(no_hang, which, key, flips, cut) -> None:
    sender = MavlinkCodec("bridge", signing=None if key is None else SigningConfig(key))
    data = bytearray(sender.encode(_SAMPLES[which]))
    for bit in flips:
        bit %= len(data) * 8
        data[bit // 8] ^= 1 << (bit % 8)
    _check(_receivers(), bytes(data[: max(1, cut)]) if cut < len(data) else bytes(data))


_MSG_IDS = sorted(dialect.mavlink_map)
_OURS = [0, 30, 32, 84, 132, 44100, 44101]


@pytest.mark.slow
@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    msgid=st.one_of(st.sampled_from(_OURS), st.sampled_from(_MSG_IDS)),
    payload=st.binary(min_size=1, max_size=255),
    sysid=st.sampled_from([ROBOT, 4, 0, 255]),
    compid=st.sampled_from([1, 191, 192, 240, 0]),
    signed=st.booleans(),
)
def test_well_framed_frames_with_random_payloads_only_ever_decode_into_records_or_link_errors(
    no_hang, msgid, payload, sysid, compid, signed
) -> None:
    frame = build_mavlink_frame(msgid, payload, sysid, compid, TEST_KEY if signed else None)
    receivers = _receivers()
    _check(receivers, frame)
    # a sensor frame's parts in random order with random contents: still only records or errors
    rng = random.Random(len(payload) * 1000 + msgid)
    key = TEST_KEY if signed else None
    parts = [build_mavlink_frame(rng.choice(_OURS), payload, ROBOT, 1, key) for _ in range(4)]
    _check(receivers, b"".join(parts))

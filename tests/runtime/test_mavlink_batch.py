"""Several records per datagram (``Link.send_many``) and NeighbourState frames packed once.

What a relaying bridge relies on: a batch reaches the receiver as the same records, in the
same order, as one ``send`` each would (every record of a batched datagram decoded), within
the datagram limits the receiving framer enforces, never splitting a record; and a
NeighbourState's frame, packed once for many links, is byte for byte what each link would
have packed itself (its own header seq, CRC and signature).
"""

from __future__ import annotations

import math
import socket

import pytest

from runtime.links import open_link
from runtime.links.mavlink_codec import FrameTemplates, MavlinkCodec
from runtime.links.mavlink_framer import MavlinkFramer, message_id
from runtime.links.mavlink_signing import ReplayGuard, SigningConfig
from runtime.links.dialect import swarm as dialect
from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame
from runtime.protocol import MAVLINK_MAX_DATAGRAM_BYTES, MAVLINK_MAX_FRAMES_PER_DATAGRAM
from tests.runtime.link_pairs_mavlink import TEST_KEY

RECEIVER = 3
CLOCK_S = 1.7e9  # a fixed signing clock, so two codecs sign alike


def state(robot_id: int, seq: int = 5, x: float = 0.25) -> NeighbourState:
    return NeighbourState(robot_id=robot_id, seq=seq, time_s=seq * 0.2, pose=(x, -0.5, 1.25),
                          readings_m=(0.05, math.inf, 0.1234, 0.2, math.inf, 0.3, 0.07, 0.45))


def marker(seq: int = 5) -> Heartbeat:
    return Heartbeat(robot_id=RECEIVER, seq=seq, role=Role.BRIDGE, status=RobotStatus.OK)


def frame(seq: int = 5) -> SensorFrame:
    return SensorFrame(robot_id=RECEIVER, seq=seq, time_s=1.0, readings_m=(0.1,) * 8, pose=(0.1, 0.2, 0.3),
                       pose_valid=True, status=RobotStatus.OK)


def bridge_codec(templates: FrameTemplates, signed: bool) -> MavlinkCodec:
    signing = SigningConfig(TEST_KEY, link_id=7) if signed else None
    return MavlinkCodec("bridge", signing=signing, clock=lambda: CLOCK_S, replay_guard=ReplayGuard(),
                        frame_templates=templates)


def packed_from_scratch(codec: MavlinkCodec, record: NeighbourState) -> bytes:
    """The frame as the codec packs any record's messages (no template involved)."""
    (msg,) = codec.mapper.messages(record)
    return codec._frame(msg, record.robot_id)


# ---- encode once -------------------------------------------------------------------------------
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_state_packed_once_gives_each_link_the_bytes_it_would_have_packed(signed: bool) -> None:
    shared = FrameTemplates()
    links = [bridge_codec(shared, signed) for _ in range(3)]
    references = [bridge_codec(FrameTemplates(), signed) for _ in range(3)]
    # a state relayed many times (header seqs move on, wrapping past 255), others between
    states = [state(4), state(5), state(4), state(6, x=-0.0), state(6, x=0.0)] * 60
    for record in states:
        for codec, reference in zip(links, references):
            assert codec.encode(record) == packed_from_scratch(reference, record)
    assert shared.hits > shared.misses  # the point: packed once, reused


def test_minus_zero_and_zero_poses_keep_their_own_bytes() -> None:
    codec = bridge_codec(FrameTemplates(), signed=False)
    plus, minus = codec.encode(state(4, x=0.0)), codec.encode(state(4, x=-0.0))
    assert plus[10:] != minus[10:]  # payloads differ (float sign bit), not just the header seq


def test_the_template_store_keeps_at_most_its_capacity() -> None:
    templates = FrameTemplates(capacity=4)
    codec = bridge_codec(templates, signed=False)
    for seq in range(20):
        codec.encode(state(4, seq))
    assert len(templates) == 4


# ---- several records per datagram --------------------------------------------------------------
def _capture(records: list, *, signed: bool = False) -> list[bytes]:
    """The datagrams a bridge ``udpout`` link's send_many(records) puts on the wire."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        sink.settimeout(2.0)
        port = sink.getsockname()[1]
        options = {"signing_key": TEST_KEY, "replay_guard": ReplayGuard()} if signed else {}
        with open_link(f"mavlink:udpout:127.0.0.1:{port}", role="bridge", **options) as link:
            link.send_many(records)
            assert link.stats.sent == len(records)
        got = []
        sink.settimeout(0.3)
        try:
            while True:
                got.append(sink.recv(65536))
        except TimeoutError:
            return got


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_batch_packs_whole_records_within_the_receivers_datagram_limits(signed: bool) -> None:
    records = [state(r) for r in range(4, 53)] + [marker()]  # 49 relays and the round marker
    datagrams = _capture(records, signed=signed)
    assert 1 < len(datagrams) < len(records)
    frames = [MavlinkFramer().split(d) for d in datagrams]
    for data, split in zip(datagrams, frames):
        assert len(data) <= MAVLINK_MAX_DATAGRAM_BYTES
        assert len(split) <= MAVLINK_MAX_FRAMES_PER_DATAGRAM
        assert all(isinstance(f, bytes) for f in split)
    ids = [message_id(f) for split in frames for f in split]
    assert ids == [dialect.MAVLINK_MSG_ID_SWARM_NEIGHBOUR_STATE] * 49 + [dialect.MAVLINK_MSG_ID_HEARTBEAT]


def test_a_sensor_frame_is_never_split_across_datagrams() -> None:
    records = [state(4), state(5), frame(), state(6), frame(6)]
    datagrams = _capture(records)
    for data in datagrams:
        ids = [message_id(f) for f in MavlinkFramer().split(data)]
        parts = ids.count(dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR)
        assert parts in (0, 8, 16)  # whole SensorFrames only
        assert ids.count(dialect.MAVLINK_MSG_ID_SWARM_SENSOR_FRAME) * 8 == parts


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_runtime_decodes_every_record_of_batched_datagrams_in_order(signed: bool) -> None:
    options = {"signing_key": TEST_KEY} if signed else {}
    with open_link("mavlink:udpin:127.0.0.1:0", role="runtime", robot_id=RECEIVER, replay_guard=ReplayGuard(),
                   **options) as runtime:
        port = runtime.local_address[1]
        with open_link(f"mavlink:udpout:127.0.0.1:{port}", role="bridge", replay_guard=ReplayGuard(),
                       **options) as bridge:
            batch = [state(r) for r in range(4, 44)] + [marker()]
            bridge.send_many(batch)
            got = [runtime.recv(2.0) for _ in batch]
    assert got == [bridge.quantise(r) for r in batch]
    assert runtime.stats.received == len(batch) and runtime.stats.dropped == 0
    assert runtime.stats.malformed == 0 and runtime.stats.rejected == 0


def test_a_record_lost_inside_a_batch_is_a_sequence_gap_for_the_receiver() -> None:
    with open_link("mavlink:udpin:127.0.0.1:0", role="runtime", robot_id=RECEIVER,
                   replay_guard=ReplayGuard()) as runtime:
        port = runtime.local_address[1]
        with open_link(f"mavlink:udpout:127.0.0.1:{port}", role="bridge", replay_guard=ReplayGuard()) as bridge:
            bridge.send_many([marker(1)])
            assert runtime.recv(2.0) == marker(1)
            bridge.simulate_loss(1)
            bridge.send_many([marker(2), marker(3)])
            assert runtime.recv(2.0) == marker(3)
            assert bridge.stats.sent == 3
    assert runtime.stats.dropped == 1


def test_send_many_on_a_closed_link_refuses_like_send() -> None:
    from runtime.links import LinkClosedError

    link = open_link("memory:batch-closed", role="bridge")
    link.close()
    with pytest.raises(LinkClosedError):
        link.send_many([marker()])

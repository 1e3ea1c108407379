"""The DBC of the CAN records (``python -m runtime.links.can_dbc``), checked with ``cantools``.

``cantools`` loads the generated file and decodes frames the codec itself encodes (plain
and authenticated, every record type, robots at both ends of the id range) to the codec's
own field values; what a DBC cannot describe (classic multi-frame transfers, other robots'
ids) stays unknown to it.
"""

from __future__ import annotations

import math

import pytest

from runtime.links import can_codec
from runtime.links.can_auth import CanAuthConfig, CanSigner
from runtime.links.can_dbc import dbc_messages, dbc_text, main
from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand
from tests.support.records import as_float32

cantools = pytest.importorskip("cantools", reason="the DBC check needs cantools (pip install 'swarm-deploy[tools]')")

ROBOTS = (1, 7, 250)
INF = math.inf


def _records(robot: int) -> list:
    return [
        SensorFrame(robot, 123456, 24.6, (0.0, 0.12, INF, 0.5, 0.01, INF, 0.33, 0.49), as_float32((1.25, -0.5, 3.1)),
                    pose_valid=False, status=RobotStatus.STOPPED_BY_TIMEOUT),
        WheelCommand(robot, 4_000_000_000, -0.04, 1.0, 3),
        WheelCommand(robot, 9, 0.0, 0.0, -1),
        NeighbourState(robot, 77, 15.4, as_float32((-2.5, 0.75, -0.2)), (0.3, INF, 0.0, 0.1, 0.2, 0.25, INF, 0.5)),
        Heartbeat(robot, 5, Role.FIRMWARE, RobotStatus.BOOTING),
        Heartbeat(robot, 6, Role.RUNTIME, RobotStatus.OK, instance=0xDEADBEEF),
        Heartbeat(robot, 7, Role.BRIDGE),
    ]


def _expected(record, link_seq: int) -> dict:
    """The signal values the DBC must give, from the record as the codec carries it."""
    r = can_codec.quantise(record)
    readings = {f"reading_ps{k}": ("nothing_seen" if d == INF else d) for k, d in enumerate(getattr(r, "readings_m", ()))}
    if isinstance(r, SensorFrame):
        return {"link_seq": link_seq, "seq": r.seq, "time_s": r.time_s, **readings, "pose_x": r.pose[0],
                "pose_y": r.pose[1], "pose_yaw": r.pose[2], "pose_valid": "yes" if r.pose_valid else "no",
                "status": r.status.name}
    if isinstance(r, NeighbourState):
        return {"link_seq": link_seq, "seq": r.seq, "time_s": r.time_s, "pose_x": r.pose[0], "pose_y": r.pose[1],
                "pose_yaw": r.pose[2], **readings}
    if isinstance(r, WheelCommand):
        return {"link_seq": link_seq, "seq": r.seq, "linear_mps": r.linear_mps, "angular_radps": r.angular_radps,
                "action": "none" if r.action == -1 else r.action}
    return {"link_seq": link_seq, "seq": r.seq, "status": r.status.name, "instance": r.instance}


def _decoded(db, can_id: int, data: bytes) -> dict:
    values = db.decode_message(can_id, data)
    return {k: (str(v) if not isinstance(v, (int, float)) else v) for k, v in values.items()}


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("dbc") / "swarm.dbc"
    assert main([str(path), "--robots", ",".join(map(str, ROBOTS)), "--authenticated", "-q"]) == 0
    return cantools.database.load_file(str(path))


def test_cantools_loads_one_fd_message_per_record_type_robot_and_form(db):
    assert len(db.messages) == len(ROBOTS) * len(can_codec.MsgType) * 2
    assert all(m.is_fd and m.is_extended_frame for m in db.messages)
    sensor = db.get_message_by_name("SENSOR_FRAME_R7")
    assert sensor.frame_id == can_codec.CanHeader(can_codec.MsgType.SENSOR_FRAME, 7, 7).to_id()
    assert sensor.length == 48 and sensor.senders == ["FIRMWARE"]
    assert db.get_message_by_name("WHEEL_COMMAND_AUTH_R250").length == 24


@pytest.mark.parametrize("robot", ROBOTS)
def test_every_codec_frame_decodes_to_the_codecs_own_field_values(db, robot):
    for k, record in enumerate(_records(robot)):
        link_seq = (17 * k + robot) % 256
        (frame,) = can_codec.encode(record, link_seq, fd=True)
        got = _decoded(db, frame.can_id, frame.data)
        crc = got.pop("crc")
        assert got == pytest.approx(_expected(record, link_seq)), type(record).__name__
        assert crc == int.from_bytes(frame.data[can_codec.wire_body_length(can_codec.header_for(record).msg_type) - 2:][:2],
                                     "little")


def test_authenticated_frames_show_their_freshness_and_mac(db):
    signer = CanSigner(CanAuthConfig(bytes(range(32))), clock=lambda: 1_800_000_000.0)
    record = _records(7)[3]
    (frame,) = signer.encode(record, 5, fd=True)
    body = frame.data[:can_codec.wire_body_length(can_codec.MsgType.NEIGHBOUR_STATE, True)]
    got = _decoded(db, frame.can_id, frame.data)
    payload = len(body) - can_codec.CRC_BYTES - can_codec.AUTH_TRAILER_BYTES
    assert got["freshness"] == int.from_bytes(body[payload:payload + 4], "little") == (1_800_000_000_000 & 0xFFFFFFFF)
    assert got["mac"] == int.from_bytes(body[payload + 4:payload + 12], "little")
    assert got["seq"] == record.seq and got["reading_ps1"] == "nothing_seen"


def test_what_a_dbc_cannot_describe_stays_unknown(db):
    """Classic multi-frame transfers and robots the file was not made for."""
    classic = can_codec.encode(_records(7)[0], 0, fd=False)
    assert len(classic) == 6
    with pytest.raises(KeyError):
        db.get_message_by_frame_id(classic[1].can_id)  # frame index 1: no message has it
    with pytest.raises(Exception):
        db.decode_message(classic[0].can_id, classic[0].data)  # 8 of 48 bytes: not the message
    (other,) = can_codec.encode(_records(3)[1], 0, fd=True)
    with pytest.raises(KeyError):
        db.get_message_by_frame_id(other.can_id)


def test_the_layout_comes_from_the_codec():
    """Every signal lies inside the codec's body, and the CRC is its last two bytes."""
    for m in dbc_messages([4], authenticated=True):
        end = max(s.start_bit + s.bits for s in m.signals)
        kind = can_codec.CanHeader.from_id(m.can_id)
        assert end == 8 * can_codec.wire_body_length(kind.msg_type, kind.authenticated)
        assert m.signals[-1].name == "crc" and m.signals[-1].bits == 16
    assert dbc_text(dbc_messages([4])).startswith('VERSION ""\n')


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    for argv, expected in (([str(tmp_path / "nope" / "x.dbc")], "folder"),
                           ([str(tmp_path / "x.dbc"), "--robots", "0-3"], "--robots"),
                           ([str(tmp_path / "x.dbc"), "--robots", "240-251"], "1..250")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("python -m runtime.links.can_dbc: error: ") and expected in err

"""A DBC description of the CAN records, generated from the codec's own layouts.

``python -m runtime.links.can_dbc swarm.dbc --robots 1-7`` writes a DBC file that CAN tools
(cantools, SavvyCAN, Vector CANalyzer/CANoe, PCAN-Explorer, Wireshark with a DBC plug-in)
use to show the swarm's frames as named, scaled signals.  The byte layouts come from
:mod:`runtime.links.can_codec` itself (its ``struct`` formats, its units, its CRC size), so
the description cannot drift from the codec; ``tests/runtime/test_can_dbc.py`` decodes frames
the codec encodes with ``cantools`` and compares every field.

What a DBC can say, and what it cannot (``docs/protocol_can.md``, "A DBC of the frames"):

* it describes **one frame per message**: the CAN FD form of every record (one frame of
  12, 48 or 64 bytes, padding after the CRC).  A classic-CAN record is a multi-frame
  transfer (2 to 7 frames of 8 bytes, frame index in identifier bits 2..0) that a DBC has
  no way to reassemble: those frames show as unknown ids, or only their first 8 bytes as
  the message of index 0, depending on the tool;
* a DBC message has **one fixed identifier**, and the identifier carries the source and
  destination robot ids: the file holds one message per record type and robot
  (``SENSOR_FRAME_R3``), for the robots asked for.  Frames of other robots are unknown to it;
* it cannot check the **CRC** (CRC-16/CCITT-FALSE over type, source, destination and body:
  shown as a raw ``crc`` signal) nor, for authenticated records (``--authenticated``), the
  **MAC** and freshness (raw signals);
* "nothing seen" readings (``0xFFFF``) are a value-table entry (``nothing_seen``), not
  infinity; the SensorFrame's flag byte is split into ``pose_valid`` and ``status``.
"""

from __future__ import annotations

import argparse
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass

from runtime.contract import CONTRACT_V1, Contract
from runtime.links import can_codec
# the codec's private layout tables are its one description of the bodies: read here, never copied
from runtime.links.can_codec import (
    _ANGULAR_PER_RADPS,
    _BODY_STRUCT,
    _LINEAR_PER_MPS,
    _NOTHING_SEEN,
    CanHeader,
    MsgType,
)
from runtime.cli_args import command, command_parser, parse_int_list, setup_logging
from runtime.errors import ConfigError
from runtime.messages import (
    BROADCAST_ID,
    MAX_ANGULAR_RADPS,
    MAX_LINEAR_MPS,
    MAX_POSITION_M,
    MAX_ROBOT_ID,
    MAX_YAW_RAD,
    RobotStatus,
)
from runtime.protocol import CAN_AUTH_FRESHNESS_BYTES, CAN_AUTH_MAC_BYTES

__all__ = ["DbcSignal", "DbcMessage", "dbc_messages", "dbc_text", "main"]

_SENSORS = tuple(f"reading_ps{k}" for k in range(8))
#: names of the codec's struct fields, in struct order (a count that differs from the struct's fails loudly)
_FIELD_NAMES: dict[MsgType, tuple[str, ...]] = {
    MsgType.SENSOR_FRAME: ("link_seq", "seq", "time_s", *_SENSORS, "pose_x", "pose_y", "pose_yaw", "flags"),
    MsgType.NEIGHBOUR_STATE: ("link_seq", "seq", "time_s", "pose_x", "pose_y", "pose_yaw", *_SENSORS),
    MsgType.WHEEL_COMMAND: ("link_seq", "seq", "linear_mps", "angular_radps", "action"),
    MsgType.HEARTBEAT_FIRMWARE: ("link_seq", "seq", "status", "instance"),
    MsgType.HEARTBEAT_RUNTIME: ("link_seq", "seq", "status", "instance"),
    MsgType.HEARTBEAT_BRIDGE: ("link_seq", "seq", "status", "instance"),
}
#: who sends and who reads each type (DBC nodes), as docs/protocol_can.md's table of types says
_NODES: dict[MsgType, tuple[str, tuple[str, ...]]] = {
    MsgType.WHEEL_COMMAND: ("RUNTIME", ("FIRMWARE",)),
    MsgType.SENSOR_FRAME: ("FIRMWARE", ("RUNTIME",)),
    MsgType.NEIGHBOUR_STATE: ("RUNTIME", ("RUNTIME", "BRIDGE")),
    MsgType.HEARTBEAT_FIRMWARE: ("FIRMWARE", ("RUNTIME",)),
    MsgType.HEARTBEAT_RUNTIME: ("RUNTIME", ("FIRMWARE", "RUNTIME", "BRIDGE")),
    MsgType.HEARTBEAT_BRIDGE: ("BRIDGE", ("RUNTIME",)),
}
#: the SensorFrame flag byte: bit 0 pose valid, bits 1..3 the RobotStatus (as can_codec packs it)
_POSE_VALID_BIT = 0
_STATUS_BITS = (1, 3)
#: struct letter -> (bits, signed, value type: 0 integer, 1 float32, 2 float64)
_STRUCT_TYPES = {"B": (8, False, 0), "b": (8, True, 0), "H": (16, False, 0), "h": (16, True, 0),
                 "I": (32, False, 0), "i": (32, True, 0), "f": (32, True, 1), "d": (64, True, 2)}
_DBC_EXTENDED = 0x80000000
_STATUS_CHOICES = {int(s): s.name for s in RobotStatus}


@dataclass(frozen=True)
class DbcSignal:
    """One signal: little-endian (Intel), ``start_bit`` = its least significant bit."""

    name: str
    start_bit: int
    bits: int
    signed: bool = False
    value_type: int = 0  # 0 integer, 1 IEEE float32, 2 IEEE float64
    factor: float = 1.0
    minimum: float = 0.0
    maximum: float = 0.0
    unit: str = ""
    choices: tuple[tuple[int, str], ...] = ()


@dataclass(frozen=True)
class DbcMessage:
    """One CAN FD frame of one record type from (and to) given robots."""

    name: str
    can_id: int  # 29-bit
    length: int  # FD data length (body plus padding)
    sender: str
    receivers: tuple[str, ...]
    comment: str
    signals: tuple[DbcSignal, ...]


def _struct_fields(fmt: str) -> list[str]:
    """``"<BId8H3fB"`` -> ``["B", "I", "d", "H" x 8, "f" x 3, "B"]``."""
    out: list[str] = []
    for count, letter in re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<>=!@")):
        out += [letter] * (int(count) if count else 1)
    return out


def _field_signal(name: str, letter: str, offset: int, contract: Contract) -> list[DbcSignal]:
    bits, signed, value_type = _STRUCT_TYPES[letter]
    start = offset * 8
    if name.startswith("reading_"):
        q = contract.reading_quantum_m
        return [DbcSignal(name, start, bits, factor=q, maximum=(_NOTHING_SEEN - 1) * q, unit="m",
                          choices=((_NOTHING_SEEN, "nothing_seen"),))]
    if name == "flags":
        lo, hi = _STATUS_BITS
        return [DbcSignal("pose_valid", start + _POSE_VALID_BIT, 1, maximum=1, choices=((0, "no"), (1, "yes"))),
                DbcSignal("status", start + lo, hi - lo + 1, maximum=7, choices=tuple(_STATUS_CHOICES.items()))]
    if name == "status":
        return [DbcSignal(name, start, bits, maximum=255, choices=tuple(_STATUS_CHOICES.items()))]
    if name == "linear_mps":
        return [DbcSignal(name, start, bits, True, factor=1 / _LINEAR_PER_MPS, minimum=-MAX_LINEAR_MPS,
                          maximum=MAX_LINEAR_MPS, unit="m/s")]
    if name == "angular_radps":
        return [DbcSignal(name, start, bits, True, factor=1 / _ANGULAR_PER_RADPS, minimum=-MAX_ANGULAR_RADPS,
                          maximum=MAX_ANGULAR_RADPS, unit="rad/s")]
    if name == "action":
        return [DbcSignal(name, start, bits, True, minimum=-1, maximum=127, choices=((-1, "none"),))]
    if name in ("pose_x", "pose_y", "pose_yaw"):
        limit, unit = (MAX_YAW_RAD, "rad") if name == "pose_yaw" else (MAX_POSITION_M, "m")
        return [DbcSignal(name, start, bits, signed, value_type, minimum=-limit, maximum=limit, unit=unit)]
    if name == "time_s":
        return [DbcSignal(name, start, bits, signed, value_type, unit="s")]
    return [DbcSignal(name, start, bits, signed, value_type, maximum=float((1 << (bits - signed)) - 1))]


def _signals(msg_type: MsgType, authenticated: bool, contract: Contract) -> tuple[DbcSignal, ...]:
    layout: struct.Struct = _BODY_STRUCT[msg_type]
    letters = _struct_fields(layout.format)
    names = _FIELD_NAMES[msg_type]
    if len(letters) != len(names):
        raise AssertionError(f"{msg_type.name}: the codec's layout {layout.format!r} has {len(letters)} fields; "
                             f"this description names {len(names)}: update _FIELD_NAMES")
    signals: list[DbcSignal] = []
    offset = 0
    for name, letter in zip(names, letters):
        signals += _field_signal(name, letter, offset, contract)
        offset += struct.calcsize("<" + letter)
    if authenticated:
        signals.append(DbcSignal("freshness", offset * 8, CAN_AUTH_FRESHNESS_BYTES * 8,
                                 maximum=float((1 << (CAN_AUTH_FRESHNESS_BYTES * 8)) - 1)))
        offset += CAN_AUTH_FRESHNESS_BYTES
        signals.append(DbcSignal("mac", offset * 8, CAN_AUTH_MAC_BYTES * 8,
                                 maximum=float((1 << (CAN_AUTH_MAC_BYTES * 8)) - 1)))
        offset += CAN_AUTH_MAC_BYTES
    assert offset + can_codec.CRC_BYTES == can_codec.wire_body_length(msg_type, authenticated)
    signals.append(DbcSignal("crc", offset * 8, can_codec.CRC_BYTES * 8, maximum=float((1 << 16) - 1)))
    return tuple(signals)


def _destination(msg_type: MsgType, robot_id: int) -> int:
    """The destination the codec gives a record of ``msg_type`` about ``robot_id`` (:func:`can_codec.header_for`)."""
    if msg_type in (MsgType.WHEEL_COMMAND, MsgType.SENSOR_FRAME, MsgType.HEARTBEAT_FIRMWARE):
        return robot_id
    return BROADCAST_ID


def dbc_messages(robot_ids: Iterable[int], *, authenticated: bool = False,
                 contract: Contract = CONTRACT_V1) -> list[DbcMessage]:
    """One :class:`DbcMessage` per record type and robot (and per authenticated form, if asked)."""
    modes = (False, True) if authenticated else (False,)
    out: list[DbcMessage] = []
    for robot_id in robot_ids:
        if not 1 <= robot_id <= MAX_ROBOT_ID:
            raise ValueError(f"robot ids are 1..{MAX_ROBOT_ID}; got {robot_id}")
        for msg_type in MsgType:
            for auth in modes:
                header = CanHeader(msg_type, robot_id, _destination(msg_type, robot_id), 0, auth)
                sender, receivers = _NODES[msg_type]
                tag = "_AUTH" if auth else ""
                out.append(DbcMessage(
                    name=f"{msg_type.name}{tag}_R{robot_id}", can_id=header.to_id(), sender=sender, receivers=receivers,
                    length=can_codec.fd_frame_length(can_codec.wire_body_length(msg_type, auth)),
                    comment=(f"{msg_type.name} of robot {robot_id}{', authenticated' if auth else ''}: "
                             "its CAN FD frame (docs/protocol_can.md)"),
                    signals=_signals(msg_type, auth, contract),
                ))
    return out


def _number(x: float) -> str:
    return repr(float(x)) if not float(x).is_integer() else str(int(x))


def dbc_text(messages: list[DbcMessage]) -> str:
    """The DBC file for ``messages``: every message a CAN FD frame with an extended identifier."""
    lines = ['VERSION ""', "", "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_", "\tBA_DEF_DEF_",
             "\tSIG_VALTYPE_", "", "BS_:", "", "BU_: FIRMWARE RUNTIME BRIDGE", "", ""]
    for m in messages:
        dbc_id = m.can_id | _DBC_EXTENDED
        lines.append(f"BO_ {dbc_id} {m.name}: {m.length} {m.sender}")
        for s in m.signals:
            sign = "-" if s.signed else "+"
            lines.append(f" SG_ {s.name} : {s.start_bit}|{s.bits}@1{sign} ({_number(s.factor)},0) "
                         f"[{_number(s.minimum)}|{_number(s.maximum)}] \"{s.unit}\" {','.join(m.receivers)}")
        lines.append("")
    lines.append('CM_ "The swarm CAN protocol v1 (docs/protocol_can.md), generated by python -m runtime.links.can_dbc '
                 'from runtime/links/can_codec.py. One message per record type and robot, CAN FD frames only: '
                 'classic multi-frame transfers, the CRC and the MAC are beyond what a DBC describes.";')
    for m in messages:
        lines.append(f'CM_ BO_ {m.can_id | _DBC_EXTENDED} "{m.comment}";')
    lines += [
        'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved",'
        '"reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD",'
        '"ExtendedCAN_FD";',
        'BA_DEF_ "BusType" STRING ;',
        'BA_DEF_DEF_ "VFrameFormat" "ExtendedCAN_FD";',
        'BA_DEF_DEF_ "BusType" "CAN FD";',
        'BA_ "BusType" "CAN FD";',
    ]
    for m in messages:
        lines.append(f'BA_ "VFrameFormat" BO_ {m.can_id | _DBC_EXTENDED} 15;')
    for m in messages:
        for s in m.signals:
            if s.choices:
                table = " ".join(f'{value} "{label}"' for value, label in s.choices)
                lines.append(f"VAL_ {m.can_id | _DBC_EXTENDED} {s.name} {table} ;")
    for m in messages:
        for s in m.signals:
            if s.value_type:
                lines.append(f"SIG_VALTYPE_ {m.can_id | _DBC_EXTENDED} {s.name} : {s.value_type};")
    return "\n".join(lines) + "\n"


PROG = "python -m runtime.links.can_dbc"


def _parser() -> argparse.ArgumentParser:
    p = command_parser(PROG, "Write a DBC of the swarm's CAN FD frames for the given robots.")
    p.add_argument("output", metavar="OUT.dbc", help="the DBC file to write")
    p.add_argument("--robots", default="1-10", metavar="IDS",
                   help="robot ids to describe, e.g. 1-7 or 1,3,5 (default 1-10): ids are part of every identifier")
    p.add_argument("--authenticated", action="store_true",
                   help="also describe the authenticated frames (freshness and MAC as raw signals)")
    return p


@command(PROG)
def main(argv: list[str] | None = None) -> int:
    """``python -m runtime.links.can_dbc OUT.dbc [--robots 1-7] [--authenticated]``; exit 2 for bad input."""
    from runtime.files import atomic_write_text, check_output_path

    args = _parser().parse_args(argv)
    setup_logging(args)
    robots = parse_int_list(args.robots, "--robots", minimum=1)
    if robots[-1] > MAX_ROBOT_ID:
        raise ConfigError(f"--robots are robot ids 1..{MAX_ROBOT_ID}; got {args.robots!r}")
    messages = dbc_messages(robots, authenticated=args.authenticated)
    atomic_write_text(check_output_path(args.output), dbc_text(messages))
    if not args.quiet:
        print(f"{args.output}: {len(messages)} messages, robots {args.robots}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

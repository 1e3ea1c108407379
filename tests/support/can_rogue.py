"""A rogue process on one robot's CAN bus (``udp_multicast``), for the security suite.

``python -m tests.support.can_rogue ATTACK READY GROUP PORT ROBOT [--authenticated-bus]``
joins the bus as a plain python-can node (no key, no filters), creates ``READY`` once it
attacks, and on SIGTERM prints one JSON line of what it did, then exits 0.  Attacks:

* ``next-seq-copy``: for every genuine SensorFrame of ``ROBOT`` it hears, it at once sends
  the same record again under the genuine sender's *next* link sequence number (the genuine
  frame that follows then used to be refused as a duplicate);
* ``next-seq-ahead``: the same, with a record of its own (seq from :data:`ROGUE_SEQ` on,
  an obstacle all round, another pose): a spoofer that wants to be acted on;
* ``jam``: on each genuine first frame of a SensorFrame of ``ROBOT`` it hears, at once
  sends a few forged first frames with its identifier, so that they land inside the
  genuine transfer (which one forged first frame used to destroy);
* ``refused``: for every genuine SensorFrame and WheelCommand of ``ROBOT`` it hears, sends
  an unauthenticated copy and one sealed with a key of its own (both under the next link
  sequence number and with seq from :data:`ROGUE_SEQ` on), and replays the genuine frames
  as captured (at once, and the previous record's again).

``--authenticated-bus``: the genuine traffic is authenticated CAN (the rogue reads the
plain payload in front of the MAC, which it cannot check).  The figures it prints
(``interleaved`` for ``jam``: genuine transfers with a forged frame between their first
and last frame, as the bus delivered them) say whether the attack really happened.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Any

import can

from runtime.links import MalformedFrame
from runtime.links import can_codec as codec
from runtime.messages import SensorFrame

__all__ = ["ROGUE_SEQ", "main"]

#: the seq numbers of the rogue's own SensorFrames (far above any genuine frame of a short run)
ROGUE_SEQ = 1_000_000
#: classic frames are 8 bytes at most; a transfer is complete when its body length is reached
_FRAME_BYTES = 8
#: ``jam``: forged first frames sent on each genuine first frame heard
_FORGED_PER_TRANSFER = 3
#: the identifier bit of authenticated frames (docs/protocol_can.md)
_AUTH_BIT = 1 << 8
_AUTH_TRAILER = 12
_FORGED_FILL = 0xA5


class _Collector:
    """Classic transfers of the types it watches, from frames in bus order (no checks: the rogue trusts the bus)."""

    def __init__(self, robot: int, kinds: tuple[codec.MsgType, ...]) -> None:
        self.robot = robot
        self.kinds = kinds
        self._open: dict[int, tuple[list[can.Message], bytearray]] = {}

    def push(self, msg: can.Message) -> tuple[codec.CanHeader, list[can.Message], bytes] | None:
        can_id = msg.arbitration_id
        authenticated = bool(can_id & _AUTH_BIT)
        try:
            header = codec.CanHeader.from_id(can_id & ~_AUTH_BIT)
        except MalformedFrame:
            return None
        if header.msg_type not in self.kinds or self.robot not in (header.source, header.dest):
            return None
        need = codec.body_length(header.msg_type) + (_AUTH_TRAILER if authenticated else 0)
        prefix = can_id & ~0x7
        if header.index == 0:
            self._open[prefix] = ([], bytearray())
        if prefix not in self._open:
            return None
        frames, body = self._open[prefix]
        frames.append(msg)
        body += bytes(msg.data)
        if len(body) < need:
            return None
        del self._open[prefix]
        return header, frames, bytes(body[:need])


class _RogueBus:
    """The rogue's bus: ``udp_multicast`` loops every frame back to its sender, and the rogue skips its own."""

    def __init__(self, group: str, port: int) -> None:
        self.bus = can.Bus(interface="udp_multicast", channel=group, port=port)
        self._own: collections.Counter[tuple[int, bytes]] = collections.Counter()

    def send(self, can_id: int, data: bytes, *, skip_echo: bool = True) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, is_extended_id=True, data=data))
        if skip_echo:
            self._own[(can_id, bytes(data))] += 1

    def send_frames(self, frames: list[Any]) -> None:
        for frame in frames:
            if isinstance(frame, tuple):
                self.send(*frame)
            else:
                self.send(frame.can_id, frame.data)

    def recv(self, timeout_s: float) -> can.Message | None:
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            key = (msg.arbitration_id, bytes(msg.data))
            if self._own[key] > 0:
                self._own[key] -= 1
                continue
            return msg


def _record(header: codec.CanHeader, body: bytes, authenticated: bool) -> tuple[Any, int]:
    if authenticated:
        return codec.decode_payload(header, body[: -(_AUTH_TRAILER + codec.CRC_BYTES)])
    return codec.decode_body(header, body)


def _rogue_frame(record: SensorFrame, n: int) -> SensorFrame:
    x, y, yaw = record.pose
    return SensorFrame(record.robot_id, ROGUE_SEQ + n, record.time_s + 0.1, (0.05,) * 8,
                       (x + 0.5, y - 0.5, -yaw), True, record.status)


def _spoof(bus: _RogueBus, collector: _Collector, done: dict[str, int], copy: bool, authenticated: bool) -> None:
    while True:
        msg = bus.recv(1.0)
        if msg is None:
            continue
        got = collector.push(msg)
        if got is None:
            continue
        header, _, body = got
        record, link_seq = _record(header, body, authenticated)
        forged = record if copy else _rogue_frame(record, done["forged_records"])
        bus.send_frames(codec.encode(forged, link_seq + 1))
        done["forged_records"] += 1


def _jam(group: str, port: int, robot: int, done: dict[str, int], authenticated: bool) -> None:
    """React to each genuine first frame with a few forged ones (raw sockets: python-can reacts too slowly)."""
    import msgpack
    from can.interfaces.udp_multicast.utils import pack_message

    first = codec.CanHeader(codec.MsgType.SENSOR_FRAME, robot, robot).to_id(0) | (_AUTH_BIT if authenticated else 0)
    forged = bytes([_FORGED_FILL]) * _FRAME_BYTES
    datagram = pack_message(can.Message(arbitration_id=first, is_extended_id=True, data=forged))
    need = codec.body_length(codec.MsgType.SENSOR_FRAME) + (_AUTH_TRAILER if authenticated else 0)
    last_index = -(-need // _FRAME_BYTES) - 1
    family = socket.AF_INET6 if ":" in group else socket.AF_INET  # the SIL's group is IPv6 interface-local
    rx = socket.socket(family, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    rx.bind(("", port))
    if family == socket.AF_INET6:
        rx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, socket.inet_pton(family, group) + struct.pack("@I", 0))
    else:
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + struct.pack("@I", 0))
    tx = socket.socket(family, socket.SOCK_DGRAM)
    in_transfer = hit = False
    while True:
        message = msgpack.unpackb(rx.recv(2048), raw=False)
        can_id = message.get("arbitration_id", -1)
        if can_id & ~0x7 != first:
            continue
        if bytes(message.get("data", b"")) == forged:  # one of ours, as the bus ordered it
            hit = hit or in_transfer
            continue
        index = can_id & 0x7
        if index == 0:
            for _ in range(_FORGED_PER_TRANSFER):
                tx.sendto(datagram, (group, port))
            done["forged_first_frames"] += _FORGED_PER_TRANSFER
            in_transfer, hit = True, False
        elif index == last_index and in_transfer:
            in_transfer = False
            done["genuine_transfers"] += 1
            done["interleaved"] += int(hit)


def _refused(bus: _RogueBus, collector: _Collector, done: dict[str, int]) -> None:
    from runtime.links.can_auth import CanAuthConfig, CanSigner

    forger = CanSigner(CanAuthConfig(os.urandom(32)))
    previous: dict[codec.MsgType, list[can.Message]] = {}
    while True:
        msg = bus.recv(1.0)
        if msg is None:
            continue
        got = collector.push(msg)
        if got is None:
            continue
        header, frames, body = got
        record, link_seq = _record(header, body, bool(msg.arbitration_id & _AUTH_BIT))
        if isinstance(record, SensorFrame):
            record = _rogue_frame(record, done["unauthenticated"])
        bus.send_frames(codec.encode(record, link_seq + 1))
        done["unauthenticated"] += 1
        source = header.source if header.msg_type is codec.MsgType.WHEEL_COMMAND else None
        bus.send_frames(forger.encode(record, link_seq + 1, source=source))
        done["forged"] += 1
        for replay in (frames, previous.get(header.msg_type)):
            if replay:
                bus.send_frames([(m.arbitration_id, bytes(m.data)) for m in replay])
                done["replayed"] += 1
        previous[header.msg_type] = frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("attack", choices=("next-seq-copy", "next-seq-ahead", "jam", "refused"))
    p.add_argument("ready", type=Path)
    p.add_argument("group")
    p.add_argument("port", type=int)
    p.add_argument("robot", type=int)
    p.add_argument("--authenticated-bus", action="store_true")
    args = p.parse_args(argv)
    done = {"forged_records": 0, "forged_first_frames": 0, "genuine_transfers": 0, "interleaved": 0,
            "unauthenticated": 0, "forged": 0, "replayed": 0}

    def finish(*_: object) -> None:
        print(json.dumps(done), flush=True)
        os._exit(0)  # from inside a blocking recv: no cleanup to wait for

    signal.signal(signal.SIGTERM, finish)
    if args.attack == "jam":
        args.ready.write_text("attacking\n")
        _jam(args.group, args.port, args.robot, done, args.authenticated_bus)
        return 0
    bus = _RogueBus(args.group, args.port)
    args.ready.write_text("attacking\n")
    if args.attack == "refused":
        _refused(bus, _Collector(args.robot, (codec.MsgType.SENSOR_FRAME, codec.MsgType.WHEEL_COMMAND)), done)
    else:
        _spoof(bus, _Collector(args.robot, (codec.MsgType.SENSOR_FRAME,)), done, args.attack == "next-seq-copy",
               args.authenticated_bus)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The physics port: how the SIL bridge hands a robot's physics to an external firmware process.

With ``swarm-sim --firmware external`` the bridge plays no firmware: each robot's firmware is a
process of its own (the reference C firmware's Linux stand-in, ``firmware/linux/``, or any
other), and the runtime talks to it directly, as to a real robot.  The twin keeps the physics.
After every twin step the bridge tells each firmware what its robot senses (a SENSE message:
the tick, the twin's clock, the pose, the eight distances); the firmware's HAL hands that to
the firmware as ``swarm_hal_read_distances`` / ``swarm_hal_read_pose`` and sends its
SensorFrame at once; whenever the firmware sets its wheels it tells the bridge (WHEELS), and
the twin drives the robot with those speeds at the next step.

The wire format (``docs/firmware.md``, "The physics port"), one UDP datagram per message,
little-endian, no padding, on the bridge's loopback port (:data:`DEFAULT_PHYSICS_PORT`):

====== ======================== ==============================================================
type   direction                body after the 8-byte header (``SWPP``, version, type, robot id, 0)
====== ======================== ==============================================================
HELLO  firmware -> bridge       none: "robot id is here" (sent at start and every second)
WHEELS firmware -> bridge       left, right (float32 m/s), status (uint8), action (int8), flags
                                (uint16), command seq (uint32), commands applied (uint32)
SENSE  bridge -> firmware       tick (uint32), time (uint32 ms of the twin's clock), x, y, yaw
                                (float32), flags (uint8), 0 (3 bytes), 8 distances (float32 m, inf =
                                nothing within range)
RADIO  both ways                a MAVLink datagram of the robot's link: firmware -> bridge what its
                                runtime broadcast (NeighbourStates), bridge -> firmware what the
                                twin's radio delivers to it (others' states), to send on as it is
====== ======================== ==============================================================

WHEELS flags: :data:`WHEELS_RUNTIME_HEARD` (the firmware heard its robot's runtime: a
verified frame of it arrived).  SENSE flags: :data:`SENSE_POSE_VALID`, :data:`SENSE_ALIVE` (the twin robot works: a failed robot's
firmware falls silent), :data:`SENSE_LINK_CUT` (fault injection: the firmware's own link carries
nothing), :data:`SENSE_EPISODE_OVER` (the firmware shuts down), :data:`SENSE_RADIO` (the twin is
the radio: as the emulating bridge relays what runtimes broadcast on their firmware links, the
firmware hands it over in RADIO messages and sends on what comes back).  The bridge learns each robot's
address from its HELLO or WHEELS; a datagram that is no message of this format is counted and
dropped.  This module is the Python end and the one home of the layout;
``firmware/linux/physics_port.c`` is the C end (``tests/firmware`` runs them against each other).
"""

from __future__ import annotations

import math
import socket
import struct
from dataclasses import dataclass

from runtime.errors import ConfigError
from runtime.links import LinkError
from runtime.protocol import SIL_HOST

__all__ = ["DEFAULT_PHYSICS_PORT", "MAGIC", "VERSION", "HELLO", "WHEELS", "SENSE", "SENSE_POSE_VALID",
           "SENSE_ALIVE", "SENSE_LINK_CUT", "SENSE_EPISODE_OVER", "SENSE_RADIO", "RADIO", "encode_radio",
           "WHEELS_RUNTIME_HEARD", "Wheels", "Sense", "encode_sense", "decode", "encode_hello",
           "encode_wheels", "PhysicsPort", "check_physics_port"]

#: where the bridge listens by default (loopback; ``swarm-sim --physics-port``)
DEFAULT_PHYSICS_PORT = 14590
MAGIC = b"SWPP"
VERSION = 1
HELLO, WHEELS, SENSE, RADIO = 1, 2, 3, 4
SENSE_POSE_VALID, SENSE_ALIVE, SENSE_LINK_CUT, SENSE_EPISODE_OVER, SENSE_RADIO = 1, 2, 4, 8, 16
WHEELS_RUNTIME_HEARD = 1

_HEADER = struct.Struct("<4sBBBB")
_WHEELS = struct.Struct("<ffBbHII")
_SENSE = struct.Struct("<IIfffB3x8f")
_MAX_DATAGRAM = 2048  # a RADIO message carries a MAVLink datagram (at most 1472 bytes)


@dataclass(frozen=True)
class Wheels:
    """What a firmware says it set its wheels to (m/s), with its status and the command it follows."""

    robot_id: int
    left_mps: float
    right_mps: float
    status: int
    action: int
    command_seq: int
    commands: int
    flags: int = 0


@dataclass(frozen=True)
class Sense:
    """What the bridge tells a firmware its robot senses after a twin step."""

    robot_id: int
    tick: int
    time_ms: int
    pose: tuple[float, float, float]
    flags: int
    distances_m: tuple[float, ...]


def _header(kind: int, robot_id: int) -> bytes:
    return _HEADER.pack(MAGIC, VERSION, kind, robot_id, 0)


def encode_hello(robot_id: int) -> bytes:
    return _header(HELLO, robot_id)


def encode_wheels(w: Wheels) -> bytes:
    return _header(WHEELS, w.robot_id) + _WHEELS.pack(w.left_mps, w.right_mps, w.status, w.action, w.flags,
                                                       w.command_seq, w.commands)


def encode_radio(robot_id: int, payload: bytes) -> bytes:
    return _header(RADIO, robot_id) + bytes(payload)


def encode_sense(s: Sense) -> bytes:
    return _header(SENSE, s.robot_id) + _SENSE.pack(s.tick, s.time_ms, *s.pose, s.flags, *s.distances_m)


def decode(data: bytes) -> tuple[int, int, Wheels | Sense | bytes | None]:
    """``(type, robot id, message)`` of a datagram (None for a HELLO, the payload for RADIO); ValueError if it is none."""
    if len(data) < _HEADER.size:
        raise ValueError(f"{len(data)} bytes: shorter than the header")
    magic, version, kind, robot_id, _ = _HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not a physics-port message (magic {magic!r}, version {version})")
    body = data[_HEADER.size:]
    if kind == HELLO and not body:
        return kind, robot_id, None
    if kind == RADIO:
        return kind, robot_id, bytes(body)
    if kind == WHEELS and len(body) == _WHEELS.size:
        left, right, status, action, flags, seq, commands = _WHEELS.unpack(body)
        if not (math.isfinite(left) and math.isfinite(right)):
            raise ValueError("wheel speeds must be finite")
        return kind, robot_id, Wheels(robot_id, left, right, status, action, seq, commands, flags)
    if kind == SENSE and len(body) == _SENSE.size:
        f = _SENSE.unpack(body)
        return kind, robot_id, Sense(robot_id, f[0], f[1], (f[2], f[3], f[4]), f[5], tuple(f[6:14]))
    raise ValueError(f"message type {kind} with a body of {len(body)} bytes")


class PhysicsPort:
    """The bridge's end: one UDP socket on ``SIL_HOST:port``; robots by id, each address learned from it."""

    def __init__(self, port: int = DEFAULT_PHYSICS_PORT, host: str = SIL_HOST) -> None:
        self.host, self.port = host, port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"physics port {host}:{port} is not free ({exc.strerror}); choose another "
                            "--physics-port") from None
        self.sock.setblocking(False)
        self.addresses: dict[int, tuple[str, int]] = {}
        self.malformed = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def receive_all(self) -> list[tuple[int, int, Wheels | bytes | None]]:
        """Every datagram waiting: ``(type, robot id, Wheels, RADIO payload or None)``; bad ones counted in :attr:`malformed`."""
        out: list[tuple[int, int, Wheels | bytes | None]] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out  # an ICMP error from a firmware that went away: nothing to read
            try:
                kind, robot_id, msg = decode(data)
            except ValueError:
                self.malformed += 1
                continue
            if kind == SENSE:
                self.malformed += 1  # only the bridge sends SENSE
                continue
            self.addresses[robot_id] = addr
            out.append((kind, robot_id, msg if isinstance(msg, (Wheels, bytes)) else None))

    def send_sense(self, sense: Sense) -> bool:
        return self._send(sense.robot_id, encode_sense(sense))

    def send_radio(self, robot_id: int, payload: bytes) -> bool:
        return self._send(robot_id, encode_radio(robot_id, payload))

    def _send(self, robot_id: int, data: bytes) -> bool:
        addr = self.addresses.get(robot_id)
        if addr is None:
            return False
        try:
            self.sock.sendto(data, addr)
            return True
        except OSError:
            return False

    def close(self) -> None:
        self.sock.close()


def check_physics_port(port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ConfigError(f"--physics-port must be a UDP port 1..65535; got {port!r}")
    return port

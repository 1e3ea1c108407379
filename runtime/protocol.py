"""Protocol constants and default addresses: the one place each is written (``docs/protocol.md``).

Everything here is a fact of the wire protocol or of the local SIL layout that both sides of a
link must agree on.  The runtime's control loop, the links, the SIL bridge, the launcher and the
command lines import these names; none of them writes the numbers again.

Timing (contract v1 tau = 0.2 s comes from :mod:`runtime.contract`):

* :data:`FIRMWARE_TIMEOUT_S` -- the firmware stops its wheels when no WheelCommand arrived for
  this long (enforced by the firmware, or by the bridge's firmware emulation in SIL);
* :data:`FAILSAFE_TAU` -- the runtime sends stop when no SensorFrame arrived for more than this
  many control periods;
* :data:`HEARTBEAT_PERIOD_S` -- every endpoint sends a Heartbeat this often.

Local SIL layout (what ``swarm-runtime`` connects to when given no ``--firmware-link``, and
where ``swarm-sim`` listens): robot ``k``'s firmware link is UDP port ``port_base + k`` on
:data:`SIL_HOST`; MAVLink as ``udpout`` (runtime) / ``udpin`` (bridge), CAN as one python-can
``udp_multicast`` bus per robot on :data:`CAN_UDP_GROUP`.  Every default address here stays on
this machine: loopback, or an IPv6 *interface-local* multicast group (``ff?1::/16``, RFC 4291
scope 1), which the kernel loops back to this host's sockets and never hands to a network card.
An IPv4 group or a LAN address is used only when the user names one (then the signing rule of
:mod:`runtime.links.locality` applies).
"""

from __future__ import annotations

import ipaddress

from runtime.errors import ConfigError

__all__ = [
    "FIRMWARE_TIMEOUT_S",
    "FAILSAFE_TAU",
    "HEARTBEAT_PERIOD_S",
    "LINK_KINDS",
    "SIL_HOST",
    "SIL_PORT_BASE",
    "CAN_UDP_GROUP",
    "CAN_UDP_PORT",
    "SIL_RADIO_GROUP",
    "MAVLINK_PEER_REPIN_SILENCE_S",
    "MAVLINK_MAX_DATAGRAM_BYTES",
    "MAVLINK_MAX_FRAMES_PER_DATAGRAM",
    "MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM",
    "CAN_AUTH_KEY_LABEL",
    "CAN_AUTH_MAC_BYTES",
    "CAN_AUTH_FRESHNESS_BYTES",
    "CAN_AUTH_FRESHNESS_UNIT_S",
    "CAN_AUTH_WINDOW_S",
    "CAN_REASSEMBLY_TIMEOUT_S",
    "CAN_TRANSFERS_PER_STREAM",
    "MAVLINK_COMPONENT_FIRMWARE",
    "MAVLINK_COMPONENT_RUNTIME",
    "MAVLINK_COMPONENT_NEIGHBOUR",
    "MAVLINK_COMPONENT_BRIDGE",
    "MAVLINK_COMPONENT_TESTER",
    "MAVLINK_FIRMWARE_TYPE",
    "MAVLINK_FIRMWARE_AUTOPILOT",
    "MAVLINK_FIRMWARE_BASE_MODE",
    "MAVLINK_FIRMWARE_ARMED_FLAG",
    "MAVLINK_FIRMWARE_CUSTOM_MODE",
    "MAVLINK_RUNTIME_TYPE",
    "MAVLINK_BRIDGE_TYPE",
    "MAVLINK_NOT_AN_AUTOPILOT",
    "MAVLINK_VELOCITY_FRAMES",
    "MAVLINK_DEFAULT_VELOCITY_FRAME",
    "MAVLINK_BODY_VELOCITY_FRAMES",
    "MAVLINK_WORLD_VELOCITY_FRAMES",
    "EARTH_RADIUS_M",
    "check_port_base",
    "sil_firmware_address",
    "sil_radio_address",
    "interface_local_group",
    "bracket_host",
]

#: The firmware stops its wheels when no WheelCommand arrived for this long.
FIRMWARE_TIMEOUT_S = 0.5
#: The runtime sends stop when no SensorFrame arrived for more than this many ticks (tau).
FAILSAFE_TAU = 2.0
#: Every endpoint (runtime, firmware, bridge) sends a Heartbeat this often.
HEARTBEAT_PERIOD_S = 1.0

#: The transports a default (SIL) firmware link can use.
LINK_KINDS = ("mavlink", "can")
#: The host of the local SIL bridge.
SIL_HOST = "127.0.0.1"
#: Robot k's SIL firmware link uses UDP port base + k.
SIL_PORT_BASE = {"mavlink": 14600, "can": 43200}
#: The default group and port of ``can:udp_multicast`` (the SIL bridge uses the group with one
#: port per robot, so each robot has a bus of its own).  IPv6 interface-local (``ff11::``: scope 1,
#: transient): the processes of this host hear each other and no frame reaches a wire.  A LAN
#: group (python-can's IPv4 default 239.74.163.2, TTL 1: the subnet) only when the user names it.
CAN_UDP_GROUP = "ff11::239:74:163:2"
CAN_UDP_PORT = 43113
#: The interface-local group of a SIL neighbour radio (``mavlink:mcast``) that the runtimes of a
#: run share when the bridge is not their radio (``swarm-sil --firmware c`` on CAN, tests, benchmarks).
SIL_RADIO_GROUP = "ff11::239:0:0:0"

# ---- MAVLink peers and parse limits (docs/protocol_mavlink.md sections 3 and 6) ----------------
#: A ``udpin`` link pins its reply address to the first peer it heard.  Another address takes
#: the pin over only after the pinned one sent no frame fit to pin for longer than this: one
#: heartbeat period, which a live peer never lets pass in silence (it sends a Heartbeat every
#: HEARTBEAT_PERIOD_S and, while it runs, a record every tick), while a killed or restarted one does.
MAVLINK_PEER_REPIN_SILENCE_S = HEARTBEAT_PERIOD_S
#: The largest UDP datagram a MAVLink link parses: the payload of one unfragmented IPv4 datagram
#: on Ethernet (1500-byte MTU - 20 IP - 8 UDP).  One record is one datagram and the largest,
#: a signed SensorFrame, is 619 bytes; a longer datagram is dropped unread.
MAVLINK_MAX_DATAGRAM_BYTES = 1472
#: The most frames one datagram may hold (a record's frames: a SensorFrame is 11); the rest
#: of a datagram beyond them is dropped.
MAVLINK_MAX_FRAMES_PER_DATAGRAM = 16
#: The most false frame starts (a magic byte that begins no valid frame) one datagram may
#: cost before the rest of it is dropped: every false start is a resynchronisation, so
#: without a cap a datagram of magic bytes would cost one frame check per byte.
MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM = 8

# ---- CAN reception and authentication (docs/protocol_can.md, "Transfers" and "Authenticated CAN") ----
#: A classic multi-frame transfer not complete this long after its first frame is discarded
#: (a transfer's frames go out back to back: a few milliseconds even on a loaded machine).
CAN_REASSEMBLY_TIMEOUT_S = 0.25
#: Transfers of one (type, source, destination) a receiver reassembles side by side.  Only one
#: sender owns a stream, but a forged first frame must not push the genuine transfer out:
#: a rogue needs this many first frames inside one transfer to do that.
CAN_TRANSFERS_PER_STREAM = 8
#: The CAN key is HMAC-SHA256(swarm key, this label): the swarm key file that signs MAVLink
#: also authenticates CAN, and a MAC of one protocol is never valid in the other.
CAN_AUTH_KEY_LABEL = b"swarm-can-auth-v1"
#: Bytes of HMAC-SHA256 an authenticated CAN record carries (classic and FD alike).
CAN_AUTH_MAC_BYTES = 8
#: Bytes of the freshness value an authenticated CAN record carries: the low 32 bits of the
#: sender's freshness counter (receivers rebuild the full value from their own clock).
CAN_AUTH_FRESHNESS_BYTES = 4
#: One step of the freshness counter: the counter is the sender's UNIX time in milliseconds
#: (made strictly increasing per stream).
CAN_AUTH_FRESHNESS_UNIT_S = 0.001
#: A receiver refuses an authenticated record whose freshness lies further than this from
#: its own clock, either way (stale, or from a clock running ahead).
CAN_AUTH_WINDOW_S = 2.0


# ---- MAVLink identities (docs/protocol_mavlink.md sections 2 and 5.1) --------------------------
# The numbers are common.xml's; written here (not imported from the 1.8 MB generated dialect) so
# that ``import runtime.protocol`` stays light.  tests/runtime/test_mavlink_link.py checks them
# against the dialect.
#: Component id of the robot firmware: MAV_COMP_ID_AUTOPILOT1, the component a ground station
#: shows as the vehicle.  The SIL bridge sends what the firmware it plays says (SensorFrames,
#: firmware Heartbeats, ground-station telemetry) with this component id too.
MAVLINK_COMPONENT_FIRMWARE = 1
#: Component id of the per-robot runtime: MAV_COMP_ID_ONBOARD_COMPUTER (a companion computer).
MAVLINK_COMPONENT_RUNTIME = 191
#: Component id of a runtime's neighbour channel: MAV_COMP_ID_ONBOARD_COMPUTER2.
MAVLINK_COMPONENT_NEIGHBOUR = 192
#: Component id of the SIL bridge speaking as itself (relayed states, round markers): MAV_COMP_ID_UDP_BRIDGE.
MAVLINK_COMPONENT_BRIDGE = 240
#: Component id of test tools and fault injectors (the one ground stations use): MAV_COMP_ID_MISSIONPLANNER.
MAVLINK_COMPONENT_TESTER = 190
#: HEARTBEAT.type of the firmware: MAV_TYPE_GROUND_ROVER.
MAVLINK_FIRMWARE_TYPE = 10
#: HEARTBEAT.autopilot of the firmware: MAV_AUTOPILOT_GENERIC.  A ground station then uses only
#: the common protocol; claiming ArduPilot (3) or PX4 (12) would make it ask for their
#: parameters, missions and modes, which a swarm firmware does not implement.
MAVLINK_FIRMWARE_AUTOPILOT = 0
#: HEARTBEAT.base_mode of the firmware: MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1) | MAV_MODE_FLAG_GUIDED_ENABLED
#: (8): an external computer (the runtime) commands the vehicle; custom_mode says which mode.
MAVLINK_FIRMWARE_BASE_MODE = 1 | 8
#: MAV_MODE_FLAG_SAFETY_ARMED, added to base_mode while the firmware's status is OK (its wheels
#: follow commands); cleared while the watchdog holds them, at a fault, booting, shutting down.
MAVLINK_FIRMWARE_ARMED_FLAG = 128
#: HEARTBEAT.custom_mode of the firmware: one fixed mode, the number ArduPilot Rover gives GUIDED
#: (the mode in which it obeys SET_POSITION_TARGET_LOCAL_NED), so pymavlink/MAVProxy, which read a
#: GROUND_ROVER's custom_mode with Rover's mode table, show "GUIDED".  Never a counter.
MAVLINK_FIRMWARE_CUSTOM_MODE = 15
#: HEARTBEAT.type of the runtime: MAV_TYPE_ONBOARD_CONTROLLER (ground stations list no vehicle for it).
MAVLINK_RUNTIME_TYPE = 18
#: HEARTBEAT.type of the SIL bridge's own heartbeats (the lockstep round marker): MAV_TYPE_GCS,
#: which ground stations skip when they look for vehicles.
MAVLINK_BRIDGE_TYPE = 6
#: HEARTBEAT.autopilot of everything that is no autopilot (runtime, bridge): MAV_AUTOPILOT_INVALID.
MAVLINK_NOT_AN_AUTOPILOT = 8

# ---- MAVLink velocity frames of a WheelCommand (docs/protocol_mavlink.md section 5.3) ---------
#: ``--mavlink-frame`` name -> SET_POSITION_TARGET_LOCAL_NED.coordinate_frame a runtime sends.
MAVLINK_VELOCITY_FRAMES = {"body_ned": 8, "body_frd": 12, "local_ned": 1}
#: The frame sent unless told otherwise: MAV_FRAME_BODY_NED, the one body frame both ArduPilot
#: Rover (frames 1, 7, 8, 9) and PX4 (1, 8) accept; for velocities it means body axes.
MAVLINK_DEFAULT_VELOCITY_FRAME = "body_ned"
#: Frames whose vx is the forward speed (BODY_NED, BODY_OFFSET_NED, BODY_FRD): accepted by firmware.
MAVLINK_BODY_VELOCITY_FRAMES = (8, 9, 12)
#: Frames whose (vx, vy) is a world velocity, north and east (LOCAL_NED, LOCAL_OFFSET_NED): accepted
#: by firmware, which projects it on the robot's heading.
MAVLINK_WORLD_VELOCITY_FRAMES = (1, 7)

#: Earth radius of the flat-earth map projection (WGS-84 equatorial, m) that turns twin
#: positions into GLOBAL_POSITION_INT around an ``--origin``.
EARTH_RADIUS_M = 6378137.0


def check_port_base(port_base: int, n_robots: int) -> int:
    """``port_base`` if ports base+1..base+n all lie in 1..65535; else a :class:`ConfigError`."""
    if isinstance(port_base, bool) or not isinstance(port_base, int) or port_base < 1 or port_base + n_robots > 65535:
        raise ConfigError(
            f"--port-base must leave ports base+1..base+{n_robots} within 1..65535; got {port_base!r}"
        )
    return port_base


def sil_firmware_address(kind: str, robot_id: int, side: str, *, port_base: int | None = None,
                         group: str = CAN_UDP_GROUP, host: str = SIL_HOST) -> str:
    """Robot ``robot_id``'s firmware-link address in the local SIL layout.

    ``kind``: ``mavlink`` or ``can``; ``side``: ``runtime`` (the robot's process) or ``bridge``
    (the firmware side).  On CAN both sides join the same bus, so the address is the same.
    ``host`` (MAVLink): where the bridge listens (its side) or what the runtime sends to (its
    side); default :data:`SIL_HOST`.
    """
    if kind not in LINK_KINDS:
        raise ConfigError(f"unknown link kind {kind!r}; valid: {', '.join(LINK_KINDS)}")
    if side not in ("runtime", "bridge"):
        raise ConfigError(f"unknown link side {side!r}; valid: runtime, bridge")
    base = SIL_PORT_BASE[kind] if port_base is None else port_base
    port = base + robot_id
    if isinstance(base, bool) or not isinstance(base, int) or base < 1 or port > 65535:
        raise ConfigError(f"--port-base {base} + robot id {robot_id} = port {port}; ports are 1..65535")
    if kind == "mavlink":
        mode = "udpout" if side == "runtime" else "udpin"
        return f"mavlink:{mode}:{bracket_host(host)}:{port}"
    return f"can:udp_multicast:{bracket_host(group)}:{port}"


def sil_radio_address(port: int, group: str = SIL_RADIO_GROUP) -> str:
    """The ``mavlink:mcast`` neighbour-radio address on ``group`` (default :data:`SIL_RADIO_GROUP`) and ``port``."""
    return f"mavlink:mcast:{bracket_host(group)}:{port}"


def interface_local_group(channel: int, base: str = SIL_RADIO_GROUP) -> str:
    """The interface-local group ``channel`` (0 .. 2**32 - 1) places after ``base`` (channel 0: ``base``).

    A run that must not hear another started beside it takes a channel of its own (a random one).
    """
    if not 0 <= channel < 2**32:
        raise ConfigError(f"an interface-local group channel is 0..{2**32 - 1}; got {channel}")
    return str(ipaddress.IPv6Address(int(ipaddress.IPv6Address(base)) + channel))


def bracket_host(host: str) -> str:
    """``host`` as it stands before ``:port`` in an address: an IPv6 address in brackets."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host

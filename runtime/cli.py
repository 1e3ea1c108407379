"""``swarm-runtime --robot-id N``: the per-robot process (control loop, links, failsafes).

Every refusal (bad argument, a link that cannot be opened, a model built for another
contract or changed since it was exported, an unsigned link on
an address other machines reach without ``--insecure``) is one line on stderr and exit code
2; a clean stop (SIGINT, SIGTERM, ``--max-ticks``) sends stop to the firmware, closes the
links and exits 0, also when the ``--log`` disk is full (one warning).  Another runtime heard
speaking for the same robot id stops the robot and exits 3 with one line.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
from pathlib import Path
from typing import Any, TextIO

from runtime.cli_args import (
    EXIT_DUPLICATE_ID, EXIT_INTERNAL, add_signing_key_option, command, command_parser, fail, setup_logging,
)
from runtime.errors import ConfigError, SwarmError
from runtime.guard import parse_guard
from runtime.messages import MAX_ROBOT_ID
from runtime.protocol import (CAN_UDP_GROUP, LINK_KINDS, MAVLINK_VELOCITY_FRAMES, SIL_HOST, SIL_PORT_BASE, sil_firmware_address,
                              sil_radio_address)
from runtime.rules import rule_names

__all__ = ["main"]

log = logging.getLogger("runtime.cli")

PROG = "swarm-runtime"

EPILOG = f"""\
link addresses (--firmware-link, --neighbour-link):
  mavlink:udpout:<host>:<port>     MAVLink 2, send to host:port, replies on the same socket
                                   e.g. mavlink:udpout:{SIL_HOST}:{SIL_PORT_BASE['mavlink'] + 3} (the default for robot 3)
  mavlink:udpin:<host>:<port>      MAVLink 2, listen on a port; replies go to the peer heard
                                   e.g. mavlink:udpin:0.0.0.0:14553
  mavlink:udpbcast:<bcast>:<port>  MAVLink 2, UDP broadcast on a subnet
                                   e.g. mavlink:udpbcast:<subnet broadcast>:14550
  mavlink:mcast:<group>:<port>     MAVLink 2, IP multicast (neighbour radio between runtimes)
                                   e.g. {sil_radio_address(14550)} (this machine only)
                                   or mavlink:mcast:<IPv4 group>:14550 (the subnet: sign it)
  mavlink:tcp:<host>:<port>        MAVLink 2, TCP client (reconnects), e.g. ArduPilot SITL:
                                   mavlink:tcp:127.0.0.1:5760
  mavlink:tcpin:<host>:<port>      MAVLink 2, TCP server (every client that connects)
  mavlink:serial:<device>:<baud>   MAVLink 2 on a serial port (needs pyserial)
                                   e.g. mavlink:serial:/dev/ttyAMA0:115200
  can:socketcan:<ifname>           CAN on a SocketCAN interface, e.g. can:socketcan:can0
  can:udp_multicast:<group>:<port> CAN frames over UDP multicast between processes (IPv6 [group]:port)
                                   e.g. {sil_firmware_address('can', 3, 'runtime')} (the default for robot 3 with --link can:
                                   interface-local, this machine only); an IPv4 group reaches the subnet
  can:virtual:<channel>            python-can virtual bus (one process only; tests)
                                   e.g. can:virtual:swarm
  memory:<channel>                 in-process channel (one process only; tests and tools)
                                   e.g. memory:swarm

defaults: without --firmware-link the runtime connects to a local SIL bridge:
  --link mavlink: mavlink:udpout:{SIL_HOST}:<port-base + robot id>   (port base {SIL_PORT_BASE['mavlink']})
  --link can:     can:udp_multicast:[{CAN_UDP_GROUP}]:<port-base + robot id>   (port base {SIL_PORT_BASE['can']})
  without --neighbour-link, NeighbourStates go over the firmware link and the bridge relays them.

examples:
  {PROG} --robot-id 3                                  # SIL, real time, shipped dispersion policy
  {PROG} --robot-id 3 --lockstep --log robot3.jsonl    # SIL, lockstep with the bridge
  {PROG} --robot-id 7 --model chain.onnx --firmware-link mavlink:serial:/dev/ttyAMA0:921600 \\
      --neighbour-link mavlink:mcast:<IPv4 group>:14550 --signing-key swarm.key

signing: a link on an address other machines can reach (anything but loopback, memory:,
can:virtual and IPv6 interface-local groups ff?1::) must be signed (--signing-key) unless
--insecure is given (warned loudly).

model integrity: a model exported by swarm-export carries its own SHA-256 (checked on load);
--model-sha256 pins the file's digest (swarm-export prints it); with --signing-key a model
signed by swarm-export --signing-key must verify (an unsigned one loads with a warning).
A C policy folder (--model DIR) carries a sealed manifest; --model-sha256 pins its
libswarm_policy.so (docs/c99_export.md).

exit codes: 0 clean stop (SIGINT/SIGTERM/--max-ticks; stop sent first), 2 refused input
(bad argument, link cannot be opened, model refused, unsigned non-local link), 3 another
runtime speaks for this robot id (stop sent first), 1 internal error.
"""


def _parser() -> argparse.ArgumentParser:
    p = command_parser(PROG, "Run one robot's policy: SensorFrames in, WheelCommands out, neighbour states shared.",
                       epilog=EPILOG)
    p.add_argument("--robot-id", type=int, required=True, metavar="N", help=f"this robot's id, 1..{MAX_ROBOT_ID}")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--task", default=None, help="use the policy shipped for this task (default: dispersion)")
    which.add_argument("--model", default=None, metavar="FILE.onnx|DIR|rule:TASK",
                       help="an ONNX policy written by swarm-export, a folder written by swarm-export --target c99 "
                            "(runs its compiled C), or a rule policy: " + ", ".join(rule_names()))
    p.add_argument("--firmware-link", metavar="ADDR", help="link to this robot's firmware (or the SIL bridge); see below")
    p.add_argument("--neighbour-link", metavar="ADDR", help="link to the other robots (default: through the firmware link)")
    p.add_argument("--link", choices=LINK_KINDS, default=None,
                   help="transport of the default firmware link (default mavlink)")
    p.add_argument("--port-base", type=int, metavar="N", default=None,
                   help="default firmware link port = N + robot id (mavlink %d, can %d)" % (SIL_PORT_BASE["mavlink"], SIL_PORT_BASE["can"]))
    add_signing_key_option(p, "the swarm key (32 raw bytes or 64 hex digits; swarm-keygen makes one): MAVLink 2 "
                              "signing and CAN authentication; sign every frame, refuse unsigned, forged and replayed ones")
    p.add_argument("--insecure", action="store_true",
                   help="allow unsigned links on addresses other machines can reach (loud warning)")
    p.add_argument("--model-sha256", metavar="HEX", default=None,
                   help="refuse the model unless its file has this SHA-256 (what swarm-export and sha256sum print)")
    p.add_argument("--lockstep", action="store_true", help="act on the bridge's round marker instead of a real-time timer (SIL)")
    p.add_argument("--lockstep-timeout", type=float, default=1.0, metavar="S",
                   help="lockstep: act without the marker S seconds after the SensorFrame (default 1.0)")
    p.add_argument("--log", type=Path, metavar="FILE", help="append a JSON line per tick (inputs, action, latency, link stats)")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="record every record received and sent, for swarm-replay and the standard tools: "
                        "FILE.tlog (MAVLink), .asc, .blf, .log or .csv (CAN, python-can); docs/record_replay.md")
    p.add_argument("--mavlink-frame", choices=tuple(MAVLINK_VELOCITY_FRAMES), default=None,
                   help="a MAVLink firmware link's WheelCommand velocity frame: body_ned (default; ArduPilot Rover and "
                        "PX4 both accept it), body_frd or local_ned (docs/protocol_mavlink.md, section 5.3)")
    p.add_argument("--max-ticks", type=int, metavar="K", help="stop (sending stop) after K policy steps")
    p.add_argument("--guard", default="on", metavar="on|off|fallback",
                   help="safety guard: stop when no neighbour is heard within 1.5 m for 3 ticks or an obstacle "
                        "is closer than 2 cm ahead (default on); fallback: the task's rule drives instead of a stop "
                        "while that holds (see docs/protocol.md)")
    return p


def _scheme(address: str) -> str:
    return address.partition(":")[0]


def _resolve_links(args: argparse.Namespace) -> tuple[str, str | None]:
    if not 1 <= args.robot_id <= MAX_ROBOT_ID:
        raise ConfigError(f"--robot-id must be in 1..{MAX_ROBOT_ID}; got {args.robot_id}")
    if args.firmware_link is not None:
        if args.port_base is not None:
            raise ConfigError("--port-base only applies to the default firmware link; drop it or --firmware-link")
        if args.link is not None and _scheme(args.firmware_link) != args.link:
            raise ConfigError(f"--link {args.link} contradicts --firmware-link {args.firmware_link}")
        firmware = args.firmware_link
    else:
        firmware = sil_firmware_address(args.link or "mavlink", args.robot_id, "runtime", port_base=args.port_base)
    neighbour = args.neighbour_link
    if args.mavlink_frame is not None and _scheme(firmware) != "mavlink":
        raise ConfigError(f"--mavlink-frame applies to a MAVLink firmware link; this one is {firmware}")
    if args.signing_key is not None:
        if not args.signing_key.is_file():
            raise ConfigError(f"--signing-key {args.signing_key}: no such file")
    if args.max_ticks is not None and args.max_ticks < 1:
        raise ConfigError(f"--max-ticks must be >= 1; got {args.max_ticks}")
    return firmware, neighbour


def _open(address: str, robot_id: int, role: str, signing_key: Path | None, **extra: Any) -> Any:
    from runtime.links import open_link

    options: dict[str, Any] = {"robot_id": robot_id, "role": role, **extra}
    if signing_key is not None:
        options["signing_key_file"] = signing_key
    return open_link(address, **options)


@command(PROG)
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args)

    from runtime.links import check_address
    from runtime.links.locality import require_signing
    from runtime.keys import load_signing_key
    from runtime.loop import RobotRuntime, RuntimeConfig
    from runtime.model_integrity import parse_sha256
    from runtime.policies import open_policy

    links: list[Any] = []
    log_file: TextIO | None = None
    try:
        firmware_address, neighbour_address = _resolve_links(args)
        if args.record is not None:
            from runtime.recording import check_recording_path

            check_recording_path(args.record)  # before any port is bound
        config = RuntimeConfig(robot_id=args.robot_id, lockstep=args.lockstep,
                               lockstep_timeout_s=args.lockstep_timeout, max_ticks=args.max_ticks,
                               guard=parse_guard(args.guard))
        pinned = parse_sha256(args.model_sha256) if args.model_sha256 is not None else None
        key = load_signing_key(None, args.signing_key) if args.signing_key is not None else None
        # the model first: a refused model must not leave a port bound, even briefly
        task = args.task or ("dispersion" if args.model is None else None)
        policy = open_policy(args.model, config.contract, task=task, expected_sha256=pinned, swarm_key=key)
        # the forms first, then the signing rule, then open: a refused run touches no network
        # (joining an IPv4 group alone sends a membership report onto the LAN)
        for address in (firmware_address, neighbour_address):
            if address is not None:
                check_address(address)
        require_signing([firmware_address, neighbour_address], signed=key is not None, insecure=args.insecure,
                        key_option="--signing-key")
        frame = {"velocity_frame": args.mavlink_frame} if args.mavlink_frame is not None else {}
        links.append(_open(firmware_address, args.robot_id, "runtime", args.signing_key, **frame))
        if neighbour_address is not None:
            links.append(_open(neighbour_address, args.robot_id, "neighbour", args.signing_key))
        if args.record is not None:
            from runtime.recording import RecordingLink, open_recorder, uses_can_fd

            recorder = open_recorder(args.record, can_fd=uses_can_fd(links[0]))
            links = [RecordingLink(link, recorder) for link in links]  # one file for both links, closed with them
        if args.log is not None:
            from runtime.files import check_output_path

            try:
                log_file = open(check_output_path(args.log), "a", buffering=1, encoding="utf-8")  # line-buffered
            except OSError as exc:
                raise ConfigError(f"cannot open --log {args.log}: {exc.strerror or exc}") from None
    except SwarmError as exc:
        for link in links:
            link.close()
        return fail(PROG, str(exc))

    runtime = RobotRuntime(config, policy, links[0], links[1] if len(links) > 1 else None, tick_log=log_file)
    runtime.log.info(
        "robot %d: policy %s (task %s, contract %s), firmware link %s, neighbours via %s, %s, guard %s",
        args.robot_id, policy.path, policy.task or "?", policy.contract_fingerprint, firmware_address,
        neighbour_address or "the firmware link", "lockstep" if args.lockstep else f"real time, tau {config.tau_s} s",
        args.guard,
    )
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda signum, frame: runtime.request_stop())
    try:
        runtime.run()
    except Exception:
        log.exception("the control loop failed")
        return EXIT_INTERNAL
    finally:
        runtime.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if log_file is not None:
            # a full disk: the line buffer could not be flushed; the loop already warned, the stop went out
            with contextlib.suppress(OSError):
                log_file.close()
    if runtime.duplicate_of is not None:
        return fail(PROG, f"robot id {args.robot_id} is used by another runtime (instance {runtime.duplicate_of:08x}; "
                          f"this one was {runtime.instance:08x}): the robot was stopped; give every robot its own "
                          "--robot-id", EXIT_DUPLICATE_ID)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

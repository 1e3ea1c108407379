"""``swarm-runtime --robot-id N``: the per-robot process (control loop, links, failsafes).

Every refusal (bad argument, a link that cannot be opened, a model built for another
contract, a signing key on a CAN link) is one line on stderr and exit code 2; a clean stop
(SIGINT, SIGTERM, ``--max-ticks``) sends stop to the firmware, closes the links and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from typing import Any, TextIO

from runtime.cli_args import EXIT_INTERNAL, command, command_parser, fail, setup_logging
from runtime.errors import ConfigError, SwarmError
from runtime.guard import parse_guard
from runtime.messages import MAX_ROBOT_ID
from runtime.protocol import CAN_UDP_GROUP, LINK_KINDS, SIL_HOST, SIL_PORT_BASE, sil_firmware_address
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
                                   e.g. mavlink:udpbcast:192.168.1.255:14550
  mavlink:mcast:<group>:<port>     MAVLink 2, IP multicast (neighbour radio between runtimes)
                                   e.g. mavlink:mcast:239.0.0.1:14550
  mavlink:serial:<device>:<baud>   MAVLink 2 on a serial port (needs pyserial)
                                   e.g. mavlink:serial:/dev/ttyAMA0:115200
  can:socketcan:<ifname>           CAN on a SocketCAN interface, e.g. can:socketcan:can0
  can:udp_multicast:<group>:<port> CAN frames over UDP multicast between processes/hosts
                                   e.g. can:udp_multicast:{CAN_UDP_GROUP}:{SIL_PORT_BASE['can'] + 3} (the default for robot 3 with --link can)
  can:virtual:<channel>            python-can virtual bus (one process only; tests)
                                   e.g. can:virtual:swarm
  memory:<channel>                 in-process channel (one process only; tests and tools)
                                   e.g. memory:swarm

defaults: without --firmware-link the runtime connects to a local SIL bridge:
  --link mavlink: mavlink:udpout:{SIL_HOST}:<port-base + robot id>   (port base {SIL_PORT_BASE['mavlink']})
  --link can:     can:udp_multicast:{CAN_UDP_GROUP}:<port-base + robot id>   (port base {SIL_PORT_BASE['can']})
  without --neighbour-link, NeighbourStates go over the firmware link and the bridge relays them.

examples:
  {PROG} --robot-id 3                                  # SIL, real time, shipped dispersion policy
  {PROG} --robot-id 3 --lockstep --log robot3.jsonl    # SIL, lockstep with the bridge
  {PROG} --robot-id 7 --model chain.onnx --firmware-link mavlink:serial:/dev/ttyAMA0:921600 \\
      --neighbour-link mavlink:mcast:239.0.0.1:14550 --signing-key swarm.key

exit codes: 0 clean stop (SIGINT/SIGTERM/--max-ticks; stop sent first), 2 refused input
(bad argument, link cannot be opened, model refused), 1 internal error.
"""


def _parser() -> argparse.ArgumentParser:
    p = command_parser(PROG, "Run one robot's policy: SensorFrames in, WheelCommands out, neighbour states shared.",
                       epilog=EPILOG)
    p.add_argument("--robot-id", type=int, required=True, metavar="N", help=f"this robot's id, 1..{MAX_ROBOT_ID}")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--task", default=None, help="use the policy shipped for this task (default: dispersion)")
    which.add_argument("--model", default=None, metavar="FILE.onnx|rule:TASK",
                       help="an ONNX policy written by swarm-export, or a rule policy: " + ", ".join(rule_names()))
    p.add_argument("--firmware-link", metavar="ADDR", help="link to this robot's firmware (or the SIL bridge); see below")
    p.add_argument("--neighbour-link", metavar="ADDR", help="link to the other robots (default: through the firmware link)")
    p.add_argument("--link", choices=LINK_KINDS, default=None,
                   help="transport of the default firmware link (default mavlink)")
    p.add_argument("--port-base", type=int, metavar="N", default=None,
                   help="default firmware link port = N + robot id (mavlink %d, can %d)" % (SIL_PORT_BASE["mavlink"], SIL_PORT_BASE["can"]))
    p.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex digits): sign every frame, refuse unsigned/forged ones")
    p.add_argument("--lockstep", action="store_true", help="act on the bridge's round marker instead of a real-time timer (SIL)")
    p.add_argument("--lockstep-timeout", type=float, default=1.0, metavar="S",
                   help="lockstep: act without the marker S seconds after the SensorFrame (default 1.0)")
    p.add_argument("--log", type=Path, metavar="FILE", help="append a JSON line per tick (inputs, action, latency, link stats)")
    p.add_argument("--max-ticks", type=int, metavar="K", help="stop (sending stop) after K policy steps")
    p.add_argument("--guard", default="on", metavar="on|off",
                   help="safety guard: stop when no neighbour is heard within 1.5 m for 3 ticks or an obstacle "
                        "is closer than 2 cm ahead (default on; see docs/protocol.md)")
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
    if args.signing_key is not None:
        for address in (firmware, neighbour):
            if address is not None and _scheme(address) == "can":
                raise ConfigError(
                    f"--signing-key cannot protect {address}: the CAN transport has no message signing "
                    "(its frames carry no authentication); use MAVLink links to sign, or drop --signing-key"
                )
        if not args.signing_key.is_file():
            raise ConfigError(f"--signing-key {args.signing_key}: no such file")
    if args.max_ticks is not None and args.max_ticks < 1:
        raise ConfigError(f"--max-ticks must be >= 1; got {args.max_ticks}")
    return firmware, neighbour


def _open(address: str, robot_id: int, role: str, signing_key: Path | None) -> Any:
    from runtime.links import open_link

    options: dict[str, Any] = {"robot_id": robot_id, "role": role}
    if signing_key is not None:
        options["signing_key_file"] = signing_key
    return open_link(address, **options)


@command(PROG)
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args)

    from runtime.loop import RobotRuntime, RuntimeConfig
    from runtime.policy import load_policy_for

    links: list[Any] = []
    log_file: TextIO | None = None
    try:
        firmware_address, neighbour_address = _resolve_links(args)
        config = RuntimeConfig(robot_id=args.robot_id, lockstep=args.lockstep,
                               lockstep_timeout_s=args.lockstep_timeout, max_ticks=args.max_ticks,
                               guard=parse_guard(args.guard))
        # the model first: a refused model must not leave a port bound, even briefly
        policy = load_policy_for(args.task or ("dispersion" if args.model is None else None), args.model, config.contract)
        links.append(_open(firmware_address, args.robot_id, "runtime", args.signing_key))
        if neighbour_address is not None:
            links.append(_open(neighbour_address, args.robot_id, "neighbour", args.signing_key))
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
            log_file.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

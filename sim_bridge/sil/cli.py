"""``swarm-sim`` (the bridge alone) and ``swarm-sil`` (the bridge plus one runtime process per robot).

Bad input (an unknown task, a robot count the task cannot use, a link the machine lacks,
a port in use, a model built for another contract, unsigned links on addresses other
machines reach without ``--insecure``, ...) is one line on stderr and exit code 2, before
any process starts or any port stays bound.  ``swarm-sil`` gives its own processes
``--insecure`` when it has no key (they are its own SIL layout) and warns once when that
layout reaches beyond this machine (a LAN CAN group or a neighbour link the user named; every
default stays on it).  A run that fails after it
started (a crashed process, the wall-clock limit) exits 1; Ctrl-C / SIGTERM stop every
process and exit 130 / 143.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from runtime.cli_args import (
    SIGNING_KEY_OPTION, add_signing_key_option, command, command_parser, fail, non_negative_float, non_negative_int,
    positive_float, positive_int, setup_logging,
)
from runtime.errors import ConfigError, SwarmError
from runtime.guard import GUARD_CHOICES
from runtime.protocol import SIL_HOST, SIL_PORT_BASE
from sim_bridge.sil.fitl.physics_port import DEFAULT_PHYSICS_PORT

__all__ = ["sim_main", "sil_main"]

log = logging.getLogger("sim_bridge.sil.cli")

_SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _robot_at_tick(text: str) -> tuple[int, int]:
    robot, sep, tick = text.partition("@")
    if not sep or not robot.strip().isdigit() or not tick.strip().isdigit():
        raise argparse.ArgumentTypeError(f"expected ROBOT@TICK (e.g. 3@20), got {text!r}")
    return int(robot), int(tick)


def _episode_options(p: argparse.ArgumentParser, *, required: bool) -> None:
    """The episode and link options swarm-sim and swarm-sil share (swarm-sil has defaults for a demo)."""
    if required:
        p.add_argument("--task", required=True, help="dispersion, square_lattice, aggregation or chain")
        p.add_argument("--robots", type=positive_int, required=True, metavar="N", help="swarm size")
    else:
        p.add_argument("--task", default="dispersion", help="dispersion (default), square_lattice, aggregation or chain")
        p.add_argument("--robots", type=positive_int, default=7, metavar="N", help="swarm size (default 7)")
    p.add_argument("--no-settle-stop", action="store_true",
                   help="run all K steps instead of ending when the swarm settles (the evaluation rule)")
    p.add_argument("--cut-link", type=_robot_at_tick, action="append", default=[], metavar="ROBOT@TICK",
                   help="fault injection: the robot's firmware link carries nothing from that tick on")
    add_signing_key_option(p, "the swarm key for every link (swarm-keygen makes one): MAVLink 2 signing or CAN "
                              "authentication; refuse unsigned, forged, replayed frames", dest="signing_key_file")
    p.add_argument("--link", default="mavlink", metavar="LINK",
                   help="mavlink (UDP on 127.0.0.1, default), can (one udp_multicast bus per robot on an IPv6 "
                        "interface-local group: this machine only) or a CAN address template with {id}, e.g. "
                        "can:socketcan:vcan{id} or a LAN group can:udp_multicast:239.74.163.2:432{id:02d}")
    p.add_argument("--port-base", type=int, default=None, metavar="P",
                   help="robot k's firmware link uses port P + k (default: mavlink %d, can %d); "
                        "two runs on one machine need different bases" % (SIL_PORT_BASE["mavlink"], SIL_PORT_BASE["can"]))
    p.add_argument("--faults", default="none", metavar="PROFILE", help="none, mild, harsh or a .toml path (default none)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="run seed: the episode is test 0 of swarm-eval --seed S")
    p.add_argument("--steps", type=positive_int, default=200, metavar="K", help="step limit of the episode (default 200)")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="record every robot's firmware link for swarm-replay, one file per robot: FILE's name with "
                        ".robotN before its suffix (.tlog MAVLink; .asc, .blf, .log, .csv CAN); docs/record_replay.md")
    p.add_argument("--listen", default=None, metavar="HOST",
                   help="--link mavlink: the bridge's robot links listen on this address of this machine (default "
                        "%s; 0.0.0.0: every interface, for runtimes on other machines; unsigned, it needs --insecure)"
                        % SIL_HOST)
    p.add_argument("--gcs", action="append", default=[], metavar="ADDR",
                   help="ground-station feed: every robot as a MAVLink vehicle on ADDR, e.g. "
                        "mavlink:udpout:127.0.0.1:14550 or mavlink:tcpin:0.0.0.0:5760 (repeatable; docs/protocol_mavlink.md)")
    p.add_argument("--origin", default=None, metavar="LAT,LON",
                   help="with --gcs: where the world frame's origin lies (degrees), so GLOBAL_POSITION_INT puts the "
                        "robots on the ground station's map (flat earth around it)")


def _ground_station(args: argparse.Namespace) -> tuple[list[str], Any]:
    """The checked ``--gcs`` addresses and ``--origin`` (a GeoOrigin or None); ConfigError (one line) if refused."""
    from runtime.links.mavlink_geo import parse_origin
    from sim_bridge.sil.views.ground_station import check_gcs_address

    addresses = [check_gcs_address(a) for a in args.gcs]
    origin = parse_origin(args.origin) if args.origin is not None else None
    if origin is not None and not addresses:
        raise ConfigError("--origin places the robots on a ground station's map: it needs --gcs ADDR, "
                          "the feed that carries their GLOBAL_POSITION_INT")
    return addresses, origin


def _common(p: argparse.ArgumentParser) -> None:
    _episode_options(p, required=True)
    p.add_argument("--answer-timeout-s", type=positive_float, default=2.0, metavar="S",
                   help="lockstep: wait this long for each robot's answers before it holds still (default 2)")
    p.add_argument("--join-timeout-s", type=non_negative_float, default=None, metavar="S",
                   help="wait this long before tick 0 for every robot to be heard (swarm-sim 60, swarm-sil 120)")


def _glossary(prog: str) -> str:
    """The terms and figures of swarm-sim's tick lines or swarm-sil's report, for --help."""
    from sim_bridge.sil.glossary import sil_epilog, sim_epilog

    return sim_epilog() if prog == "sim" else sil_epilog()


# ---- swarm-sim ---------------------------------------------------------------------------------
def _sim_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "swarm-sim",
        "Run the twin and the firmware side of every robot's link (the SIL bridge); "
        "start one swarm-runtime per robot against it (or use swarm-sil, which does both).",
        quiet_help="warnings and errors only, no line per tick", epilog=_glossary("sim"),
    )
    _common(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help="step when every robot has answered (deterministic)")
    mode.add_argument("--realtime", action="store_true", help="step every tau of wall time (default)")
    p.add_argument("--insecure", action="store_true",
                   help="allow unsigned links on addresses other machines can reach (loud warning)")
    p.add_argument("--json", type=Path, default=Path("swarm-sim-summary.json"), metavar="FILE",
                   help="JSON summary (default swarm-sim-summary.json)")
    p.add_argument("--tick-log", type=Path, metavar="FILE", help="JSON lines: ready, one per tick, end (for supervisors)")
    p.add_argument("--no-relay", action="store_true",
                   help="the runtimes have a neighbour link of their own: relay nothing (real time only)")
    p.add_argument("--firmware", choices=("emulated", "external"), default="emulated",
                   help="emulated (default): the bridge plays every robot's firmware; external: firmware processes "
                        "(the C firmware's swarm-fw-standin --physics) get their robots' physics, and on MAVLink the "
                        "radio, from the twin over the physics port and talk to the runtimes themselves (real time)")
    p.add_argument("--physics-port", type=int, default=None, metavar="P",
                   help="--firmware external: the physics port on %s (default %d)" % (SIL_HOST, DEFAULT_PHYSICS_PORT))
    from sim_bridge.sil.views import add_view_options

    add_view_options(p, animation=False)
    return p


def _firmware_side(args: argparse.Namespace) -> Any:
    """The bridge's firmware side (``sim_bridge.sil.bridge.FirmwareSide``), chosen here once."""
    if args.firmware == "external":  # firmware in the loop: the twin's physics (and radio) on the physics port
        from sim_bridge.sil.fitl.side import PhysicsPortSide

        return PhysicsPortSide(DEFAULT_PHYSICS_PORT if args.physics_port is None else args.physics_port)
    from sim_bridge.sil.emulated import EmulatedSide

    return EmulatedSide()


@command("swarm-sim")
def sim_main(argv: list[str] | None = None) -> int:
    prog = "swarm-sim"
    args = _sim_parser().parse_args(argv)
    setup_logging(args)
    from runtime.files import check_output_path
    from runtime.links.locality import require_signing
    from runtime.keys import load_signing_key
    from sim_bridge.sil.bridge import Bridge
    from sim_bridge.sil.config import BridgeConfig
    from sim_bridge.sil.summary import TickReport, write_summary
    from sim_bridge.sil.views import attach_views, check_view_options

    tick_file = None
    live_url = None
    try:
        check_output_path(args.json)
        if args.record is not None:
            from runtime.recording import check_recording_path

            check_recording_path(args.record)
        check_view_options(live_view=args.live_view, mcap=args.mcap)
        gcs_addresses, origin = _ground_station(args)
        key = load_signing_key(None, args.signing_key_file) if args.signing_key_file is not None else None
        config = BridgeConfig(
            task=args.task, n_robots=args.robots, link=args.link, port_base=args.port_base,
            lockstep=args.lockstep, faults=args.faults, seed=args.seed, max_steps=args.steps,
            stop_when_settled=not args.no_settle_stop, answer_timeout_s=args.answer_timeout_s,
            join_timeout_s=60.0 if args.join_timeout_s is None else args.join_timeout_s,
            signing_key=key, cut_links=tuple(args.cut_link), record=args.record, relay=not args.no_relay,
            listen_host=SIL_HOST if args.listen is None else args.listen,
        )
        require_signing([config.plan.bridge_address(k) for k in range(1, config.n_robots + 1)], signed=key is not None,
                        insecure=args.insecure, key_option=SIGNING_KEY_OPTION)
        if args.tick_log is not None:
            try:
                tick_file = open(check_output_path(args.tick_log), "w", buffering=1, encoding="utf-8")
            except OSError as exc:
                raise ConfigError(f"cannot write --tick-log {args.tick_log}: {exc.strerror or exc}") from None
        bridge = Bridge(config, side=_firmware_side(args)).open()
        try:
            live_url = attach_views(bridge.observers, run=config.describe(), live_view=args.live_view, mcap=args.mcap,
                                    gcs=gcs_addresses, origin=origin)
        except BaseException:
            bridge.close()
            raise
    except SwarmError as exc:
        if tick_file is not None:
            tick_file.close()
        return fail(prog, str(exc))

    def emit(entry: dict[str, Any]) -> None:
        if tick_file is not None:
            tick_file.write(json.dumps(entry, separators=(",", ":")) + "\n")

    def on_tick(r: TickReport) -> None:
        emit({"event": "tick", **r.__dict__})
        if not args.quiet:
            print(f"tick {r.tick:5d}  D_T {r.total_discrepancy:10.3f}  D_T/n {r.discrepancy_per_robot:8.3f}  "
                  f"answered {r.answered}/{r.live}  collisions {r.collisions}", flush=True)

    stopped_by: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        stopped_by.append(signum)
        bridge.stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in _SIGNAL_EXIT}
    try:
        emit({"event": "ready", "link": config.plan.describe(), "ports": config.plan.ports(config.n_robots),
              "live_view": live_url})
        if live_url is not None and not args.quiet:
            print(f"swarm-sim: live view at {live_url}", flush=True)
        if not args.quiet:
            print(f"swarm-sim: {config.task}, {config.n_robots} robots, {config.plan.describe()}, "
                  f"{'lockstep' if config.lockstep else 'real time'}, faults {bridge.fault_profile.name}; waiting for robots",
                  flush=True)
        summary = bridge.run(on_tick)
        write_summary(args.json, summary)
        bridge.observers.finish(summary)
        bridge.observers.close()  # the recording's summary section; a failed write exits 1
        if args.mcap is not None:
            print(f"swarm-sim: recording {args.mcap}", flush=True)
        emit({"event": "end", "end_reason": summary["end_reason"], "steps": summary["steps"]})
        print(
            f"swarm-sim: {summary['end_reason']} after {summary['steps']} ticks; D_T/n "
            f"{summary['initial_discrepancy_per_robot']:.3f} -> {summary['final_discrepancy_per_robot']:.3f}, "
            f"collisions {summary['collisions']}, {summary['ticks_per_s']:.1f} ticks/s; summary {args.json}",
            flush=True,
        )
    except SwarmError as exc:
        return fail(prog, str(exc), 1)
    finally:
        bridge.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if tick_file is not None:
            tick_file.close()
    return _SIGNAL_EXIT[stopped_by[0]] if stopped_by else 0


# ---- swarm-sil ---------------------------------------------------------------------------------
def _sil_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "swarm-sil",
        "Software in the loop: the bridge and one swarm-runtime process per robot on this "
        "machine, real sockets; prints the episode's figures and writes the trajectory figure.",
        quiet_help="warnings and errors only (the default here; -v shows progress)", epilog=_glossary("sil"),
    )
    _episode_options(p, required=False)
    p.add_argument("--model", default=None, metavar="FILE.onnx|DIR|rule:TASK",
                   help="ONNX policy, C export folder (swarm-export --target c99) or a rule policy such as "
                        "rule:dispersion (default: the shipped one for --task)")
    p.add_argument("--guard", default="on", choices=GUARD_CHOICES,
                   help="the runtimes' safety guard (default on, as on robots); fallback: the task's rule drives "
                        "instead of a stop while the guard's condition holds")
    p.add_argument("--lockstep", action="store_true", help="deterministic: the twin steps when every robot answered "
                                                          "(default: real time, tau = 0.2 s)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the report (per tick trajectory included) as JSON")
    p.add_argument("--figure", type=Path, metavar="FILE.png", help="write the top-view trajectory figure")
    p.add_argument("--kill", type=_robot_at_tick, action="append", default=[], metavar="ROBOT@TICK",
                   help="fault injection: SIGKILL the robot's runtime at that tick")
    p.add_argument("--restart", type=_robot_at_tick, action="append", default=[], metavar="ROBOT@TICK",
                   help="fault injection: start the robot's runtime again at that tick")
    p.add_argument("--neighbour-link", metavar="ADDR", default=None,
                   help="runtimes broadcast neighbour states on this shared link (e.g. "
                        "mavlink:mcast:[ff11::239:0:0:0]:14550, this machine only) "
                        "instead of through the bridge's radio; real time, no message faults")
    p.add_argument("--insecure", action="store_true",
                   help="allow the bridge's unsigned links on an address other machines can reach (--listen; loud warning)")
    p.add_argument("--firmware", choices=("emulated", "c"), default="emulated",
                   help="emulated (default): the bridge plays every robot's firmware; c: the reference C firmware "
                        "runs for each robot (built from firmware/ with the host C compiler), the twin keeps the "
                        "physics and the radio (real time; on CAN the runtimes get a neighbour link of their own)")
    p.add_argument("--timeout-s", type=positive_float, default=None, metavar="S", help="wall-clock limit of the whole run")
    p.add_argument("--logs", type=Path, default=None, metavar="DIR", help="keep every process's logs in DIR")
    from sim_bridge.sil.views import add_view_options

    add_view_options(p, animation=True)
    return p


@command("swarm-sil")
def sil_main(argv: list[str] | None = None) -> int:
    prog = "swarm-sil"
    args = _sil_parser().parse_args(argv)
    setup_logging(args, default=logging.WARNING)
    from runtime.links.locality import non_local_addresses, require_signing
    from sim_bridge.sil.launcher import SilConfig, SilError, SilRun, run_sil
    from sim_bridge.sil.report import format_report
    from sim_bridge.sil.views import check_view_options, write_run_animation

    try:
        live_view = check_view_options(live_view=args.live_view, mcap=args.mcap, animation=args.animation,
                                       pick_port=True)
        config = SilConfig(
            task=args.task, n_robots=args.robots, link=args.link, faults=args.faults, steps=args.steps,
            seed=args.seed, lockstep=args.lockstep, model=args.model, port_base=args.port_base,
            signing_key_file=args.signing_key_file, kill=tuple(args.kill), restart=tuple(args.restart),
            cut_links=tuple(args.cut_link), stop_when_settled=not args.no_settle_stop, timeout_s=args.timeout_s,
            record=args.record,
            work_dir=args.logs, keep_logs=args.logs is not None, neighbour_link=args.neighbour_link,
            guard=args.guard, live_view=live_view, mcap=args.mcap,
            listen_host=SIL_HOST if args.listen is None else args.listen, gcs=tuple(_ground_station(args)[0]),
            origin=args.origin, firmware=args.firmware,
        )
        if args.listen is not None:  # the bridge's own links: the same opt-in swarm-sim asks for
            listening = config.plan
            require_signing([listening.bridge_address(k) for k in range(1, config.n_robots + 1)],
                            signed=config.signing_key_file is not None, insecure=args.insecure,
                            key_option=SIGNING_KEY_OPTION)
    except SwarmError as exc:
        return fail(prog, str(exc))
    try:
        plan = config.plan
        exposed = non_local_addresses([*(plan.runtime_address(k) for k in range(1, config.n_robots + 1)),
                                       config.neighbour_link])
    except SwarmError:
        exposed = []  # the preflight refuses this configuration with its own message
    unsigned_exposed = exposed if config.signing_key_file is None else []  # warned at the first tick, once

    stopped_by: list[int] = []
    runs: list[SilRun] = []

    def hook(run: SilRun) -> None:
        runs.append(run)

    def on_signal(signum: int, frame: Any) -> None:
        stopped_by.append(signum)
        if not runs:
            raise KeyboardInterrupt  # nothing started yet
        runs[0].interrupt()  # the run stops its processes, then raises KeyboardInterrupt

    def on_tick(line: dict[str, Any]) -> None:
        if unsigned_exposed:  # after the preflight: a refused run prints its one line and nothing else
            log.warning("INSECURE: this SIL run's links %s reach other machines and are not signed "
                        "(give %s to sign them)", ", ".join(unsigned_exposed), SIGNING_KEY_OPTION)
            unsigned_exposed.clear()
        if args.verbose:
            print(f"tick {line['tick']:5d}  D_T/n {line['discrepancy_per_robot']:8.3f}  answered {line['answered']}/{line['live']}",
                  flush=True)

    previous = {sig: signal.signal(sig, on_signal) for sig in _SIGNAL_EXIT}
    if live_view is not None:
        print(f"{prog}: live view at http://{live_view}/", flush=True)
    try:
        report = run_sil(config, json_path=args.json, figure_path=args.figure, on_tick=on_tick, run_hook=hook)
    except KeyboardInterrupt as exc:
        signum = stopped_by[0] if stopped_by else signal.SIGINT
        partial = getattr(exc, "report", None)  # SilInterrupted: what the bridge summarised of the ticks run
        if partial is not None:
            print(f"PARTIAL: interrupted at tick {runs[0].tick if runs else '?'}; the report covers the ticks run",
                  flush=True)
            print(format_report(partial), flush=True)
            if args.json is not None:
                print(f"  report: {args.json} (partial)")
        print(f"{prog}: interrupted; every process was stopped", file=sys.stderr)
        return _SIGNAL_EXIT.get(signum, 130)
    except SilError as exc:
        return fail(prog, str(exc), 1)
    except SwarmError as exc:
        return fail(prog, str(exc))
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(format_report(report), flush=True)
    if args.record is not None:
        from runtime.recording import robot_recording_path

        print(f"  recordings: {robot_recording_path(args.record, 1)} .. robot{config.n_robots}")
    if args.json is not None:
        print(f"  report: {args.json}")
    if args.mcap is not None:
        print(f"  recording: {args.mcap}")
    if args.animation is not None:
        try:
            print(f"  animation: {write_run_animation(report.summary, args.animation)}")
        except SwarmError as exc:
            return fail(prog, str(exc), 1)
    if report.crashed:
        return 1
    return 0


if __name__ == "__main__":  # ``python -m sim_bridge.sil.cli`` is swarm-sim (what swarm-sil starts)
    raise SystemExit(sim_main())

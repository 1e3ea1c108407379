"""``swarm-sil --firmware c``: every robot's firmware is the reference C firmware, in the loop.

The launcher (:class:`sim_bridge.sil.launcher.SilRun`) then starts, per robot, the C firmware's
stand-in robot process (``swarm-fw-standin``, built from ``firmware/`` on first use; see
:mod:`sim_bridge.sil.firmware_build`) beside the runtime, and the bridge as
``swarm-sim --firmware external`` (:mod:`sim_bridge.sil.external_firmware`):

* robot k's runtime talks to its C firmware on the SIL layout's firmware link (MAVLink: the
  firmware listens on ``127.0.0.1:port_base + k`` where the emulating bridge would; CAN: the
  robot's bus), signed with the run's key when there is one;
* the C firmware gets its robot's sensing from the twin and gives it its wheel speeds over the
  physics port, which is ``127.0.0.1:port_base`` (the layout's base port, which no robot uses);
* the runtimes hear each other on a neighbour link of their own (an IPv4 multicast group on a
  free port unless ``neighbour_link`` names one): the bridge is on no robot's link.

Real time only, and no message faults (the bridge's radio is not in the loop); robot failures
and ``cut_links`` reach the firmware as physics-port flags.  :func:`merge_firmware_counters`
puts each C firmware's own link counters (from its log) into the bridge summary's robots.
"""

from __future__ import annotations

import dataclasses
import json
import random
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.errors import ConfigError

if TYPE_CHECKING:
    from sim_bridge.sil.launcher import SilConfig, SilRun

__all__ = ["FIRMWARE_CHOICES", "prepare", "bridge_arguments", "start_firmware", "merge_firmware_counters"]

#: ``swarm-sil --firmware``: the bridge's Python emulation, or the reference C firmware
FIRMWARE_CHOICES = ("emulated", "c")
#: the neighbour group the runtimes of a C-firmware run share (administratively scoped, TTL 1)
_NEIGHBOUR_GROUP = "239.255.74.{}"


def prepare(config: "SilConfig") -> "SilConfig":
    """``config`` ready for C firmware: real time, a neighbour link; a one-line ConfigError otherwise."""
    if config.firmware not in FIRMWARE_CHOICES:
        raise ConfigError(f"unknown firmware {config.firmware!r}; valid: {', '.join(FIRMWARE_CHOICES)}")
    if config.firmware != "c":
        return config
    if config.lockstep:
        raise ConfigError("--firmware c runs in real time: the C firmware keeps its own clock (drop --lockstep)")
    if config.link not in ("mavlink", "can"):
        raise ConfigError(f"--firmware c runs on --link mavlink or can (the stand-in robot's links); got {config.link}")
    if any(value for value in (config.record, config.live_view, config.mcap, config.gcs)):
        raise ConfigError("--record, --live-view, --mcap and --gcs watch the links the bridge plays; with "
                          "--firmware c it plays none")
    if config.neighbour_link is None:
        from sim_bridge.sil.launcher import free_port_base

        group = _NEIGHBOUR_GROUP.format(random.randint(1, 254))
        config = dataclasses.replace(config, neighbour_link=f"mavlink:mcast:{group}:{free_port_base(1) + 1}")
    return config


def physics_port(run: "SilRun") -> int:
    assert run._checked is not None and run._checked.plan.port_base is not None
    return run._checked.plan.port_base


def bridge_arguments(run: "SilRun") -> list[str]:
    """What ``swarm-sim`` gets beyond the usual: external firmware on the run's physics port."""
    if run.config.firmware != "c":
        return []
    return ["--firmware", "external", "--physics-port", str(physics_port(run))]


def start_firmware(run: "SilRun") -> None:
    """Build the C firmware (cached) and start one stand-in robot per robot, after the bridge is ready."""
    if run.config.firmware != "c":
        return
    from sim_bridge.sil.firmware_build import STANDIN, build

    checked = run._checked
    assert checked is not None and run.work_dir is not None
    program = build(STANDIN)
    for robot_id in range(1, run.config.n_robots + 1):
        argv = [str(program), "--robot-id", str(robot_id), "--link", checked.plan.bridge_address(robot_id),
                "--physics", f"127.0.0.1:{physics_port(run)}", "--log", str(run.work_dir / f"firmware{robot_id}.jsonl")]
        if run.config.signing_key_file is not None:
            argv += ["--key-file", str(run.config.signing_key_file)]
        run._children.spawn(f"firmware {robot_id}", robot_id, argv, run.work_dir / f"firmware{robot_id}.out")


def merge_firmware_counters(summary: dict[str, Any], work_dir: Path, n_robots: int) -> None:
    """Each robot's ``link`` in the bridge summary: its C firmware's own counters (the last line of its log)."""
    if summary.get("firmware") != "external":
        return
    for robot in summary.get("robots", []):
        path = work_dir / f"firmware{robot['robot_id']}.jsonl"
        last: dict[str, Any] = {}
        try:
            for line in path.read_text().splitlines():
                if '"counters"' in line:
                    last = json.loads(line)
        except (OSError, ValueError):
            continue
        c = last.get("counters", {})
        robot["firmware_counters"] = c
        robot["final_status"] = last.get("status", robot.get("final_status"))
        robot["link"] = {
            "sent": c.get("frames_sent", 0) + c.get("heartbeats_sent", 0),
            "received": c.get("commands", 0) + c.get("heartbeats_heard", 0) + c.get("ignored", 0),
            "dropped": c.get("dropped", 0), "malformed": c.get("malformed", 0), "rejected": c.get("rejected", 0),
        }

"""``swarm-sil --firmware c``: every robot's firmware is the reference C firmware, in the loop.

:class:`CFirmware` is the launcher's (:class:`sim_bridge.sil.launcher.SilRun`) firmware choice
for it: per robot, the C firmware's stand-in robot process (``swarm-fw-standin``, built from
``firmware/`` on first use; see :mod:`sim_bridge.sil.fitl.firmware_build`) beside the runtime,
and the bridge as ``swarm-sim --firmware external`` (:class:`sim_bridge.sil.fitl.side.PhysicsPortSide`):

* robot k's runtime talks to its C firmware on the SIL layout's firmware link (MAVLink: the
  firmware listens on ``host:port_base + k`` where the emulating bridge would; CAN: the
  robot's bus), signed with the run's key when there is one;
* the C firmware gets its robot's sensing from the twin and gives it its wheel speeds over the
  physics port, which is ``127.0.0.1:port_base`` (the layout's base port, which no robot uses);
* the radio: on MAVLink the twin's, through the physics port (the firmware hands over what its
  runtime broadcasts and sends on what the radio delivers), so the fault profile's message
  faults apply as with the emulated firmware; on CAN the runtimes hear each other on a neighbour
  link of their own (an interface-local IPv6 group of the run's own on a free port, which never
  leaves this machine, unless ``neighbour_link`` names one);
* the views (``--live-view``, ``--mcap``, ``--gcs``) are the bridge's, as with the emulated
  firmware; ``--record`` records each robot's link at its runtime (the bridge is on none).

Real time only; robot failures and ``cut_links`` reach the firmware as physics-port flags.
:meth:`CFirmware.merge_counters` puts each C firmware's own link counters (from its log) into
the bridge summary's robots.
"""

from __future__ import annotations

import dataclasses
import json
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

from runtime.cli_args import SIGNING_KEY_OPTION
from runtime.errors import ConfigError
from runtime.protocol import SIL_HOST, interface_local_group, sil_radio_address
from sim_bridge.sil.config import LinkPlan, SilConfig, free_port_base

__all__ = ["CFirmware", "standin_argv"]



class CFirmware:
    """The launcher's firmware choice ``c`` (see the module docstring); ``test_commands``: the
    firmware obeys the bring-up test commands (pause frames, reboot; the HIL suite's)."""

    name = "c"

    def __init__(self, test_commands: bool = False) -> None:
        self.test_commands = test_commands

    def prepare(self, config: SilConfig) -> SilConfig:
        """``config`` ready for C firmware: real time, a neighbour link on CAN; a one-line ConfigError otherwise."""
        if config.lockstep:
            raise ConfigError("--firmware c runs in real time: the C firmware keeps its own clock (drop --lockstep)")
        if config.link not in ("mavlink", "can"):
            raise ConfigError(f"--firmware c runs on --link mavlink or can (the stand-in robot's links); "
                              f"got {config.link}")
        if config.neighbour_link is None and config.link != "mavlink":
            group = interface_local_group(random.getrandbits(32))  # a radio of the run's own, on this machine
            config = dataclasses.replace(config, neighbour_link=sil_radio_address(free_port_base(1) + 1, group))
        return config

    def bridge_argv(self, config: SilConfig, plan: LinkPlan) -> list[str]:
        """The bridge keeps the physics only, on the layout's base port."""
        assert plan.port_base is not None
        return ["--firmware", "external", "--physics-port", str(plan.port_base)]

    def runtime_argv(self, config: SilConfig, robot_id: int, suffix: str) -> list[str]:
        """``--record``: each runtime records its robot's link (``sil.tlog`` -> ``sil.robot3.tlog``)."""
        if config.record is None:
            return []
        from runtime.recording import robot_recording_path

        path = robot_recording_path(Path(config.record).resolve(), robot_id)
        return ["--record", str(path.with_name(f"{path.stem}{suffix}{path.suffix}"))]

    def start(self, spawn: Callable[..., Any], config: SilConfig, plan: LinkPlan, work_dir: Path) -> None:
        """Build the C firmware (cached) and start one stand-in robot per robot, after the bridge is ready."""
        from sim_bridge.sil.fitl.firmware_build import STANDIN, build

        program = build(STANDIN)
        assert plan.port_base is not None
        for robot_id in range(1, config.n_robots + 1):
            argv = standin_argv(program, robot_id, plan.bridge_address(robot_id), plan.port_base, work_dir,
                                config.signing_key_file)
            argv += ["--test-commands"] if self.test_commands else []
            spawn(f"firmware {robot_id}", robot_id, argv, work_dir / f"firmware{robot_id}.out")

    def merge_counters(self, summary: dict[str, Any], work_dir: Path) -> None:
        """Each robot's ``link`` in the bridge summary: its C firmware's own counters (the last line of its log)."""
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


def standin_argv(program: Path, robot_id: int, link: str, physics_port: int, work_dir: Path,
                 key_file: Path | None) -> list[str]:
    """``swarm-fw-standin`` for robot ``robot_id`` on ``link``, its physics on the port, its log in ``work_dir``."""
    argv = [str(program), "--robot-id", str(robot_id), "--link", link, "--physics", f"{SIL_HOST}:{physics_port}",
            "--log", str(work_dir / f"firmware{robot_id}.jsonl")]
    return argv + ([SIGNING_KEY_OPTION, str(key_file)] if key_file is not None else [])

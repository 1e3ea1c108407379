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
  link of their own (an IPv4 multicast group on a free port unless ``neighbour_link`` names one);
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
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError
from runtime.protocol import SIL_HOST
from sim_bridge.sil.config import LinkPlan, SilConfig, free_port_base
from sim_bridge.sil.processes import ChildProcesses

__all__ = ["CFirmware", "StandinSwarm"]

#: the neighbour group the runtimes of a C-firmware run share (administratively scoped, TTL 1)
_NEIGHBOUR_GROUP = "239.255.74.{}"


class CFirmware:
    """The launcher's firmware choice ``c`` (see the module docstring)."""

    name = "c"

    def prepare(self, config: SilConfig) -> SilConfig:
        """``config`` ready for C firmware: real time, a neighbour link on CAN; a one-line ConfigError otherwise."""
        if config.lockstep:
            raise ConfigError("--firmware c runs in real time: the C firmware keeps its own clock (drop --lockstep)")
        if config.link not in ("mavlink", "can"):
            raise ConfigError(f"--firmware c runs on --link mavlink or can (the stand-in robot's links); "
                              f"got {config.link}")
        if config.neighbour_link is None and config.link != "mavlink":
            group = _NEIGHBOUR_GROUP.format(random.randint(1, 254))
            config = dataclasses.replace(config, neighbour_link=f"mavlink:mcast:{group}:{free_port_base(1) + 1}")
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
    return argv + (["--key-file", str(key_file)] if key_file is not None else [])


# ---- C firmware robots to test against: swarm-fw-standin driven by a real-time twin --------------
class StandinSwarm:
    """``n_robots`` C firmware robots driven by the twin, waiting for runtimes (or the HIL suite) to talk to them.

    The bridge (``swarm-sim --firmware external``, real time, the episode as long as
    ``steps``) keeps the physics; robot k's firmware listens on
    ``mavlink:udpin:127.0.0.1:{port_base + k}`` (:attr:`firmware_link`, a template with ``{id}``
    for ``--firmware-link``).  ``test_commands``: the firmware obeys the bring-up test commands
    (pause frames, reboot).  ``env``: the children's environment (default: this process's).
    A context manager; :meth:`stop` ends every process (:class:`~sim_bridge.sil.processes.ChildProcesses`).
    """

    def __init__(self, work_dir: Path, n_robots: int = 2, *, port_base: int | None = None,
                 key_file: Path | None = None, test_commands: bool = True, steps: int = 20000,
                 task: str = "dispersion", env: dict[str, str] | None = None) -> None:
        if port_base is None:
            port_base = free_port_base(n_robots, step=100, first=0)  # the physics port is the base
        if port_base % 100 or n_robots > 99:
            raise ConfigError("the port base must be a multiple of 100 (robot k listens on port base + k)")
        self.work_dir, self.n_robots, self.port_base = work_dir, n_robots, port_base
        self.key_file, self.test_commands, self.steps, self.task = key_file, test_commands, steps, task
        self._children = ChildProcesses(f"standin-{port_base}", env)

    @property
    def firmware_link(self) -> str:
        """The runtime side of robot ``{id}``'s link (a ``--firmware-link`` template)."""
        return f"mavlink:udpout:{SIL_HOST}:{self.port_base // 100}{{id:02d}}"

    def __enter__(self) -> "StandinSwarm":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, ready_timeout_s: float = 60.0) -> None:
        from sim_bridge.sil.fitl.firmware_build import STANDIN, build

        program = build(STANDIN)
        ticks, work = self.work_dir / "bridge-ticks.jsonl", self.work_dir
        bridge = self._children.spawn("bridge", None, [
            sys.executable, "-m", "sim_bridge.sil.cli", "--task", self.task, "--robots", str(self.n_robots),
            "--port-base", str(self.port_base), "--realtime", "--steps", str(self.steps), "--no-settle-stop",
            "--join-timeout-s", "0", "--firmware", "external", "--physics-port", str(self.port_base),
            "--json", str(work / "bridge.json"), "--tick-log", str(ticks), "--quiet"], work / "bridge.out")
        try:
            deadline = time.monotonic() + ready_timeout_s
            while not (ticks.exists() and '"ready"' in ticks.read_text()):
                if not bridge.running or time.monotonic() > deadline:
                    raise ConfigError(f"the bridge did not start: {(work / 'bridge.out').read_text()[-500:]}")
                time.sleep(0.05)
            for k in range(1, self.n_robots + 1):
                argv = standin_argv(program, k, f"mavlink:udpin:{SIL_HOST}:{self.port_base + k}", self.port_base,
                                    work, self.key_file)
                argv += ["--test-commands"] if self.test_commands else []
                self._children.spawn(f"firmware {k}", k, argv, work / f"firmware{k}.out")
            for k in range(1, self.n_robots + 1):
                log = work / f"firmware{k}.jsonl"
                while not (log.exists() and '"start"' in log.read_text()):
                    if time.monotonic() > deadline:
                        raise ConfigError(f"firmware {k} did not start: {(work / f'firmware{k}.out').read_text()[-500:]}")
                    time.sleep(0.05)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        self._children.stop_all()
        self._children.children = []


# ---- python -m sim_bridge.sil.fitl.c_firmware: C firmware robots for a HIL run by hand -------------------
def main(argv: list[str] | None = None) -> int:
    """Start C firmware robots driven by the twin and wait; print the ``--firmware-link`` to test them with."""
    import signal
    import tempfile

    from runtime.cli_args import command_parser, fail, setup_logging
    from runtime.errors import SwarmError

    prog = "python -m sim_bridge.sil.fitl.c_firmware"
    p = command_parser(prog, "Robots running the reference C firmware, their physics the twin's, until Ctrl-C: "
                             "a stand-in for a lab's robots (pytest hil_tests --firmware-link ...).")
    p.add_argument("--robots", type=int, default=2, metavar="N", help="how many (robot ids 1..N; default 2)")
    p.add_argument("--port-base", type=int, default=None, metavar="P",
                   help="a multiple of 100: robot k listens on 127.0.0.1:P+k, the physics port is P (default: free)")
    p.add_argument("--signing-key-file", type=Path, default=None, metavar="FILE", help="the swarm key: sign the links")
    p.add_argument("--no-test-commands", action="store_true", help="the firmware ignores the bring-up test commands")
    p.add_argument("--logs", type=Path, default=None, metavar="DIR", help="keep the processes' logs in DIR")
    args = p.parse_args(argv)
    setup_logging(args)
    work = args.logs if args.logs is not None else Path(tempfile.mkdtemp(prefix="swarm-c-firmware-"))
    work.mkdir(parents=True, exist_ok=True)
    stopping: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, frame: stopping.append(signum))
    try:
        swarm = StandinSwarm(work, args.robots, port_base=args.port_base, key_file=args.signing_key_file,
                             test_commands=not args.no_test_commands)
        swarm.start()
    except SwarmError as exc:
        return fail(prog, str(exc))
    ids = ",".join(str(k) for k in range(1, args.robots + 1))
    key = f" --signing-key-file {args.signing_key_file}" if args.signing_key_file else ""
    tests = "" if args.no_test_commands else " --firmware-test-commands"
    print(f"{args.robots} C firmware robots running (logs {work}); test them with:\n"
          f"  pytest hil_tests --firmware-link '{swarm.firmware_link}' --robot-ids {ids}{key}{tests}", flush=True)
    try:
        while not stopping:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        swarm.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

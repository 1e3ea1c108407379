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
* the radio: on MAVLink the twin's, through the physics port (the firmware hands over what its
  runtime broadcasts and sends on what the radio delivers), so the fault profile's message
  faults apply as with the emulated firmware; on CAN the runtimes hear each other on a neighbour
  link of their own (an IPv4 multicast group on a free port unless ``neighbour_link`` names one).

Real time only; robot failures and ``cut_links`` reach the firmware as physics-port flags.  :func:`merge_firmware_counters`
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

__all__ = ["FIRMWARE_CHOICES", "prepare", "bridge_arguments", "start_firmware", "merge_firmware_counters", "StandinSwarm"]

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
    if config.neighbour_link is None and config.link != "mavlink":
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


# ---- C firmware robots to test against: swarm-fw-standin driven by a real-time twin --------------
class StandinSwarm:
    """``n_robots`` C firmware robots driven by the twin, waiting for runtimes (or the HIL suite) to talk to them.

    The bridge (``swarm-sim --firmware external``, real time, the episode as long as
    ``steps``) keeps the physics; robot k's firmware listens on
    ``mavlink:udpin:127.0.0.1:{port_base + k}`` (:attr:`firmware_link`, a template with ``{id}``
    for ``--firmware-link``).  ``test_commands``: the firmware obeys the bring-up test commands
    (pause frames, reboot).  ``env``: the children's environment (default: this process's).
    A context manager; :meth:`stop` ends every process.
    """

    def __init__(self, work_dir: Path, n_robots: int = 2, *, port_base: int | None = None,
                 key_file: Path | None = None, test_commands: bool = True, steps: int = 20000,
                 task: str = "dispersion", env: dict[str, str] | None = None) -> None:
        if port_base is None:
            port_base = _free_port_base_of_hundreds(n_robots)
        if port_base % 100 or n_robots > 99:
            raise ConfigError("the port base must be a multiple of 100 (robot k listens on port base + k)")
        self.work_dir, self.n_robots, self.port_base = work_dir, n_robots, port_base
        self.key_file, self.test_commands, self.steps, self.task = key_file, test_commands, steps, task
        self.env = env
        self._procs: list[Any] = []

    @property
    def firmware_link(self) -> str:
        """The runtime side of robot ``{id}``'s link (a ``--firmware-link`` template)."""
        return f"mavlink:udpout:127.0.0.1:{self.port_base // 100}{{id:02d}}"

    def __enter__(self) -> "StandinSwarm":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spawn(self, argv: list[str], name: str) -> Any:
        import subprocess

        with open(self.work_dir / f"{name}.out", "ab") as out:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, env=self.env)
        self._procs.append(proc)
        return proc

    def start(self, ready_timeout_s: float = 60.0) -> None:
        import sys
        import time

        from sim_bridge.sil.firmware_build import STANDIN, build

        program = build(STANDIN)
        ticks = self.work_dir / "bridge-ticks.jsonl"
        bridge = self._spawn([
            sys.executable, "-m", "sim_bridge.sil.cli", "--task", self.task, "--robots", str(self.n_robots),
            "--port-base", str(self.port_base), "--realtime", "--steps", str(self.steps), "--no-settle-stop",
            "--join-timeout-s", "0", "--firmware", "external", "--physics-port", str(self.port_base),
            "--json", str(self.work_dir / "bridge.json"), "--tick-log", str(ticks), "--quiet"], "bridge")
        try:
            deadline = time.monotonic() + ready_timeout_s
            while not (ticks.exists() and '"ready"' in ticks.read_text()):
                if bridge.poll() is not None or time.monotonic() > deadline:
                    raise ConfigError(f"the bridge did not start: {(self.work_dir / 'bridge.out').read_text()[-500:]}")
                time.sleep(0.05)
            for k in range(1, self.n_robots + 1):
                argv = [str(program), "--robot-id", str(k), "--link", f"mavlink:udpin:127.0.0.1:{self.port_base + k}",
                        "--physics", f"127.0.0.1:{self.port_base}", "--log", str(self.work_dir / f"firmware{k}.jsonl")]
                argv += ["--key-file", str(self.key_file)] if self.key_file is not None else []
                argv += ["--test-commands"] if self.test_commands else []
                self._spawn(argv, f"firmware{k}")
            for k in range(1, self.n_robots + 1):
                log = self.work_dir / f"firmware{k}.jsonl"
                while not (log.exists() and '"start"' in log.read_text()):
                    if time.monotonic() > deadline:
                        raise ConfigError(f"firmware {k} did not start: "
                                          f"{(self.work_dir / f'firmware{k}.out').read_text()[-500:]}")
                    time.sleep(0.05)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        import contextlib
        import os
        import signal
        import subprocess

        for proc in self._procs:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self._procs:
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5.0)
        self._procs = []


def _free_port_base_of_hundreds(n_robots: int) -> int:
    """A multiple of 100 whose ports base .. base + n are free on loopback now."""
    import socket

    for _ in range(200):
        base = random.randrange(200, 600) * 100
        socks = []
        try:
            for port in range(base, base + n_robots + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise ConfigError("no free block of UDP ports found")


# ---- python -m sim_bridge.sil.c_firmware: C firmware robots for a HIL run by hand -------------------
def main(argv: list[str] | None = None) -> int:
    """Start C firmware robots driven by the twin and wait; print the ``--firmware-link`` to test them with."""
    import signal
    import tempfile
    import time

    from runtime.cli_args import command_parser, fail, setup_logging
    from runtime.errors import SwarmError

    prog = "python -m sim_bridge.sil.c_firmware"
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

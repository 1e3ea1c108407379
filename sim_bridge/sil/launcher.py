"""``swarm-sil``: the whole swarm on one machine, as real processes over real sockets.

:class:`SilRun` starts the bridge (``python -m sim_bridge.sil.cli`` = ``swarm-sim``) and one
``swarm-runtime`` process per robot (``python -m runtime.cli``), each robot's runtime on
its own firmware link (MAVLink UDP or a CAN bus of its own), runs one episode, stops
everything and reads the results back into a :class:`sim_bridge.sil.report.SilReport`.

Before any process starts, :func:`preflight` refuses (one-line :class:`SwarmError`):
a robot count the task or the twin cannot use, an unknown task or fault profile, a link
the machine lacks (each robot's bus or port is opened once and closed), a UDP port in
use, a model that does not load or whose contract differs from this runtime's, a
signing key on a link that cannot sign, an output folder that does not exist, a layout
(``--port-base``) another run on this machine holds (:mod:`sim_bridge.sil.layout_claim`).

No orphans (see :mod:`sim_bridge.sil.processes`): every child leads its own process group
and dies with ``swarm-sil``; stopping is SIGTERM (the runtime sends its firmware a stop, the
bridge writes its summary), a grace period, then SIGKILL, and every child is reaped.  An
``atexit`` hook stops runs still open when the interpreter exits.
A crashed runtime does not stop the episode (its robot holds still, as a robot whose
computer died would); it is reported and makes the run fail.  A crashed bridge stops
the run at once.  A wall-clock limit (``timeout_s``) kills everything.

Fault injection the rig offers beyond the fault profile: ``kill`` (SIGKILL a robot's
runtime at a tick), ``restart`` (start it again at a later tick: it rejoins with a fresh
window) and ``cut_links`` (the bridge drops a robot's firmware link both ways from a
tick; its wheels stop on the firmware timeout).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import signal
import socket
import sys
import tempfile
import threading
import time
import uuid
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.cli_args import EXIT_REFUSED, SIGNING_KEY_OPTION
from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, SwarmError
from runtime.files import atomic_write_text, check_output_path
from runtime.links import LinkError, open_link
from runtime.protocol import SIL_HOST
from sim_bridge.sil.config import BridgeConfig, LinkPlan, SilConfig, free_port_base
from sim_bridge.sil.fitl.c_firmware import CFirmware
from sim_bridge.sil.layout_claim import LayoutClaim
from sim_bridge.sil.processes import GRACE_S, Child, ChildProcesses
from sim_bridge.sil.views import bridge_view_argv
from sim_bridge.sil.report import (
    JsonlFollower,
    SilReport,
    collect_robot_reports,
    read_bridge_summary,
    read_jsonl,
    trajectory_figure,
)
from sim_bridge.world.faults import load_fault_profile

__all__ = ["FIRMWARE_CHOICES", "EmulatedFirmware", "SilConfig", "SilError", "SilInterrupted", "SilRun", "firmware_choice", "preflight",
           "run_sil", "free_port_base"]

log = logging.getLogger(__name__)

_READY_TIMEOUT_S = 60.0
_POLL_S = 0.05
# after its "end" record the bridge still writes its summary and closes its links
_SUMMARY_WAIT_S = 30.0


class SilError(SwarmError):
    """The SIL run failed after it started (bridge crashed, wall-clock limit, ...)."""


class SilInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a SIL run; ``report`` covers the ticks it ran (None: the bridge wrote nothing)."""

    def __init__(self, report: SilReport | None) -> None:
        super().__init__("the SIL run was interrupted")
        self.report = report


@dataclass(frozen=True)
class _Checked:
    """What preflight resolved."""

    config: SilConfig
    bridge: BridgeConfig
    plan: LinkPlan
    model: Path | str  # what every runtime gets as --model
    signing_key: bytes | None


def preflight(config: SilConfig, contract: Contract = CONTRACT_V1) -> _Checked:
    """Every check that can fail before a process starts (see the module docstring)."""
    from runtime.keys import load_signing_key
    from runtime.policies import open_policy

    if isinstance(config.steps, bool) or not isinstance(config.steps, int) or config.steps < 1:
        raise ConfigError(f"--steps must be an integer >= 1; got {config.steps!r}")
    key = None
    if config.signing_key_file is not None:
        key = load_signing_key(None, config.signing_key_file)
    # robot count, task, link form, cut links; the fault profile, resolved here once
    bridge = config.bridge_config(load_fault_profile(config.faults), key)
    plan = bridge.plan
    n = config.n_robots
    for name, pairs in (("--kill", config.kill), ("--restart", config.restart)):
        for robot_id, tick in pairs:
            if not (1 <= robot_id <= n and tick >= 0):
                raise ConfigError(f"{name} takes ROBOT@TICK with robot 1..{n} and tick >= 0; got {robot_id}@{tick}")
    policy = open_policy(config.model, contract, task=config.task)  # refuses what a runtime would refuse
    model = policy.describe()["path"] if config.model is None else config.model  # None: the shipped one
    if policy.task and policy.task != config.task:
        log.warning("model %s was exported for task %r; running it on %r", model, policy.task, config.task)
    _probe_links(plan, n)
    if config.record is not None:
        from runtime.recording import check_recording_path

        check_recording_path(config.record)
    if config.neighbour_link is not None:
        try:
            open_link(config.neighbour_link, robot_id=1, role="neighbour").close()
        except LinkError as exc:
            raise LinkError(f"this machine lacks the neighbour link {config.neighbour_link}: {exc}") from None
    return _Checked(config, bridge, plan, model, key)


def _refusal(bridge: Child) -> str | None:
    """The bridge's one-line refusal (it exited with EXIT_REFUSED), without its ``swarm-sim: error:`` prefix."""
    if bridge.proc.returncode != EXIT_REFUSED:
        return None
    prefix = "swarm-sim: error: "
    lines = [line for line in bridge.tail().split(" | ") if line.startswith(prefix)]
    return lines[-1][len(prefix):] if lines else None


def _probe_links(plan: LinkPlan, n: int) -> None:
    """Open (and close) what the bridge will open, so a missing link or a busy port fails now."""
    LayoutClaim(plan, n).close()  # another run's layout: refused in one line naming --port-base
    if plan.scheme == "mavlink":
        family = socket.AF_INET6 if ":" in plan.listen_host else socket.AF_INET
        for port in plan.ports(n):
            with socket.socket(family, socket.SOCK_DGRAM) as sock:
                try:
                    sock.bind((plan.listen_host, port))
                except OSError as exc:
                    raise LinkError(
                        f"UDP port {port} (robot {port - plan.port_base}'s firmware link) is already in use "
                        f"({exc.strerror}); stop the other bridge or choose another --port-base"
                    ) from None
        return
    addresses = [plan.bridge_address(k) for k in range(1, n + 1)]
    if plan.kind == "can":
        addresses = addresses[:1]  # multicast buses are alike: one proves the machine can join them
    for address in addresses:
        try:
            link = open_link(address, role="monitor")
        except LinkError as exc:
            raise LinkError(f"this machine lacks the link {address}: {exc}") from None
        link.close()


# ---- the firmware: chosen once ------------------------------------------------------------------
class EmulatedFirmware:
    """``swarm-sil --firmware emulated``: the bridge plays every robot's firmware (and records its links)."""

    name = "emulated"

    def prepare(self, config: SilConfig) -> SilConfig:
        return config

    def bridge_argv(self, config: SilConfig, plan: LinkPlan) -> list[str]:
        return ["--record", str(Path(config.record).resolve())] if config.record is not None else []

    def runtime_argv(self, config: SilConfig, robot_id: int, suffix: str) -> list[str]:
        return []

    def start(self, spawn: Callable[..., Child], config: SilConfig, plan: LinkPlan, work_dir: Path) -> None:
        """Nothing to start beside the runtimes."""

    def merge_counters(self, summary: dict[str, Any], work_dir: Path) -> None:
        """The bridge's summary has each link's counters already."""


#: ``swarm-sil --firmware``: who plays every robot's firmware
FIRMWARE_CHOICES = {"emulated": EmulatedFirmware, "c": CFirmware}


def firmware_choice(name: str) -> EmulatedFirmware | CFirmware:
    if name not in FIRMWARE_CHOICES:
        raise ConfigError(f"unknown firmware {name!r}; valid: {', '.join(FIRMWARE_CHOICES)}")
    return FIRMWARE_CHOICES[name]()


# ---- the run -------------------------------------------------------------------------------------
_LIVE_RUNS: "weakref.WeakSet[SilRun]" = weakref.WeakSet()


@atexit.register
def _stop_live_runs() -> None:
    for run in list(_LIVE_RUNS):
        with contextlib.suppress(Exception):
            run.stop()


class SilRun:
    """One SIL episode's processes.  ``with SilRun(config) as run: report = run.wait()``.

    ``__enter__`` runs :func:`preflight` and starts everything; ``__exit__`` (and
    :meth:`stop`) stops and reaps every child, whatever happened.  Not thread-safe: use a
    run from the thread that made it (the kernel's parent-death signal is per thread).
    ``firmware``: the firmware choice (default: ``config.firmware``'s); ``env``: the
    children's environment (default: this process's).
    """

    def __init__(self, config: SilConfig, contract: Contract = CONTRACT_V1, *,
                 firmware: EmulatedFirmware | CFirmware | None = None, env: dict[str, str] | None = None) -> None:
        self.firmware = firmware if firmware is not None else firmware_choice(config.firmware)
        self.config = self.firmware.prepare(config)
        self.contract = contract
        self.run_id = uuid.uuid4().hex[:12]
        self._checked: _Checked | None = None
        self._children = ChildProcesses(self.run_id, env)
        self._bridge: Child | None = None
        self._runtimes: dict[int, Child] = {}
        self._restarts: dict[int, int] = {}
        self._events: dict[int, list[str]] = {}
        self._crashed: list[str] = []
        self._tick = 0
        self._tick_log: JsonlFollower | None = None
        self._stopped = False
        self._interrupted = threading.Event()
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self.work_dir: Path | None = None
        self._started_s = 0.0

    # ---- lifetime ------------------------------------------------------------------------------
    def __enter__(self) -> "SilRun":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def tick(self) -> int:
        """The last tick the bridge reported."""
        return self._tick

    def interrupt(self) -> None:
        """Ask :meth:`wait` to stop the run early (signal-safe)."""
        self._interrupted.set()

    def start(self, runtimes: bool = True) -> None:
        """Preflight, then the bridge, the firmware processes and (``runtimes``) one runtime per robot."""
        if self._checked is not None:
            raise SilError("this SIL run was already started")
        self._checked = preflight(self.config, self.contract)
        cfg = self.config
        if cfg.work_dir is not None:
            self.work_dir = Path(cfg.work_dir)
            self.work_dir.mkdir(parents=True, exist_ok=True)
        else:
            self._tmp = tempfile.TemporaryDirectory(prefix="swarm-sil-")
            self.work_dir = Path(self._tmp.name)
        _LIVE_RUNS.add(self)
        self._started_s = time.monotonic()
        try:
            self._start_bridge()
            self._wait_ready()
            self.firmware.start(self._children.spawn, self.config, self._checked.plan, self.work_dir)
            for robot_id in range(1, cfg.n_robots + 1 if runtimes else 1):
                if self._interrupted.is_set():
                    raise KeyboardInterrupt
                self.start_runtime(robot_id)
        except BaseException:
            self.stop()
            raise

    def _start_bridge(self) -> None:
        checked = self._checked
        assert checked is not None and self.work_dir is not None
        cfg = self.config
        argv = [
            sys.executable, "-m", "sim_bridge.sil.cli",
            "--task", cfg.task, "--robots", str(cfg.n_robots), "--link", cfg.link,
            "--faults", str(cfg.faults), "--seed", str(cfg.seed), "--steps", str(cfg.steps),
            "--lockstep" if cfg.lockstep else "--realtime",
            "--answer-timeout-s", str(cfg.answer_timeout_s), "--join-timeout-s", str(cfg.join_timeout_s),
            "--json", str(self.work_dir / "bridge.json"), "--tick-log", str(self.work_dir / "ticks.jsonl"), "--quiet",
        ]
        if checked.plan.port_base is not None:  # as given, or the layout's default
            argv += ["--port-base", str(checked.plan.port_base)]
        if cfg.signing_key_file is not None:
            argv += [SIGNING_KEY_OPTION, str(cfg.signing_key_file)]
        else:
            argv.append("--insecure")  # its own SIL layout: swarm-sil warned when it leaves this machine
        if not cfg.stop_when_settled:
            argv.append("--no-settle-stop")
        if cfg.neighbour_link is not None:
            argv.append("--no-relay")
        for robot_id, tick in cfg.cut_links:
            argv += ["--cut-link", f"{robot_id}@{tick}"]
        argv += bridge_view_argv(cfg.live_view, cfg.mcap)
        if cfg.listen_host != SIL_HOST:
            argv += ["--listen", cfg.listen_host]
        for address in cfg.gcs:
            argv += ["--gcs", address]
        if cfg.origin is not None:
            argv += ["--origin", cfg.origin]
        argv += self.firmware.bridge_argv(cfg, checked.plan)
        self._bridge = self._children.spawn("bridge", None, argv, self.work_dir / "bridge.log")

    def _wait_ready(self) -> None:
        assert self.work_dir is not None and self._bridge is not None
        deadline = time.monotonic() + _READY_TIMEOUT_S
        path = self.work_dir / "ticks.jsonl"
        while time.monotonic() < deadline:
            if self._interrupted.is_set():
                raise KeyboardInterrupt
            if path.exists():
                for line in read_jsonl(path):
                    if line.get("event") == "ready":
                        return
            if self._bridge.proc.poll() is not None:
                refusal = _refusal(self._bridge)
                if refusal is not None:  # e.g. another run took the layout since the preflight: its one line
                    raise ConfigError(refusal)
                raise SilError(f"the bridge exited with code {self._bridge.proc.returncode} before it was ready: "
                               f"{self._bridge.tail()}")
            time.sleep(_POLL_S)
        raise SilError(f"the bridge was not ready within {_READY_TIMEOUT_S:.0f} s: {self._bridge.tail()}")

    def start_runtime(self, robot_id: int) -> None:
        """Start (or restart) robot ``robot_id``'s runtime process."""
        checked = self._checked
        assert checked is not None and self.work_dir is not None
        old = self._runtimes.get(robot_id)
        if old is not None and old.running:
            raise SilError(f"robot {robot_id}'s runtime is still running (pid {old.proc.pid})")
        cfg = self.config
        count = self._restarts.get(robot_id, 0)
        suffix = "" if count == 0 and old is None else f".r{count}"
        log_path = self.work_dir / f"robot{robot_id}{suffix}.jsonl"
        argv = [
            sys.executable, "-m", "runtime.cli", "--robot-id", str(robot_id), "--model", str(checked.model),
            "--firmware-link", checked.plan.runtime_address(robot_id), "--log", str(log_path), "-q",
        ]
        if cfg.lockstep:
            # above the bridge's two answer waits, so a runtime never acts before the round is complete
            argv += ["--lockstep", "--lockstep-timeout", str(2.0 * cfg.answer_timeout_s + 1.0)]
        if cfg.signing_key_file is not None:
            argv += [SIGNING_KEY_OPTION, str(cfg.signing_key_file)]
        else:
            argv.append("--insecure")  # its own SIL layout: swarm-sil warned when it leaves this machine
        if cfg.neighbour_link is not None:
            argv += ["--neighbour-link", cfg.neighbour_link]
        argv += ["--guard", cfg.guard if isinstance(cfg.guard, str) else ("on" if cfg.guard else "off")]
        argv += self.firmware.runtime_argv(cfg, robot_id, suffix)
        if not cfg.runtime_log:
            del argv[argv.index("--log"): argv.index("--log") + 2]
        self._runtimes[robot_id] = self._children.spawn(
            f"runtime {robot_id}", robot_id, argv, self.work_dir / f"robot{robot_id}{suffix}.out"
        )
        if old is not None:
            self._event(robot_id, f"restarted at tick {self._tick}")

    def kill_runtime(self, robot_id: int, sig: int = signal.SIGKILL) -> None:
        """Kill robot ``robot_id``'s runtime (fault injection); it is not reported as a crash."""
        child = self._runtimes.get(robot_id)
        if child is None or not child.running:
            return
        child.expected_exit = True
        child.signal(sig)
        child.wait(GRACE_S)
        self._restarts[robot_id] = self._restarts.get(robot_id, 0) + 1
        self._event(robot_id, f"killed at tick {self._tick}")

    def _event(self, robot_id: int, text: str) -> None:
        self._events.setdefault(robot_id, []).append(text)
        log.info("robot %d: %s", robot_id, text)

    def stop(self) -> None:
        """Stop every child: SIGTERM, grace, SIGKILL, reap.  Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._children.stop_all()
        if self._tick_log is not None:
            self._tick_log.close()
            self._tick_log = None
        _LIVE_RUNS.discard(self)

    def cleanup(self) -> None:
        """Remove the temporary work folder (unless ``keep_logs``)."""
        if self._tmp is not None and not self.config.keep_logs:
            self._tmp.cleanup()
            self._tmp = None

    # ---- running -------------------------------------------------------------------------------
    def wait(self, on_tick: Callable[[dict[str, Any]], None] | None = None) -> SilReport:
        """Follow the run to its end (applying kills and restarts), stop everything, report."""
        if self._checked is None or self._bridge is None or self.work_dir is None:
            raise SilError("start the run first")
        cfg = self.config
        kills = sorted(cfg.kill, key=lambda p: p[1])
        restarts = sorted(cfg.restart, key=lambda p: p[1])
        limit = self._started_s + cfg.wall_limit_s
        tick_path = self.work_dir / "ticks.jsonl"
        self._tick_log = JsonlFollower(tick_path)
        ended = False
        while not ended:
            if self._interrupted.is_set():
                self.stop()  # the bridge writes its summary of the ticks run on SIGTERM
                raise SilInterrupted(self._partial_report())
            for line in self._new_lines():
                if "tick" in line and line.get("event") == "tick":
                    self._tick = int(line["tick"])
                    if on_tick is not None:
                        on_tick(line)
                elif line.get("event") == "end":
                    ended = True
            while kills and kills[0][1] <= self._tick:
                self.kill_runtime(kills.pop(0)[0])
            while restarts and restarts[0][1] <= self._tick:
                robot_id = restarts.pop(0)[0]
                if robot_id in self._runtimes and self._runtimes[robot_id].running:
                    self.kill_runtime(robot_id)
                self.start_runtime(robot_id)
            self._check_children()
            if self._bridge.proc.poll() is not None:
                for line in self._new_lines():
                    if line.get("event") == "tick":
                        self._tick = int(line["tick"])
                break
            if time.monotonic() > limit:
                self.stop()
                raise SilError(f"the SIL run passed its wall-clock limit of {cfg.wall_limit_s:.0f} s at tick {self._tick}; "
                               "every process was stopped")
            time.sleep(_POLL_S)
        self._bridge.wait(_SUMMARY_WAIT_S)
        self._bridge.expected_exit = True
        self._check_children()
        self.stop()
        return self._report()

    def _new_lines(self) -> list[dict[str, Any]]:
        return [] if self._tick_log is None else self._tick_log.new_lines()

    def _check_children(self) -> None:
        for child in self._children.children:
            code = child.proc.poll()
            if code is None or child.expected_exit:
                continue
            child.expected_exit = True  # report once
            what = f"{child.name} (pid {child.proc.pid}) exited with code {code} at tick {self._tick}: {child.tail()}"
            if child.robot_id is None:
                if code != 0:
                    self.stop()
                    raise SilError(f"the bridge crashed: {what}")
                continue
            if code == 0 and self._episode_ended():
                continue  # it left on the bridge's episode-over heartbeat (docs/protocol.md section 6)
            self._crashed.append(what)
            self._event(child.robot_id, f"crashed at tick {self._tick} (exit {code})")
            log.error("%s", what)

    def _episode_ended(self) -> bool:
        """Whether the bridge has written its "end" line (it tells the runtimes to exit only after it)."""
        assert self.work_dir is not None
        return any(line.get("event") == "end" for line in read_jsonl(self.work_dir / "ticks.jsonl"))

    def _partial_report(self) -> SilReport | None:
        """The report of an interrupted run, from what the bridge summarised (None if it wrote nothing)."""
        try:
            return self._report()
        except (SilError, OSError, ValueError, KeyError) as exc:
            log.warning("no report of the interrupted run: %s", exc)
            return None

    def _report(self) -> SilReport:
        assert self.work_dir is not None and self._bridge is not None
        summary = read_bridge_summary(self.work_dir / "bridge.json")
        if summary is not None:
            self.firmware.merge_counters(summary, self.work_dir)
        if summary is None:
            raise SilError(f"the bridge wrote no summary (exit code {self._bridge.proc.returncode}): "
                           f"{self._bridge.tail()}")
        robots = collect_robot_reports(self.work_dir, self.config.n_robots, summary, self._events)
        return SilReport(
            config={k: (str(v) if isinstance(v, Path) else v) for k, v in self.config.__dict__.items()},
            summary=summary, robots=robots, crashed=list(self._crashed), wall_s=time.monotonic() - self._started_s,
        )


def run_sil(
    config: SilConfig,
    *,
    json_path: str | Path | None = None,
    figure_path: str | Path | None = None,
    on_tick: Callable[[dict[str, Any]], None] | None = None,
    run_hook: Callable[[SilRun], None] | None = None,
    contract: Contract = CONTRACT_V1,
) -> SilReport:
    """Preflight, run, stop, report; write ``json_path`` and ``figure_path`` (atomically) if given.

    Output paths are checked before anything starts.  ``run_hook`` receives the
    :class:`SilRun` before it starts (e.g. to install a signal handler calling
    :meth:`SilRun.interrupt`).
    """
    for p in (json_path, figure_path):
        if p is not None:
            check_output_path(p)
    run = SilRun(config, contract)
    if run_hook is not None:
        run_hook(run)
    try:
        with run:
            try:
                report = run.wait(on_tick)
            except SilInterrupted as stop:  # keep what ran: the figure and the JSON, marked partial
                if stop.report is not None:
                    _write_outputs(stop.report, json_path, figure_path, interrupted_at_tick=run.tick)
                raise
        _write_outputs(report, json_path, figure_path)
        return report
    finally:
        run.cleanup()


def _write_outputs(report: SilReport, json_path: str | Path | None, figure_path: str | Path | None, *,
                   interrupted_at_tick: int | None = None) -> None:
    if figure_path is not None and report.summary.get("trajectory"):
        report.figure = str(trajectory_figure(report.summary, figure_path))
    if json_path is not None:
        from sim_bridge.sil.summary import jsonable

        payload = report.to_dict()
        if interrupted_at_tick is not None:  # a complete run's file has no such keys
            payload = {"partial": True, "interrupted_at_tick": interrupted_at_tick, **payload}
        atomic_write_text(json_path, json.dumps(jsonable(payload), indent=1))

"""``swarm-sil``: the whole swarm on one machine, as real processes over real sockets.

:class:`SilRun` starts the bridge (``python -m sim_bridge.sil.cli`` = ``swarm-sim``) and one
``swarm-runtime`` process per robot (``python -m runtime.cli``), each robot's runtime on
its own firmware link (MAVLink UDP or a CAN bus of its own), runs one episode, stops
everything and reads the results back: the bridge's JSON summary (D_T, collisions,
trajectory, radio, link counters at the bridge) and each runtime's ``--log`` JSONL
(control-step latency, deadline misses, link counters at the robot).

Before any process starts, :func:`preflight` refuses (one-line :class:`SwarmError`):
a robot count the task or the twin cannot use, an unknown task or fault profile, a link
the machine lacks (each robot's bus or port is opened once and closed), a UDP port in
use, a model that does not load or whose contract differs from this runtime's, a
signing key on a link that cannot sign, an output folder that does not exist.

No orphans.  Every child gets its own process group (``start_new_session``: a Ctrl-C
in the terminal reaches only ``swarm-sil``, which then stops the children in order),
and on Linux ``PR_SET_PDEATHSIG`` so the kernel kills it if ``swarm-sil`` itself dies
uncatchably (SIGKILL).  Stopping is SIGTERM to each group (the runtime sends its
firmware a stop, the bridge writes its summary), a grace period, then SIGKILL; every
child is reaped.  An ``atexit`` hook stops runs still open when the interpreter exits.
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
import ctypes
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, SwarmError
from runtime.files import atomic_output, atomic_write_text, check_output_path
from runtime.links import LinkError, open_link
from sim_bridge.sil.bridge import BridgeConfig, LinkPlan
from sim_bridge.world.faults import load_fault_profile

__all__ = [
    "SilConfig",
    "SilError",
    "SilRun",
    "SilReport",
    "RobotReport",
    "preflight",
    "run_sil",
    "format_report",
    "trajectory_figure",
    "free_port_base",
    "RUN_TAG_ENV",
]

log = logging.getLogger(__name__)

#: every child of a run carries this variable (the run's id), so leaks can be found
RUN_TAG_ENV = "SWARM_SIL_RUN"
_GRACE_S = 3.0
_READY_TIMEOUT_S = 60.0
_POLL_S = 0.05


class SilError(SwarmError):
    """The SIL run failed after it started (bridge crashed, wall-clock limit, ...)."""


@dataclass(frozen=True)
class SilConfig:
    """One SIL episode.  ``seed`` is the run seed (the episode is test 0 of ``swarm-eval --seed``).

    ``kill`` / ``restart`` / ``cut_links``: ``(robot_id, tick)`` pairs (see the module
    docstring).  ``timeout_s``: wall-clock limit of the whole run (None: a limit from the
    step count).  ``work_dir``: where logs go (None: a temporary folder, removed unless
    ``keep_logs``).  ``answer_timeout_s``: lockstep, the bridge's wait for each robot's
    answers; runtimes get a lockstep timeout above twice it.  ``neighbour_link``: runtimes
    broadcast their NeighbourStates on this shared link (e.g. ``mavlink:mcast:239.0.0.1:14550``)
    instead of through the bridge's radio (real time, no message faults).  ``runtime_log``:
    runtimes write their per-tick JSONL (the latency figures come from it).
    """

    task: str = "dispersion"
    n_robots: int = 7
    link: str = "mavlink"
    faults: str = "none"
    steps: int = 200
    seed: int = 0
    lockstep: bool = False
    model: Path | str | None = None  # an ONNX file, a rule: name, or None (the shipped policy)
    port_base: int | None = None
    signing_key_file: Path | None = None
    kill: tuple[tuple[int, int], ...] = ()
    restart: tuple[tuple[int, int], ...] = ()
    cut_links: tuple[tuple[int, int], ...] = ()
    stop_when_settled: bool = True
    answer_timeout_s: float = 2.0
    join_timeout_s: float = 120.0
    timeout_s: float | None = None
    work_dir: Path | None = None
    keep_logs: bool = False
    neighbour_link: str | None = None
    runtime_log: bool = True
    guard: bool = True  # the runtimes' safety guard (swarm-runtime --guard)

    def bridge_config(self, signing_key: bytes | None = None) -> BridgeConfig:
        return BridgeConfig(
            task=self.task, n_robots=self.n_robots, link=self.link, port_base=self.port_base,
            lockstep=self.lockstep, faults=self.faults, seed=self.seed, max_steps=self.steps,
            stop_when_settled=self.stop_when_settled, answer_timeout_s=self.answer_timeout_s,
            join_timeout_s=self.join_timeout_s, signing_key=signing_key, cut_links=self.cut_links,
            relay=self.neighbour_link is None,
        )

    @property
    def wall_limit_s(self) -> float:
        if self.timeout_s is not None:
            return self.timeout_s
        per_tick = 1.0 if self.lockstep else CONTRACT_V1.tau_s * 1.5
        return self.join_timeout_s + 60.0 + self.steps * per_tick


@dataclass(frozen=True)
class _Checked:
    """What preflight resolved."""

    config: SilConfig
    bridge: BridgeConfig
    plan: LinkPlan
    model: Path | str  # an ONNX file or a rule: name
    signing_key: bytes | None


def preflight(config: SilConfig, contract: Contract = CONTRACT_V1) -> _Checked:
    """Every check that can fail before a process starts (see the module docstring)."""
    from runtime.links.mavlink_codec import load_signing_key
    from runtime.policy import OnnxPolicy, shipped_model_path
    from runtime.rules import is_rule_spec, load_rule

    if isinstance(config.steps, bool) or not isinstance(config.steps, int) or config.steps < 1:
        raise ConfigError(f"--steps must be an integer >= 1; got {config.steps!r}")
    load_fault_profile(config.faults)
    key = None
    if config.signing_key_file is not None:
        key = load_signing_key(None, config.signing_key_file)
    bridge = config.bridge_config(key)  # robot count, task, link form, cut links
    plan = bridge.plan
    n = config.n_robots
    for name, pairs in (("--kill", config.kill), ("--restart", config.restart)):
        for robot_id, tick in pairs:
            if not (1 <= robot_id <= n and tick >= 0):
                raise ConfigError(f"{name} takes ROBOT@TICK with robot 1..{n} and tick >= 0; got {robot_id}@{tick}")
    if is_rule_spec(config.model):
        model: Path | str = str(config.model)
        policy = load_rule(model, contract)  # refuses an unknown rule or a bad parameter
    else:
        model = Path(config.model) if config.model is not None else shipped_model_path(config.task)
        policy = OnnxPolicy(model, contract)  # refuses a model built for another contract
    if policy.task and policy.task != config.task:
        log.warning("model %s was exported for task %r; running it on %r", model, policy.task, config.task)
    _probe_links(plan, n)
    if config.neighbour_link is not None:
        try:
            open_link(config.neighbour_link, robot_id=1, role="neighbour").close()
        except LinkError as exc:
            raise LinkError(f"this machine lacks the neighbour link {config.neighbour_link}: {exc}") from None
    return _Checked(config, bridge, plan, model, key)


def _probe_links(plan: LinkPlan, n: int) -> None:
    """Open (and close) what the bridge will open, so a missing link or a busy port fails now."""
    if plan.scheme == "mavlink":
        for port in plan.ports(n):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                try:
                    sock.bind(("127.0.0.1", port))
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


def free_port_base(n_robots: int, *, low: int = 20000, high: int = 60000, attempts: int = 200) -> int:
    """A port base whose ports base+1..base+n are all free on 127.0.0.1 right now (tests, benchmarks)."""
    rng = np.random.default_rng()
    for _ in range(attempts):
        base = int(rng.integers(low, high - n_robots - 1))
        socks: list[socket.socket] = []
        try:
            for k in range(1, n_robots + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise LinkError(f"no free block of {n_robots} UDP ports found in {low}..{high}")


# ---- reports ---------------------------------------------------------------------------------------
@dataclass
class RobotReport:
    """One robot in the SIL report."""

    robot_id: int
    ticks: int = 0  # policy steps its runtime(s) took
    latency_ms_p50: float = math.nan  # control step: features -> policy -> command sent
    latency_ms_p99: float = math.nan
    response_ms_p50: float = math.nan  # trigger (frame / marker / timer) -> command sent
    response_ms_p99: float = math.nan
    deadline_misses: int = 0
    failsafe_entries: int = 0
    lockstep_timeouts: int = 0
    guard_stops: int = 0  # policy actions the runtime's safety guard turned into stop
    commands_at_bridge: int = 0
    missed_ticks: int = 0  # ticks its wheels did not follow a command
    down_sent: int = 0  # bridge -> runtime records
    down_lost: int = 0
    up_sent: int = 0  # runtime -> bridge records
    up_lost: int = 0
    dropped: int = 0  # sequence gaps both ends detected
    malformed: int = 0
    rejected: int = 0
    processes: int = 0
    events: list[str] = field(default_factory=list)


@dataclass
class SilReport:
    """What ``swarm-sil`` prints and writes (``to_dict`` for ``--json``)."""

    config: dict[str, Any]
    summary: dict[str, Any]  # the bridge's (per tick arrays included)
    robots: list[RobotReport]
    crashed: list[str]
    wall_s: float
    figure: str | None = None

    @property
    def ok(self) -> bool:
        return not self.crashed and self.summary.get("end_reason") in ("settled", "step_limit")

    def to_dict(self, *, per_tick: bool = True) -> dict[str, Any]:
        s = self.summary
        keep = {k: v for k, v in s.items() if per_tick or k not in ("trajectory", "actions", "dt_total", "answered")}
        return {
            "kind": "swarm-sil report",
            "ok": self.ok,
            "config": self.config,
            "task": s.get("task"),
            "n_robots": s.get("n_robots"),
            "mode": s.get("mode"),
            "link": s.get("link"),
            "faults": s.get("faults"),
            "seed": s.get("seed"),
            "steps": s.get("steps"),
            "steps_to_end": s.get("steps_to_end"),
            "settled": s.get("settled"),
            "end_reason": s.get("end_reason"),
            "initial_dt_per_robot": s.get("initial_dt_per_robot"),
            "final_dt_per_robot": s.get("final_dt_per_robot"),
            "collisions": s.get("collisions"),
            "deadline_misses": sum(r.deadline_misses for r in self.robots),
            "wall_s": self.wall_s,
            "crashed": self.crashed,
            "figure": self.figure,
            "robots": [r.__dict__ for r in self.robots],
            "radio": s.get("radio"),
            "bridge": keep,
        }


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def _robot_report(robot_id: int, logs: list[Path], bridge_robot: dict[str, Any] | None, events: list[str]) -> RobotReport:
    rep = RobotReport(robot_id, events=list(events))
    latency: list[float] = []
    response: list[float] = []
    runtime_sent = runtime_received = 0
    for path in logs:
        lines = _read_jsonl(path)
        if not lines:
            continue
        rep.processes += 1
        for line in lines:
            if line.get("event") == "tick":
                if isinstance(line.get("latency_ms"), (int, float)):
                    latency.append(float(line["latency_ms"]))
                if isinstance(line.get("response_ms"), (int, float)):
                    response.append(float(line["response_ms"]))
        # commands after the last frame (holds, failsafe and exit stops) went to a bridge that had finished
        last_tick = max((i for i, line in enumerate(lines) if line.get("event") == "tick"), default=-1)
        runtime_sent -= sum(1 for line in lines[last_tick + 1:] if line.get("event") in ("hold", "stop"))
        last = lines[-1]
        stats = last.get("stats", {})
        rep.ticks += int(stats.get("ticks", 0))
        rep.deadline_misses += int(stats.get("deadline_misses", 0))
        rep.failsafe_entries += int(stats.get("failsafe_entries", 0))
        rep.lockstep_timeouts += int(stats.get("lockstep_timeouts", 0))
        rep.guard_stops += int(stats.get("guard_isolated", 0)) + int(stats.get("guard_obstacle", 0))
        fw = last.get("links", {}).get("firmware", {})
        runtime_sent += int(fw.get("sent", 0))
        runtime_received += int(fw.get("received", 0))
        rep.dropped += int(fw.get("dropped", 0))
        rep.malformed += int(fw.get("malformed", 0))
        rep.rejected += int(fw.get("rejected", 0))
    rep.latency_ms_p50, rep.latency_ms_p99 = _percentile(latency, 50), _percentile(latency, 99)
    rep.response_ms_p50, rep.response_ms_p99 = _percentile(response, 50), _percentile(response, 99)
    if bridge_robot is not None:
        link = bridge_robot.get("link", {})
        rep.commands_at_bridge = int(bridge_robot.get("commands", 0))
        rep.missed_ticks = int(bridge_robot.get("missed_ticks", 0))
        rep.down_sent = int(link.get("sent", 0))
        rep.down_lost = max(0, rep.down_sent - runtime_received)
        rep.up_sent = runtime_sent
        rep.up_lost = max(0, runtime_sent - int(link.get("received", 0)))
        rep.dropped += int(link.get("dropped", 0))
        rep.malformed += int(link.get("malformed", 0))
        rep.rejected += int(link.get("rejected", 0))
    return rep


def _fmt(value: float, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def format_report(report: SilReport) -> str:
    """The table ``swarm-sil`` prints."""
    s = report.summary
    mode = "lockstep" if s.get("mode") == "lockstep" else "real time"
    end = "settled" if s.get("settled") else str(s.get("end_reason"))
    lines = [
        f"swarm-sil: {s.get('task')}, {s.get('n_robots')} robots, {s.get('link')}, {mode}, faults {s.get('faults')}, "
        f"seed {s.get('seed')}",
        f"  D_T/n {_fmt(s.get('initial_dt_per_robot'))} -> {_fmt(s.get('final_dt_per_robot'))}   "
        f"collisions {s.get('collisions')}   steps {s.get('steps_to_end')} ({end}, {s.get('steps')} ticks run)   "
        f"wall {report.wall_s:.1f} s   bridge overruns {s.get('overruns', 0)}",
    ]
    head = (
        f"  {'robot':>5} {'ticks':>5} | {'step ms p50':>11} {'p99':>6} | {'resp ms p50':>11} {'p99':>6} | "
        f"{'misses':>6} {'guard':>5} | {'down sent':>9} {'lost':>5} | {'up sent':>7} {'lost':>5} | {'gaps':>4} {'bad':>3} {'rej':>4} | events"
    )
    lines += [head, "  " + "-" * (len(head) - 2)]
    for r in report.robots:
        lines.append(
            f"  {r.robot_id:>5} {r.ticks:>5} | {_fmt(r.latency_ms_p50, 3):>11} {_fmt(r.latency_ms_p99, 3):>6} | "
            f"{_fmt(r.response_ms_p50, 1):>11} {_fmt(r.response_ms_p99, 1):>6} | {r.deadline_misses:>6} {r.guard_stops:>5} | "
            f"{r.down_sent:>9} {r.down_lost:>5} | {r.up_sent:>7} {r.up_lost:>5} | {r.dropped:>4} {r.malformed:>3} "
            f"{r.rejected:>4} | {', '.join(r.events) or '-'}"
        )
    radio = s.get("radio") or {}
    if radio:
        lines.append(
            f"  radio (bridge relay): {radio.get('offered', 0)} offered, {radio.get('delivered', 0)} delivered, "
            f"{radio.get('lost', 0)} lost to faults ({100.0 * radio.get('loss_fraction', 0.0):.1f}%), "
            f"{radio.get('held', 0)} held for latency, {radio.get('relayed', 0)} sent"
        )
    if report.crashed:
        lines.append("  CRASHED: " + "; ".join(report.crashed))
    if report.figure:
        lines.append(f"  figure: {report.figure}")
    return "\n".join(lines)


def trajectory_figure(summary: dict[str, Any], path: str | Path, *, title: str | None = None) -> Path:
    """Top view of every robot's path (start: open circle, end: body and heading) beside D_T/n per tick."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    traj = np.asarray(summary["trajectory"], dtype=np.float64)  # [T+1, n, 3]
    n = traj.shape[1]
    radius = CONTRACT_V1.body_diameter_m / 2.0
    fig, (ax, ax_dt) = plt.subplots(1, 2, figsize=(10.5, 4.8), gridspec_kw={"width_ratios": [1.25, 1.0]})
    colours = plt.get_cmap("tab10" if n <= 10 else "viridis")
    for i in range(n):
        c = colours(i % 10) if n <= 10 else colours(i / max(1, n - 1))
        ax.plot(traj[:, i, 0], traj[:, i, 1], lw=0.9, color=c, alpha=0.8)
        x0, y0 = traj[0, i, :2]
        ax.add_patch(Circle((x0, y0), radius, facecolor="none", edgecolor=c, lw=0.8, ls="--"))
        x, y, yaw = traj[-1, i]
        ax.add_patch(Circle((x, y), radius, facecolor=c, edgecolor="black", lw=0.6))
        ax.plot([x, x + 1.3 * radius * math.cos(yaw)], [y, y + 1.3 * radius * math.sin(yaw)], color="black", lw=1.0)
        if n <= 20:
            ax.annotate(str(i + 1), (x, y), ha="center", va="center", fontsize=6, color="white")
    lo = traj[:, :, :2].min(axis=(0, 1)) - 2 * radius
    hi = traj[:, :, :2].max(axis=(0, 1)) + 2 * radius
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("top view: start (dashed) -> end", fontsize=9)
    dt = np.asarray([summary["initial_dt_per_robot"] * n, *summary["dt_total"]], dtype=np.float64) / n
    ax_dt.plot(np.arange(len(dt)), dt, color="black", lw=1.2)
    ax_dt.set_xlabel("tick")
    ax_dt.set_ylabel("D_T / n")
    ax_dt.set_title("discrepancy per robot", fontsize=9)
    ax_dt.grid(alpha=0.3)
    mode = "lockstep" if summary.get("mode") == "lockstep" else "real time"
    fig.suptitle(
        title
        or f"swarm-sil {summary.get('task')}, n={n}, {summary.get('link')}, {mode}, faults {summary.get('faults')}: "
        f"D_T/n {summary['initial_dt_per_robot']:.1f} -> {summary['final_dt_per_robot']:.2f}, "
        f"collisions {summary.get('collisions')}",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)


# ---- processes -------------------------------------------------------------------------------------
_LIVE_RUNS: "weakref.WeakSet[SilRun]" = weakref.WeakSet()


@atexit.register
def _stop_live_runs() -> None:
    for run in list(_LIVE_RUNS):
        with contextlib.suppress(Exception):
            run.stop()


def _death_signal_hook() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the kernel SIGKILL the child when this process dies (Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def hook() -> None:
        prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the line above
            os._exit(1)

    return hook


@dataclass
class _Child:
    name: str
    robot_id: int | None
    proc: subprocess.Popen
    log_path: Path
    expected_exit: bool = False


class SilRun:
    """One SIL episode's processes.  ``with SilRun(config) as run: report = run.wait()``.

    ``__enter__`` runs :func:`preflight` and starts everything; ``__exit__`` (and
    :meth:`stop`) stops and reaps every child, whatever happened.  Not thread-safe: use a
    run from the thread that made it (the kernel's parent-death signal is per thread).
    """

    def __init__(self, config: SilConfig, contract: Contract = CONTRACT_V1) -> None:
        self.config = config
        self.contract = contract
        self.run_id = uuid.uuid4().hex[:12]
        self._checked: _Checked | None = None
        self._bridge: _Child | None = None
        self._runtimes: dict[int, _Child] = {}
        self._all: list[_Child] = []
        self._restarts: dict[int, int] = {}
        self._events: dict[int, list[str]] = {}
        self._crashed: list[str] = []
        self._tick = 0
        self._tick_log: Any = None
        self._stopped = False
        self._interrupted = threading.Event()
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self.work_dir: Path | None = None
        self._hook = _death_signal_hook()
        self._started_s = 0.0

    # ---- lifetime ------------------------------------------------------------------------------
    def __enter__(self) -> "SilRun":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pids(self) -> list[int]:
        """Every process id this run started (finished ones included)."""
        return [c.proc.pid for c in self._all]

    @property
    def ports(self) -> list[int]:
        plan = self._checked.plan if self._checked is not None else self.config.bridge_config().plan
        return plan.ports(self.config.n_robots)

    @property
    def tick(self) -> int:
        """The last tick the bridge reported."""
        return self._tick

    def interrupt(self) -> None:
        """Ask :meth:`wait` to stop the run early (signal-safe)."""
        self._interrupted.set()

    def start(self) -> None:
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
            for robot_id in range(1, cfg.n_robots + 1):
                if self._interrupted.is_set():
                    raise KeyboardInterrupt
                self.start_runtime(robot_id)
        except BaseException:
            self.stop()
            raise

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env[RUN_TAG_ENV] = self.run_id
        env["PYTHONUNBUFFERED"] = "1"
        # one thread each: N processes share two cores; library thread pools would fight
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        return env

    def _spawn(self, name: str, robot_id: int | None, argv: list[str], log_path: Path) -> _Child:
        with open(log_path, "ab") as out:
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=self._env(),
                start_new_session=True, close_fds=True, preexec_fn=self._hook,
            )
        child = _Child(name, robot_id, proc, log_path)
        self._all.append(child)
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def _start_bridge(self) -> None:
        checked = self._checked
        assert checked is not None and self.work_dir is not None
        cfg = self.config
        b = checked.bridge
        argv = [
            sys.executable, "-m", "sim_bridge.sil.cli",
            "--task", cfg.task, "--robots", str(cfg.n_robots), "--link", cfg.link,
            "--faults", str(cfg.faults), "--seed", str(cfg.seed), "--steps", str(cfg.steps),
            "--lockstep" if cfg.lockstep else "--realtime",
            "--answer-timeout-s", str(cfg.answer_timeout_s), "--join-timeout-s", str(cfg.join_timeout_s),
            "--json", str(self.work_dir / "bridge.json"), "--tick-log", str(self.work_dir / "ticks.jsonl"), "--quiet",
        ]
        if b.port_base is not None:
            argv += ["--port-base", str(b.port_base)]
        elif checked.plan.port_base is not None:
            argv += ["--port-base", str(checked.plan.port_base)]
        if cfg.signing_key_file is not None:
            argv += ["--signing-key-file", str(cfg.signing_key_file)]
        if not cfg.stop_when_settled:
            argv.append("--no-settle-stop")
        if cfg.neighbour_link is not None:
            argv.append("--no-relay")
        for robot_id, tick in cfg.cut_links:
            argv += ["--cut-link", f"{robot_id}@{tick}"]
        self._bridge = self._spawn("bridge", None, argv, self.work_dir / "bridge.log")

    def _wait_ready(self) -> None:
        assert self.work_dir is not None and self._bridge is not None
        deadline = time.monotonic() + _READY_TIMEOUT_S
        path = self.work_dir / "ticks.jsonl"
        while time.monotonic() < deadline:
            if self._interrupted.is_set():
                raise KeyboardInterrupt
            if path.exists():
                for line in _read_jsonl(path):
                    if line.get("event") == "ready":
                        return
            if self._bridge.proc.poll() is not None:
                raise SilError(f"the bridge exited with code {self._bridge.proc.returncode} before it was ready: "
                               f"{self._tail(self._bridge.log_path)}")
            time.sleep(_POLL_S)
        raise SilError(f"the bridge was not ready within {_READY_TIMEOUT_S:.0f} s: {self._tail(self._bridge.log_path)}")

    def start_runtime(self, robot_id: int) -> None:
        """Start (or restart) robot ``robot_id``'s runtime process."""
        checked = self._checked
        assert checked is not None and self.work_dir is not None
        old = self._runtimes.get(robot_id)
        if old is not None and old.proc.poll() is None:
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
            argv += ["--signing-key", str(cfg.signing_key_file)]
        if cfg.neighbour_link is not None:
            argv += ["--neighbour-link", cfg.neighbour_link]
        argv += ["--guard", "on" if cfg.guard else "off"]
        if not cfg.runtime_log:
            del argv[argv.index("--log"): argv.index("--log") + 2]
        self._runtimes[robot_id] = self._spawn(
            f"runtime {robot_id}", robot_id, argv, self.work_dir / f"robot{robot_id}{suffix}.out"
        )
        if old is not None:
            self._event(robot_id, f"restarted at tick {self._tick}")

    def kill_runtime(self, robot_id: int, sig: int = signal.SIGKILL) -> None:
        """Kill robot ``robot_id``'s runtime (fault injection); it is not reported as a crash."""
        child = self._runtimes.get(robot_id)
        if child is None or child.proc.poll() is not None:
            return
        child.expected_exit = True
        _signal_group(child.proc, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.proc.wait(_GRACE_S)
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
        children = [c for c in self._all if c.proc.poll() is None]
        # the bridge first, so no robot is stepped while runtimes go away
        order = sorted(children, key=lambda c: c.robot_id is not None)
        for child in order:
            child.expected_exit = True
            _signal_group(child.proc, signal.SIGTERM)
            if child.robot_id is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    child.proc.wait(_GRACE_S)
        deadline = time.monotonic() + _GRACE_S
        for child in order:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(max(0.0, deadline - time.monotonic()))
        for child in self._all:
            if child.proc.poll() is None:
                log.warning("%s (pid %d) ignored SIGTERM; killing it", child.name, child.proc.pid)
            _signal_group(child.proc, signal.SIGKILL)  # also anything it started in its group
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(_GRACE_S)
        if self._tick_log is not None:
            self._tick_log.close()
            self._tick_log = None
        _LIVE_RUNS.discard(self)

    def cleanup(self) -> None:
        """Remove the temporary work folder (unless ``keep_logs``)."""
        if self._tmp is not None and not self.config.keep_logs:
            self._tmp.cleanup()
            self._tmp = None

    @staticmethod
    def _tail(path: Path, lines: int = 3) -> str:
        try:
            text = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
        except OSError:
            return "(no output)"
        return " | ".join(text[-lines:]) or "(no output)"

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
        self._tick_log = open(tick_path, encoding="utf-8")
        ended = False
        while not ended:
            if self._interrupted.is_set():
                self.stop()
                raise KeyboardInterrupt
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
                if robot_id in self._runtimes and self._runtimes[robot_id].proc.poll() is None:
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
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._bridge.proc.wait(30.0)
        self._bridge.expected_exit = True
        self._check_children()
        self.stop()
        return self._report()

    def _new_lines(self) -> list[dict[str, Any]]:
        out = []
        if self._tick_log is None:
            return out
        while True:
            pos = self._tick_log.tell()
            line = self._tick_log.readline()
            if not line:
                break
            if not line.endswith("\n"):
                self._tick_log.seek(pos)  # half a line: read it whole next time
                break
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def _check_children(self) -> None:
        for child in self._all:
            code = child.proc.poll()
            if code is None or child.expected_exit:
                continue
            child.expected_exit = True  # report once
            what = f"{child.name} (pid {child.proc.pid}) exited with code {code} at tick {self._tick}: {self._tail(child.log_path)}"
            if child.robot_id is None:
                if code != 0:
                    self.stop()
                    raise SilError(f"the bridge crashed: {what}")
                continue
            self._crashed.append(what)
            self._event(child.robot_id, f"crashed at tick {self._tick} (exit {code})")
            log.error("%s", what)

    def _report(self) -> SilReport:
        assert self.work_dir is not None and self._bridge is not None
        path = self.work_dir / "bridge.json"
        if not path.exists():
            raise SilError(f"the bridge wrote no summary (exit code {self._bridge.proc.returncode}): "
                           f"{self._tail(self._bridge.log_path)}")
        summary = json.loads(path.read_text(encoding="utf-8"), parse_constant=float)
        for key in ("initial_dt_per_robot", "final_dt_per_robot"):
            if isinstance(summary.get(key), str):
                summary[key] = float(summary[key])
        by_id = {r["robot_id"]: r for r in summary.get("robots", [])}
        robots = []
        for robot_id in range(1, self.config.n_robots + 1):
            logs = sorted(self.work_dir.glob(f"robot{robot_id}.jsonl")) + sorted(self.work_dir.glob(f"robot{robot_id}.r*.jsonl"))
            robots.append(_robot_report(robot_id, logs, by_id.get(robot_id), self._events.get(robot_id, [])))
        return SilReport(
            config={k: (str(v) if isinstance(v, Path) else v) for k, v in self.config.__dict__.items()},
            summary=summary, robots=robots, crashed=list(self._crashed), wall_s=time.monotonic() - self._started_s,
        )


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Signal the child's process group (it leads one: start_new_session)."""
    if proc.returncode is not None and sig != signal.SIGKILL:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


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
            report = run.wait(on_tick)
        if figure_path is not None and report.summary.get("trajectory"):
            report.figure = str(trajectory_figure(report.summary, figure_path))
        if json_path is not None:
            from sim_bridge.sil.summary import jsonable

            atomic_write_text(json_path, json.dumps(jsonable(report.to_dict()), indent=1))
        return report
    finally:
        run.cleanup()

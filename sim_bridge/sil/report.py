"""What a ``swarm-sil`` run reports: each runtime's log and the bridge's summary, read back.

After the processes have stopped, :func:`collect_robot_reports` reads every robot's ``--log``
JSONL (control-step latency, deadline misses, link counters at the robot) beside the bridge's JSON
summary (D_T, collisions, trajectory, radio, link counters at the bridge); :class:`SilReport` holds
the result, :func:`format_report` prints it and :func:`trajectory_figure` draws it.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.files import atomic_output

__all__ = [
    "RobotReport",
    "SilReport",
    "JsonlFollower",
    "collect_robot_reports",
    "format_report",
    "read_bridge_summary",
    "read_jsonl",
    "robot_report",
    "trajectory_figure",
]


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
    fallback_ticks: int = 0  # ticks the task's rule drove instead of the policy (swarm-runtime --guard fallback)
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
    duplicate_heartbeats: int = 0  # the bridge heard two live runtimes for this robot id this often
    duplicate_instances: list[str] = field(default_factory=list)  # their instance nonces (hex)
    events: list[str] = field(default_factory=list)


#: the bridge summary's figures a report repeats at its top
_HEADLINE = ("task", "n_robots", "mode", "link", "faults", "firmware", "seed", "steps", "steps_to_end", "settled",
             "end_reason", "initial_discrepancy_per_robot", "final_discrepancy_per_robot", "collisions")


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
        keep = {k: v for k, v in s.items() if per_tick or k not in ("trajectory", "actions", "total_discrepancy", "answered")}
        return {
            "kind": "swarm-sil report",
            "ok": self.ok,
            "config": self.config,
            **{k: s.get(k) for k in _HEADLINE},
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


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def robot_report(robot_id: int, logs: list[Path], bridge_robot: dict[str, Any] | None, events: list[str]) -> RobotReport:
    rep = RobotReport(robot_id, events=list(events))
    latency: list[float] = []
    response: list[float] = []
    runtime_sent = runtime_received = 0
    for path in logs:
        lines = read_jsonl(path)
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
        rep.fallback_ticks += int(stats.get("guard_fallback", 0))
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
        rep.duplicate_heartbeats = int(bridge_robot.get("duplicate_heartbeats", 0))
        rep.duplicate_instances = [str(i) for i in bridge_robot.get("duplicate_instances", [])]
    return rep


def read_bridge_summary(path: Path) -> dict[str, Any] | None:
    """The bridge's JSON summary at ``path`` (None if it wrote none); D_T figures as floats."""
    if not path.exists():
        return None
    summary = json.loads(path.read_text(encoding="utf-8"), parse_constant=float)
    for key in ("initial_discrepancy_per_robot", "final_discrepancy_per_robot"):
        if isinstance(summary.get(key), str):
            summary[key] = float(summary[key])
    return summary


def collect_robot_reports(
    work_dir: Path, n_robots: int, summary: dict[str, Any], events: dict[int, list[str]]
) -> list[RobotReport]:
    """One :class:`RobotReport` per robot 1..n from the runtime logs in ``work_dir``.

    A robot's first runtime logs to ``robot<id>.jsonl``, each restarted one to
    ``robot<id>.r<k>.jsonl``; all of them count.
    """
    by_id = {r["robot_id"]: r for r in summary.get("robots", [])}
    robots = []
    for robot_id in range(1, n_robots + 1):
        logs = sorted(work_dir.glob(f"robot{robot_id}.jsonl")) + sorted(work_dir.glob(f"robot{robot_id}.r*.jsonl"))
        robots.append(robot_report(robot_id, logs, by_id.get(robot_id), events.get(robot_id, [])))
    return robots


class JsonlFollower:
    """Reads the records a running process appends to a JSONL file, whole lines only."""

    def __init__(self, path: Path) -> None:
        self._file: IO[str] | None = open(path, encoding="utf-8")

    def new_lines(self) -> list[dict[str, Any]]:
        """Every complete record written since the last call (undecodable lines are skipped)."""
        out: list[dict[str, Any]] = []
        if self._file is None:
            return out
        while True:
            pos = self._file.tell()
            line = self._file.readline()
            if not line:
                break
            if not line.endswith("\n"):
                self._file.seek(pos)  # half a line: read it whole next time
                break
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _fmt(value: float, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def format_report(report: SilReport) -> str:
    """The table ``swarm-sil`` prints."""
    s = report.summary
    mode = "lockstep" if s.get("mode") == "lockstep" else "real time"
    end = "settled" if s.get("settled") else str(s.get("end_reason"))
    firmware = f", {s['firmware']} firmware" if s.get("firmware", "emulated") != "emulated" else ""
    lines = [
        f"swarm-sil: {s.get('task')}, {s.get('n_robots')} robots, {s.get('link')}, {mode}{firmware}, "
        f"faults {s.get('faults')}, seed {s.get('seed')}",
        f"  D_T/n {_fmt(s.get('initial_discrepancy_per_robot'))} -> {_fmt(s.get('final_discrepancy_per_robot'))}   "
        f"collisions {s.get('collisions')}   steps {s.get('steps_to_end')} ({end}, {s.get('steps')} ticks run)   "
        f"wall {report.wall_s:.1f} s   bridge overruns {s.get('overruns', 0)}",
    ]
    fallback = any(r.fallback_ticks for r in report.robots)  # a column only where the rule drove
    head = (
        f"  {'robot':>5} {'ticks':>5} | {'step ms p50':>11} {'p99':>6} | {'resp ms p50':>11} {'p99':>6} | "
        f"{'misses':>6} {'guard':>5}" + (f" {'rule':>5}" if fallback else "") + f" | {'down sent':>9} {'lost':>5} | {'up sent':>7} {'lost':>5} | {'gaps':>4} {'bad':>3} {'rej':>4} | events"
    )
    lines += [head, "  " + "-" * (len(head) - 2)]
    for r in report.robots:
        lines.append(
            f"  {r.robot_id:>5} {r.ticks:>5} | {_fmt(r.latency_ms_p50, 3):>11} {_fmt(r.latency_ms_p99, 3):>6} | "
            f"{_fmt(r.response_ms_p50, 1):>11} {_fmt(r.response_ms_p99, 1):>6} | {r.deadline_misses:>6} {r.guard_stops:>5}"
            + (f" {r.fallback_ticks:>5}" if fallback else "") + " | "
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
    for r in report.robots:
        if r.duplicate_heartbeats:
            lines.append(f"  DUPLICATE ROBOT ID: robot {r.robot_id} was heard from {len(r.duplicate_instances)} runtimes "
                         f"at once (instances {', '.join(r.duplicate_instances)}; {r.duplicate_heartbeats} heartbeats)")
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
    fig, (ax, ax_discrepancy) = plt.subplots(1, 2, figsize=(10.5, 4.8), gridspec_kw={"width_ratios": [1.25, 1.0]})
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
    per_robot = np.asarray([summary["initial_discrepancy_per_robot"] * n, *summary["total_discrepancy"]], dtype=np.float64) / n
    ax_discrepancy.plot(np.arange(len(per_robot)), per_robot, color="black", lw=1.2)
    ax_discrepancy.set_xlabel("tick")
    ax_discrepancy.set_ylabel("D_T / n")
    ax_discrepancy.set_title("discrepancy per robot", fontsize=9)
    ax_discrepancy.grid(alpha=0.3)
    mode = "lockstep" if summary.get("mode") == "lockstep" else "real time"
    fig.suptitle(
        title
        or f"swarm-sil {summary.get('task')}, n={n}, {summary.get('link')}, {mode}, faults {summary.get('faults')}: "
        f"D_T/n {summary['initial_discrepancy_per_robot']:.1f} -> {summary['final_discrepancy_per_robot']:.2f}, "
        f"collisions {summary.get('collisions')}",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)

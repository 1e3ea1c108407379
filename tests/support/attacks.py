"""The security suite's instruments: a rogue process run during a SIL episode, and what each runtime counted.

:class:`AttackWindow` follows a ``swarm-sil`` run tick by tick (pass its :meth:`on_tick` to
``SilRun.wait``): after the swarm has settled in it snapshots every runtime's counters,
starts the rogue, and snapshots them again when the rogue is ready and once more a fixed
number of bridge ticks later, then stops the rogue.  :meth:`AttackWindow.figures` gives,
per robot, what changed before and during the attack (the same number of ticks each).

The counters come from each runtime's ``--log`` (every line carries its stats), so the
figures are what the robots' runtimes saw, not what the attacker believes it did.
Linux only (:func:`udp_ports_of` reads ``/proc``).
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.support.logs import read_jsonl
from tests.support.processes import tagged_processes

__all__ = ["RuntimeCounts", "AttackWindow", "AttackRun", "run_attack", "udp_ports_of", "runtime_pid", "bridge_pid",
           "cpu_seconds", "format_figures"]

#: a robot's runtime counters the security figures report (names of ``RuntimeStats`` fields)
_COUNTED = ("frames", "failsafe_entries", "stops", "restarts", "deadline_misses", "ticks")
#: the firmware link's counters (``LinkStats`` fields), reported as ``link_<name>``
_LINK_COUNTED = ("received", "malformed", "rejected")


@dataclass(frozen=True)
class RuntimeCounts:
    """One runtime's counters as of the last line of its log, and the ticks it took on frames from ``rogue_seq_from`` on."""

    values: dict[str, int]
    rogue_actions: int = 0

    @classmethod
    def read(cls, log: Path, rogue_seq_from: int | None = None) -> "RuntimeCounts":
        lines = read_jsonl(log)
        stats = lines[-1].get("stats", {}) if lines else {}
        link = lines[-1].get("links", {}).get("firmware", {}) if lines else {}
        rogue = 0
        if rogue_seq_from is not None:
            rogue = sum(1 for line in lines if line.get("event") == "tick" and line.get("frame_seq", -1) >= rogue_seq_from)
        values = {name: int(stats.get(name, 0)) for name in _COUNTED}
        values.update({f"link_{name}": int(link.get(name, 0)) for name in _LINK_COUNTED})
        return cls(values, rogue)

    def minus(self, earlier: "RuntimeCounts") -> dict[str, int]:
        out = {name: self.values[name] - earlier.values[name] for name in self.values}
        out["rogue_actions"] = self.rogue_actions - earlier.rogue_actions
        return out


def udp_ports_of(pid: int) -> list[int]:
    """The local ports of the UDP (IPv4) sockets process ``pid`` holds (from /proc)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    ports = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[9]) in inodes:
            ports.append(int(fields[1].rsplit(":", 1)[1], 16))
    return sorted(ports)


def runtime_pid(robot_id: int) -> int:
    """The pid of robot ``robot_id``'s ``swarm-runtime`` process of this test session."""
    for pid, cmd in tagged_processes():
        argv = cmd.split()
        if "runtime.cli" in argv and "--robot-id" in argv[:-1] and argv[argv.index("--robot-id") + 1] == str(robot_id):
            return pid
    raise LookupError(f"no runtime process of robot {robot_id}")


def bridge_pid() -> int:
    """The pid of this test session's bridge (``swarm-sim``) process."""
    for pid, cmd in tagged_processes():
        if "sim_bridge.sil.cli" in cmd.split():
            return pid
    raise LookupError("no bridge process")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time process ``pid`` has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class AttackWindow:
    """Start ``start_rogue`` at bridge tick ``settle_ticks + window_ticks`` and measure the swarm around it.

    ``start_rogue()`` returns the rogue process; it must create ``ready_file`` once it
    attacks.  The "before" window is the ``window_ticks`` ticks before the rogue starts,
    the "during" window the ``window_ticks`` ticks from the moment it is ready.
    ``rogue_seq_from``: ticks a runtime took on frames with a seq from this on are the
    rogue's (counted as ``rogue_actions``).
    """

    logs: dict[int, Path]
    start_rogue: Callable[[], subprocess.Popen]
    ready_file: Path
    settle_ticks: int = 10
    window_ticks: int = 15
    rogue_seq_from: int | None = None
    stop_rogue: Callable[[subprocess.Popen], Any] | None = None
    snapshots: dict[str, dict[int, RuntimeCounts]] = field(default_factory=dict)
    bridge_cpu_s: dict[str, float] = field(default_factory=dict)
    rogue: subprocess.Popen | None = None
    _ready_tick: int | None = None

    def _snapshot(self, name: str) -> None:
        self.snapshots[name] = {k: RuntimeCounts.read(p, self.rogue_seq_from) for k, p in self.logs.items()}
        try:
            self.bridge_cpu_s[name] = cpu_seconds(bridge_pid())
        except (LookupError, OSError):
            pass

    def on_tick(self, line: dict[str, Any]) -> None:
        tick = int(line["tick"])
        start_at = self.settle_ticks + self.window_ticks
        if tick >= self.settle_ticks and "settled" not in self.snapshots:
            self._snapshot("settled")
        if tick >= start_at and self.rogue is None:
            self._snapshot("rogue_started")
            self.rogue = self.start_rogue()
        if self.rogue is not None and self._ready_tick is None and self.ready_file.exists():
            self._ready_tick = tick
            self._snapshot("attack_from")
        if self._ready_tick is not None and tick >= self._ready_tick + self.window_ticks and "attack_to" not in self.snapshots:
            self._snapshot("attack_to")
            if self.stop_rogue is not None:
                self.stop_rogue(self.rogue)

    @property
    def complete(self) -> bool:
        return "attack_to" in self.snapshots

    def figures(self) -> dict[int, dict[str, int]]:
        """Per robot: each counter's change ``<name>_before`` (settled -> rogue started) and ``<name>_during``."""
        assert self.complete, f"the attack window did not complete (snapshots: {sorted(self.snapshots)})"
        out: dict[int, dict[str, int]] = {}
        for k in self.logs:
            before = self.snapshots["rogue_started"][k].minus(self.snapshots["settled"][k])
            during = self.snapshots["attack_to"][k].minus(self.snapshots["attack_from"][k])
            out[k] = {**{f"{n}_before": v for n, v in before.items()}, **{f"{n}_during": v for n, v in during.items()}}
        return out

    def bridge_cpu_share(self) -> tuple[float, float] | None:
        """The bridge's CPU use (fraction of one core) before and during the attack, if it was measured."""
        cpu = self.bridge_cpu_s
        if not {"settled", "rogue_started", "attack_from", "attack_to"} <= set(cpu):
            return None
        seconds = self.window_ticks * 0.2
        return (cpu["rogue_started"] - cpu["settled"]) / seconds, (cpu["attack_to"] - cpu["attack_from"]) / seconds


def format_figures(title: str, figures: dict[int, dict[str, int]], names: tuple[str, ...]) -> str:
    """A small table: one row per robot, ``before -> during`` for each counter in ``names``."""
    rows = [title, "robot  " + "  ".join(f"{n:>22}" for n in names)]
    for k, f in sorted(figures.items()):
        cells = [f"{f[n + '_before']:>9} -> {f[n + '_during']:<9}" for n in names]
        rows.append(f"{k:>5}  " + "  ".join(f"{c:>22}" for c in cells))
    return "\n".join(rows)



@dataclass
class AttackRun:
    """What :func:`run_attack` gives back: the SIL report, the window (its figures), the rogue's own JSON line."""

    report: Any
    window: AttackWindow
    rogue_said: dict[str, Any]


def run_attack(tmp_path: Path, processes: Any, used: Any, model: Path, n_robots: int,
               rogue_argv: Callable[[Path, int], list[str]], *, link: str = "mavlink",
               key_file: Path | None = None, rogue_seq_from: int | None = None, window_ticks: int = 15,
               settle_ticks: int = 10, rogue_start_s: float = 8.0) -> AttackRun:
    """One real-time ``swarm-sil`` episode with a rogue started mid-run (see :class:`AttackWindow`).

    ``rogue_argv(ready_file, port_base)`` is the rogue's command line; it must create the
    ready file once it attacks and print one JSON line when SIGTERM ends it.  The ports
    ``port_base + 1..n`` (each robot's firmware link: a UDP port, or a CAN bus's multicast
    port) are added to ``used``; ``key_file`` signs (or authenticates) every link.
    ``rogue_start_s``: how long the rogue may take to get ready (a loaded machine starts a
    Python process slowly); the episode runs that much longer.
    """
    import json
    import signal

    from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil

    base = free_port_base(n_robots)
    used.ports += [base + k for k in range(1, n_robots + 1)]
    logs = tmp_path / "logs"
    ready = tmp_path / "rogue.ready"
    window = AttackWindow(
        logs={k: logs / f"robot{k}.jsonl" for k in range(1, n_robots + 1)},
        start_rogue=lambda: processes.start(rogue_argv(ready, base), "rogue"),
        ready_file=ready,
        settle_ticks=settle_ticks,
        window_ticks=window_ticks,
        rogue_seq_from=rogue_seq_from,
        stop_rogue=lambda proc: processes.stop(proc, signal.SIGTERM),
    )
    steps = settle_ticks + 3 * window_ticks + int(rogue_start_s / 0.2)
    config = SilConfig(task="dispersion", n_robots=n_robots, link=link, steps=steps, seed=3, model=model,
                       port_base=base, stop_when_settled=False, work_dir=logs, keep_logs=True,
                       signing_key_file=key_file)
    report = run_sil(config, on_tick=window.on_tick)
    if window.rogue is not None and window.rogue.poll() is None:
        processes.stop(window.rogue, signal.SIGTERM)
    lines = [line for line in processes.output("rogue").splitlines() if line.startswith("{")]
    return AttackRun(report, window, json.loads(lines[-1]) if lines else {})

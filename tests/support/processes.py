"""Processes a test starts, and the leak check that nothing outlives its test.

Every process a test starts carries the session's tag (:data:`SESSION_TAG_ENV`) in its
environment; :func:`tagged_processes` finds them through ``/proc`` (Linux).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tests.support.network import udp_port_is_free

__all__ = ["SESSION_TAG_ENV", "LEAK_GRACE_S", "Processes", "UsedPorts", "tagged_processes", "assert_nothing_left_behind"]

#: environment variable holding the test session's tag (inherited by every child process)
SESSION_TAG_ENV = "SWARM_HIL_SESSION"
#: how long a stopped process may take to vanish and release its ports before it counts as a leak
LEAK_GRACE_S = 5.0


#: the one helper process a test process may keep: started by the first ``spawn`` use (the
#: training actors' tests) and kept by multiprocessing until the test process exits
_TEST_PROCESS_HELPER = "multiprocessing.resource_tracker"


def _parent_pid(stat: str) -> int:
    return int(stat.rsplit(")", 1)[1].split()[1])


def tagged_processes() -> list[tuple[int, str]]:
    """Processes (pid, command line) alive with this session's tag, this one excluded."""
    tag = f"{SESSION_TAG_ENV}={os.environ[SESSION_TAG_ENV]}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if tag not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            stat = (entry / "stat").read_text()
            if stat.rsplit(")", 1)[1].split()[0] == "Z":
                continue  # a zombie holds nothing; its parent reaps it
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if _TEST_PROCESS_HELPER in cmd and _parent_pid(stat) == os.getpid():
            continue  # multiprocessing's resource tracker lives as long as the test process itself
        found.append((int(entry.name), cmd.strip()))
    return found


def assert_nothing_left_behind(ports: Iterable[int], grace_s: float = LEAK_GRACE_S) -> None:
    """Fail if a tagged process or a bound UDP port in ``ports`` outlasts ``grace_s``; leaked processes are killed.

    A killed process leaves /proc (its environment unreadable) a moment before the kernel
    has closed its sockets, and on a loaded machine that moment can be long: so both the
    processes and the ports get the same grace period, and only what outlasts it is a leak.
    """
    ports = list(ports)
    deadline = time.monotonic() + grace_s
    left = tagged_processes()
    busy = [p for p in ports if not udp_port_is_free(p)]
    while (left or busy) and time.monotonic() < deadline:
        time.sleep(0.1)
        left = tagged_processes()
        busy = [p for p in ports if not udp_port_is_free(p)]
    for pid, _ in left:  # do not let one leak fail every later test
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"
    assert not busy, f"UDP ports left bound: {busy}"


@dataclass
class UsedPorts:
    """Ports a test used (checked free afterwards)."""

    ports: list[int] = field(default_factory=list)


class Processes:
    """Processes a test starts: own process groups, killed and reaped at teardown whatever happened.

    Each process's stdout and stderr go to ``<folder>/<name>.out`` (see :meth:`output`).
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.children: list[subprocess.Popen] = []

    def start(self, argv: list[str], name: str) -> subprocess.Popen:
        out = open(self.folder / f"{name}.out", "ab")
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        finally:
            out.close()
        self.children.append(proc)
        return proc

    def output(self, name: str) -> str:
        path = self.folder / f"{name}.out"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM, wait_s: float = 5.0) -> int | None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            return proc.wait(wait_s)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait(5.0)

    def close(self) -> None:
        for proc in self.children:
            if proc.poll() is None:
                self.stop(proc, signal.SIGKILL)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)  # anything it left in its group

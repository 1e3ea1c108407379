"""The child processes of a ``swarm-sil`` run: starting them, signalling them, reaping them.

No orphans.  Every child gets its own process group (``start_new_session``: a Ctrl-C in the
terminal reaches only ``swarm-sil``, which then stops the children in order), and on Linux
``PR_SET_PDEATHSIG`` so the kernel kills it if ``swarm-sil`` itself dies uncatchably (SIGKILL).
Stopping is SIGTERM to each group, a grace period, then SIGKILL to the group (which also reaches
anything a child started); every child is reaped.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

__all__ = ["RUN_TAG_ENV", "Child", "ChildProcesses", "log_tail"]

log = logging.getLogger(__name__)

#: every child of a run carries this variable (the run's id), so leaks can be found
RUN_TAG_ENV = "SWARM_SIL_RUN"
#: how long a signalled child may take to exit before the next, harder step
GRACE_S = 3.0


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


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Signal the child's process group (it leads one: start_new_session)."""
    if proc.returncode is not None and sig != signal.SIGKILL:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def log_tail(path: Path, lines: int = 3) -> str:
    """The last ``lines`` lines of a child's output, on one line (for error messages)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        return "(no output)"
    return " | ".join(text[-lines:]) or "(no output)"


@dataclass
class Child:
    """One started process.  ``robot_id`` None: the bridge.  ``expected_exit``: its end is no crash."""

    name: str
    robot_id: int | None
    proc: subprocess.Popen
    log_path: Path
    expected_exit: bool = False

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child's process group."""
        _signal_group(self.proc, sig)

    def wait(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the child to exit (it may still be running after)."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout_s)

    def tail(self) -> str:
        return log_tail(self.log_path)


class ChildProcesses:
    """Every process one run started, tagged with the run's id; stops and reaps them all.

    Make it in the thread that will start the children: the kernel's parent-death signal is per
    thread.  ``env``: the children's environment (default: this process's), tagged.
    """

    def __init__(self, run_id: str, env: dict[str, str] | None = None) -> None:
        self.run_id = run_id
        self.children: list[Child] = []
        self._hook = _death_signal_hook()
        self._base_env = env

    def _env(self) -> dict[str, str]:
        env = dict(os.environ if self._base_env is None else self._base_env)
        env[RUN_TAG_ENV] = self.run_id
        env["PYTHONUNBUFFERED"] = "1"
        # one thread each: N processes share two cores; library thread pools would fight
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        return env

    def spawn(self, name: str, robot_id: int | None, argv: list[str], log_path: Path) -> Child:
        """Start ``argv`` in a session of its own, stdout and stderr appended to ``log_path``."""
        with open(log_path, "ab") as out:
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=self._env(),
                start_new_session=True, close_fds=True, preexec_fn=self._hook,
            )
        child = Child(name, robot_id, proc, log_path)
        self.children.append(child)
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def stop_all(self) -> None:
        """SIGTERM every running child (the bridge first), a grace period, SIGKILL, reap."""
        running = [c for c in self.children if c.running]
        # the bridge first, so no robot is stepped while runtimes go away
        order = sorted(running, key=lambda c: c.robot_id is not None)
        for child in order:
            child.expected_exit = True
            child.signal(signal.SIGTERM)
            if child.robot_id is None:
                child.wait(GRACE_S)
        deadline = time.monotonic() + GRACE_S
        for child in order:
            child.wait(max(0.0, deadline - time.monotonic()))
        for child in self.children:
            if child.running:
                log.warning("%s (pid %d) ignored SIGTERM; killing it", child.name, child.proc.pid)
            child.signal(signal.SIGKILL)  # also anything it started in its group
            child.wait(GRACE_S)

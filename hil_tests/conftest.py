"""The SIL / HIL suite's rig: the twin (default, CI) or real robots (given link addresses).

Run against the twin (the bridge plays every robot's firmware)::

    pytest hil_tests

Run against real robots (the tests that need the twin's ground truth skip, saying so)::

    pytest hil_tests --firmware-link can:socketcan:can0 --robot-ids 3
    pytest hil_tests --firmware-link mavlink:udpout:192.168.1.{id}:14553 --robot-ids 1,2 \\
        --signing-key-file swarm.key

``--firmware-link`` may hold ``{id}`` (one address per robot).  On hardware the runtime
under test runs on this machine against the given links; the robots' firmware must
implement the protocol (SensorFrames at 5 Hz, the 0.5 s wheel watchdog, signing when a
key is given).

Every process a test starts carries the session's tag in its environment; after each
test no process with the tag may be alive and every UDP port the test used must be free.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from runtime.contract import CONTRACT_V1
from sim_bridge.sil.launcher import free_port_base

SESSION_TAG_ENV = "SWARM_HIL_SESSION"
#: seed of the test policy whose greedy actions vary with its inputs (equivalence, faults)
VARIED_MODEL_SEED = 4
#: seed of a test policy that drives forward whatever it sees (stops are visible)
FORWARD_MODEL_SEED = 1
#: how long a stopped process may take to vanish and release its ports before it counts as a leak
LEAK_GRACE_S = 5.0


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("hil", "hardware in the loop (default: the twin)")
    group.addoption("--firmware-link", default=None, metavar="ADDR",
                    help="the robots' firmware link (may contain {id}); given, the suite runs against real robots")
    group.addoption("--neighbour-link", default=None, metavar="ADDR", help="the robots' neighbour link (hardware)")
    group.addoption("--robot-ids", default="1", metavar="IDS", help="robot ids on the hardware links, e.g. 1,2,3")
    group.addoption("--signing-key-file", default=None, metavar="FILE", help="MAVLink signing key of the hardware links")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "twin: needs the twin's ground truth (trajectory, D_T); skipped on real robots")
    os.environ.setdefault(SESSION_TAG_ENV, uuid.uuid4().hex)


@dataclass(frozen=True)
class Rig:
    """What the tests run against."""

    hardware: bool
    firmware_link: str | None = None
    neighbour_link: str | None = None
    robot_ids: tuple[int, ...] = (1,)
    signing_key_file: Path | None = None

    def firmware_address(self, robot_id: int) -> str:
        assert self.firmware_link is not None
        return self.firmware_link.format(id=robot_id)


@pytest.fixture(scope="session")
def rig(request: pytest.FixtureRequest) -> Rig:
    link = request.config.getoption("--firmware-link")
    if link is None:
        return Rig(hardware=False)
    ids = tuple(int(x) for x in request.config.getoption("--robot-ids").split(","))
    key = request.config.getoption("--signing-key-file")
    return Rig(True, link, request.config.getoption("--neighbour-link"), ids, Path(key) if key else None)


@pytest.fixture(autouse=True)
def _twin_only(request: pytest.FixtureRequest, rig: Rig) -> None:
    if rig.hardware and request.node.get_closest_marker("twin") is not None:
        pytest.skip("needs the twin (its ground truth, the bridge's fault injection or swarm-sil's own "
                    "processes); not available on real robots")


# ---- leak checks -------------------------------------------------------------------------------------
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
        found.append((int(entry.name), cmd.strip()))
    return found


def port_is_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@dataclass
class Used:
    """Ports a test used (checked free afterwards)."""

    ports: list[int] = field(default_factory=list)


@pytest.fixture
def used() -> Used:
    return Used()


@pytest.fixture(autouse=True)
def _nothing_left_behind(used: Used) -> Iterator[None]:
    yield
    if not sys.platform.startswith("linux"):
        return
    # A killed process leaves /proc (its environment unreadable) a moment before the kernel
    # has closed its sockets, and on a loaded machine that moment can be long: so both the
    # processes and the ports get the same grace period, and only what outlasts it is a leak.
    deadline = time.monotonic() + LEAK_GRACE_S
    left = tagged_processes()
    busy = [p for p in used.ports if not port_is_free(p)]
    while (left or busy) and time.monotonic() < deadline:
        time.sleep(0.1)
        left = tagged_processes()
        busy = [p for p in used.ports if not port_is_free(p)]
    for pid, _ in left:  # do not let one leak fail every later test
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"
    assert not busy, f"UDP ports left bound: {busy}"


# ---- models -----------------------------------------------------------------------------------------------
def _export(path: Path, seed: int, task: str = "dispersion", contract=CONTRACT_V1) -> Path:
    from hil_tests.models import make_test_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's LSTM export warning: the model is checked at batch 1 and 7
        return make_test_model(path, task, seed=seed, contract=contract)


@pytest.fixture(scope="session")
def varied_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test policy whose actions vary with what it sees."""
    return _export(tmp_path_factory.mktemp("models") / "varied.onnx", VARIED_MODEL_SEED)


@pytest.fixture(scope="session")
def forward_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test policy that drives forward (so a stop shows)."""
    return _export(tmp_path_factory.mktemp("models") / "forward.onnx", FORWARD_MODEL_SEED)


@pytest.fixture(scope="session")
def foreign_contract_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model exported for another contract (tau 0.1 s): every runtime must refuse it."""
    import dataclasses

    other = dataclasses.replace(CONTRACT_V1, tau_s=0.1)
    return _export(tmp_path_factory.mktemp("models") / "foreign.onnx", VARIED_MODEL_SEED, contract=other)


# ---- processes ----------------------------------------------------------------------------------------
class Processes:
    """Processes a test starts: own process groups, killed and reaped at teardown whatever happened."""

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


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.close()


def read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


@dataclass
class Firmware:
    """Where the runtime under test finds its robot's firmware (the bridge or a real robot)."""

    rig: Rig
    robot_ids: tuple[int, ...]
    addresses: dict[int, str]
    summary_path: Path | None = None
    signing_key_file: Path | None = None
    bridge: subprocess.Popen | None = None

    def summary(self) -> dict:
        assert self.summary_path is not None
        return json.loads(self.summary_path.read_text())


@contextlib.contextmanager
def firmware(rig: Rig, processes: Processes, used: Used, tmp_path: Path, *, signing: bool = False,
             steps: int = 100, n_robots: int = 2) -> Iterator[Firmware]:
    """The firmware side for the hardware-capable tests.

    Twin: a real-time ``swarm-sim`` process with ``n_robots`` (MAVLink; signed when asked),
    running ``steps`` ticks without waiting for runtimes, stopped at the end.  Hardware: the
    given links.
    """
    if rig.hardware:
        if signing and rig.signing_key_file is None:
            pytest.skip("this test needs --signing-key-file on real robots")
        yield Firmware(rig, rig.robot_ids, {k: rig.firmware_address(k) for k in rig.robot_ids},
                       signing_key_file=rig.signing_key_file)
        return
    from sim_bridge.sil.bridge import link_plan

    base = free_port_base(n_robots)
    used.ports += [base + k for k in range(1, n_robots + 1)]
    key_file = None
    if signing:
        key_file = tmp_path / "swarm.key"
        key_file.write_bytes(os.urandom(32))
    summary = tmp_path / "bridge.json"
    ticks = tmp_path / "bridge-ticks.jsonl"
    argv = [sys.executable, "-m", "sim_bridge.sil.cli", "--task", "dispersion", "--robots", str(n_robots),
            "--link", "mavlink", "--port-base", str(base), "--realtime", "--steps", str(steps), "--no-settle-stop",
            "--join-timeout-s", "0", "--json", str(summary), "--tick-log", str(ticks), "--quiet"]
    if key_file is not None:
        argv += ["--signing-key-file", str(key_file)]
    bridge = processes.start(argv, "bridge")
    deadline = time.monotonic() + 60.0
    while not any(line.get("event") == "ready" for line in read_jsonl(ticks)):
        assert bridge.poll() is None, f"the bridge exited: {processes.output('bridge')}"
        assert time.monotonic() < deadline, "the bridge did not get ready"
        time.sleep(0.05)
    plan = link_plan("mavlink", base, n_robots)
    fw = Firmware(rig, (1,), {k: plan.runtime_address(k) for k in range(1, n_robots + 1)}, summary, key_file, bridge)
    try:
        yield fw
    finally:
        processes.stop(bridge, signal.SIGTERM)

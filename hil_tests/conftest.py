"""The SIL / HIL suite's rig: the twin and the C firmware (default, CI), or real robots (given link addresses).

By default every test that needs nothing but the robots' links (no ``twin`` mark) runs twice:
against the twin (the bridge's Python emulation plays every robot's firmware; ids ``[twin]``)
and against robots running the reference C firmware (``[c-firmware]``: two ``swarm-fw-standin``
processes driven by a real-time twin over the physics port, signed, obeying the bring-up test
commands; started once per session, skipped without a C compiler or with ``--no-c-firmware``).
Tests marked ``twin`` need the twin's ground truth (trajectories, D_T, the bridge's fault
injection or swarm-sil's own processes) and run on the twin only::

    pytest hil_tests                      # both rigs
    pytest hil_tests -k c-firmware        # only what runs against the C firmware

Run against real robots (the tests that need the twin's ground truth skip, saying so)::

    pytest hil_tests --firmware-link can:socketcan:can0 --robot-ids 3
    pytest hil_tests --firmware-link mavlink:udpout:192.168.1.{id}:14553 --robot-ids 1,2 \\
        --signing-key swarm.key --firmware-test-commands

``--firmware-link`` may hold ``{id}`` (one address per robot; ``{id:02d}`` works too).  On
hardware the runtime under test runs on this machine against the given links; the robots'
firmware must implement the protocol (SensorFrames at 5 Hz, the 0.5 s wheel watchdog, signing
when a key is given).  ``--firmware-test-commands`` says it also obeys the bring-up test
commands (pause frames, reboot; ``docs/firmware.md``); without it the tests that need a robot
to fall silent or restart skip.

Every process a test starts carries the session's tag in its environment; after each
test no process with the tag may be alive and every UDP port the test used must be free.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from runtime.contract import CONTRACT_V1
from tests.support.policies import make_test_model
from tests.support.processes import SESSION_TAG_ENV, Processes, UsedPorts, assert_nothing_left_behind
from tests.support.rig import Rig

#: seed of the test policy whose greedy actions vary with its inputs (equivalence, faults)
VARIED_MODEL_SEED = 4
#: seed of a test policy that drives forward whatever it sees (stops are visible)
FORWARD_MODEL_SEED = 1


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("hil", "hardware in the loop (default: the twin)")
    group.addoption("--firmware-link", default=None, metavar="ADDR",
                    help="the robots' firmware link (may contain {id}); given, the suite runs against real robots")
    group.addoption("--neighbour-link", default=None, metavar="ADDR", help="the robots' neighbour link (hardware)")
    group.addoption("--robot-ids", default="1", metavar="IDS", help="robot ids on the hardware links, e.g. 1,2,3")
    # --signing-key as in every swarm-* command; --signing-key-file is its spelling before 0.2.0 (one more release)
    group.addoption("--signing-key", "--signing-key-file", dest="signing_key", default=None, metavar="FILE",
                    help="the swarm key of the hardware links (swarm-keygen makes one)")
    group.addoption("--firmware-test-commands", action="store_true",
                    help="the robots' firmware obeys the bring-up test commands (pause frames, reboot)")
    group.addoption("--no-c-firmware", action="store_true",
                    help="run the link tests against the twin only, not also against the C firmware's robots")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "twin: needs the twin's ground truth (trajectory, D_T); skipped on real robots")
    os.environ.setdefault(SESSION_TAG_ENV, uuid.uuid4().hex)


#: the rigs a link test runs against when no robots are given
RIGS = ("twin", "c-firmware")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test that needs only the links (no ``twin`` mark) runs on every rig of :data:`RIGS`."""
    config = metafunc.config
    if "rig" not in metafunc.fixturenames or config.getoption("--firmware-link") is not None:
        return
    if metafunc.definition.get_closest_marker("twin") is not None:
        return
    rigs = RIGS[:1] if config.getoption("--no-c-firmware") else RIGS
    metafunc.parametrize("rig", rigs, indirect=True, scope="session")


@pytest.fixture(scope="session")
def rig(request: pytest.FixtureRequest) -> Rig:
    link = request.config.getoption("--firmware-link")
    if link is None:
        if getattr(request, "param", "twin") == "c-firmware":
            return request.getfixturevalue("c_firmware_rig")
        return Rig(hardware=False)
    ids = tuple(int(x) for x in request.config.getoption("--robot-ids").split(","))
    key = request.config.getoption("signing_key")
    return Rig(True, link, request.config.getoption("--neighbour-link"), ids, Path(key) if key else None,
               test_commands=request.config.getoption("--firmware-test-commands"), name="hardware")


@pytest.fixture(scope="session")
def c_firmware_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    """Two robots running the reference C firmware, driven by a real-time twin, for the whole session.

    Signed (a swarm key of the session), obeying the test commands; their processes carry a tag
    of their own, so the per-test leak check does not count them.
    """
    from sim_bridge.sil.fitl.standin import StandinSwarm
    from sim_bridge.sil.fitl.firmware_build import compiler
    from tests.support.keys import write_key_file

    if compiler() is None:
        pytest.skip("no C compiler on this machine: the C firmware's robots cannot be built")
    work = tmp_path_factory.mktemp("c-firmware-robots")
    key = write_key_file(work / "swarm.key")
    env = {**os.environ, SESSION_TAG_ENV: os.environ[SESSION_TAG_ENV] + ".rig", "PYTHONUNBUFFERED": "1"}
    with StandinSwarm(work, 2, key_file=key, test_commands=True, env=env) as robots:
        yield Rig(True, robots.firmware_link, None, (1, 2), key, test_commands=True, name="c-firmware")


@pytest.fixture(autouse=True)
def _twin_only(request: pytest.FixtureRequest, rig: Rig) -> None:
    if rig.hardware and request.node.get_closest_marker("twin") is not None:
        pytest.skip("needs the twin (its ground truth, the bridge's fault injection or swarm-sil's own "
                    "processes); not available on real robots")


# ---- leak checks -------------------------------------------------------------------------------------
@pytest.fixture
def used() -> UsedPorts:
    """Ports the test used: each must be free again after it."""
    return UsedPorts()


@pytest.fixture(autouse=True)
def _nothing_left_behind(used: UsedPorts) -> Iterator[None]:
    yield
    if sys.platform.startswith("linux"):
        assert_nothing_left_behind(used.ports)


# ---- models -----------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def varied_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test policy whose actions vary with what it sees."""
    return make_test_model(tmp_path_factory.mktemp("models") / "varied.onnx", seed=VARIED_MODEL_SEED)


@pytest.fixture(scope="session")
def forward_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test policy that drives forward (so a stop shows)."""
    return make_test_model(tmp_path_factory.mktemp("models") / "forward.onnx", seed=FORWARD_MODEL_SEED)


@pytest.fixture(scope="session")
def foreign_contract_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model exported for another contract (tau 0.1 s): every runtime must refuse it."""
    other = dataclasses.replace(CONTRACT_V1, tau_s=0.1)
    return make_test_model(tmp_path_factory.mktemp("models") / "foreign.onnx", seed=VARIED_MODEL_SEED,
                           contract=other)


# ---- processes ----------------------------------------------------------------------------------------
@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    """Processes the test starts (outputs under ``tmp_path``), killed and reaped at teardown."""
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.close()

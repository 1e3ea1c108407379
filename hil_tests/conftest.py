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
    group.addoption("--signing-key-file", default=None, metavar="FILE", help="MAVLink signing key of the hardware links")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "twin: needs the twin's ground truth (trajectory, D_T); skipped on real robots")
    os.environ.setdefault(SESSION_TAG_ENV, uuid.uuid4().hex)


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

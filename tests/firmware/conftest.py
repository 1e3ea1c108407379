"""Fixtures for the reference C firmware's tests: its programs, built once per session (or skipped).

Every test here runs the real C code: the library through ``swarm-fw-fuzz`` (probe, replay,
fuzz) or the stand-in robot process ``swarm-fw-standin``.  Without a C compiler they skip.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from sim_bridge.sil.firmware_build import FUZZ, FUZZ_SANITIZED, STANDIN
from tests.support.firmware import built
from tests.support.processes import Processes


@pytest.fixture(scope="session")
def standin_program() -> Path:
    return built(STANDIN)


@pytest.fixture(scope="session")
def probe_program() -> Path:
    return built(FUZZ)


@pytest.fixture(scope="session")
def sanitized_program() -> Path:
    return built(FUZZ_SANITIZED)


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.close()

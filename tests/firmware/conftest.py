"""Fixtures for the reference C firmware's tests: its programs, built once per session (or skipped).

Every test here runs the real C code: the library through ``swarm-fw-fuzz`` (probe, replay,
fuzz) or the stand-in robot process ``swarm-fw-standin``.  Without a C compiler they skip.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from sim_bridge.sil.fitl.firmware_build import FUZZ, FUZZ_SANITIZED, STANDIN
from tests.support.firmware import built
from tests.support.network import udp_port_is_free
from tests.support.processes import LEAK_GRACE_S, Processes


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


@pytest.fixture
def used_ports() -> Iterator[list[int]]:
    """UDP ports a test used: each must be free again after it (nothing it started still holds one)."""
    import time

    ports: list[int] = []
    yield ports
    deadline = time.monotonic() + LEAK_GRACE_S
    while any(not udp_port_is_free(p) for p in ports) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert all(udp_port_is_free(p) for p in ports), f"UDP ports left bound: {[p for p in ports if not udp_port_is_free(p)]}"

"""Fixtures every test package shares."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def shipped_c_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped dispersion policy as a C export folder (``swarm-export --target c99``), built once."""
    from export.c99.toolchain import find_host_compiler
    from runtime.policy import shipped_model_path
    from tests.support.c99 import make_c_export

    if find_host_compiler() is None:
        pytest.skip("needs a host C compiler (cc, gcc or clang) to build a C export")
    return make_c_export(shipped_model_path("dispersion"), tmp_path_factory.mktemp("c99") / "dispersion").folder

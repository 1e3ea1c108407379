"""Run a ``swarm-*`` console script of this checkout as its pyproject.toml entry point says.

The integrator's editable install may predate a script added on a branch (it is not on PATH
yet), so tests start ``python -c 'from MODULE import FUNC; ...'`` instead of the installed file:
the same function the installed script calls, with the same argv.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def console_scripts() -> dict[str, str]:
    """name -> ``module:function``, from pyproject.toml's ``[project.scripts]``."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        return dict(tomllib.load(f)["project"]["scripts"])


def script_argv(name: str, *args: str, python: str | None = None) -> list[str]:
    """The command line that runs console script ``name`` with ``args`` under ``python``."""
    module, _, function = console_scripts()[name].partition(":")
    code = f"import sys; from {module} import {function} as main; sys.exit(main(sys.argv[1:]))"
    return [python or sys.executable, "-c", code, *args]

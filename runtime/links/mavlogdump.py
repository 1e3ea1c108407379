"""pymavlink's own tools on swarm traffic: the ``swarm`` dialect made known to ``mavutil``.

pymavlink finds a dialect by name, as the module ``pymavlink.dialects.v20.<name>``; the swarm
dialect lives in this package (:mod:`runtime.links.dialect.swarm`), so ``mavutil`` and
``mavlogdump.py --dialect swarm`` cannot find it on their own.  Two ways in:

* the command line, every ``mavlogdump.py`` option accepted::

      python -m runtime.links.mavlogdump run.tlog
      python -m runtime.links.mavlogdump --types SWARM_* --show-source run.tlog

* Python: register, then use ``mavutil`` as usual::

      from runtime.links.mavlogdump import register_swarm_dialect
      register_swarm_dialect()
      from pymavlink import mavutil
      log = mavutil.mavlink_connection("run.tlog", dialect="swarm")

Registering only adds the module under that name in this process (``sys.modules`` and the
``pymavlink.dialects.v20`` package); nothing is written into pymavlink's installation.
"""

from __future__ import annotations

import os
import runpy
import sys
from types import ModuleType

__all__ = ["DIALECT_NAME", "register_swarm_dialect", "main"]

#: the name ``mavutil`` knows the swarm dialect by once registered
DIALECT_NAME = "swarm"


def register_swarm_dialect() -> ModuleType:
    """Make ``mavutil`` find the swarm dialect as ``dialect="swarm"`` (MAVLink 2); returns the module."""
    import pymavlink.dialects.v20 as v20

    from runtime.links.dialect import swarm

    os.environ["MAVLINK20"] = "1"  # mavutil picks the v20 dialect package only with it
    sys.modules[f"pymavlink.dialects.v20.{DIALECT_NAME}"] = swarm
    setattr(v20, DIALECT_NAME, swarm)
    return swarm


def main(argv: list[str] | None = None) -> None:
    """Run pymavlink's ``mavlogdump`` with ``--dialect swarm`` (unless another ``--dialect`` is given)."""
    args = list(sys.argv[1:] if argv is None else argv)
    register_swarm_dialect()
    os.environ.setdefault("MAVLINK_DIALECT", DIALECT_NAME)  # what mavutil loads when it is imported
    if not any(a == "--dialect" or a.startswith("--dialect=") for a in args):
        args = ["--dialect", DIALECT_NAME, *args]
    sys.argv = ["mavlogdump.py", *args]
    runpy.run_module("pymavlink.tools.mavlogdump", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()

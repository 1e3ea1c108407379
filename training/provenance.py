"""Where a trained model came from: the source commit it was trained at.

``source_commit()`` is ``git rev-parse HEAD`` of the checkout the toolkit is imported from,
with ``+dirty`` when a tracked file of the code that decides the weights (``runtime/``,
``sim_bridge/``, ``training/``; not the shipped ``runtime/models/``) differs from that commit (the weights then come from code no
commit holds), or ``"unknown"`` outside a git checkout (an installed wheel).  Training takes
it when a run starts and writes it into ``model.pt`` (key ``commit``); ``swarm-export`` carries it into the ONNX
metadata through the training summary, and ``scripts/verify_shipped.py`` reports it.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

__all__ = ["source_commit"]

_ROOT = Path(__file__).resolve().parent.parent
#: the code that decides what a training run produces (shipped model files are not code)
_CODE = ("runtime", "sim_bridge", "training", ":(exclude)runtime/models")


def source_commit() -> str:
    def git(*args: str) -> str:
        out = subprocess.run(["git", "-C", str(_ROOT), *args], capture_output=True, text=True, timeout=10, check=True)
        return out.stdout.strip()

    try:
        sha = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", *_CODE))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{sha}+dirty" if dirty else sha

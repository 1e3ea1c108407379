"""C exports for tests (``swarm-export --target c99``), with checks small enough for a test's time.

The export's own checks run on few windows here; the tests that prove parity and feature
equality run them at full size themselves (tests/export/test_c99.py).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from export.c99.exporter import C99Options, C99Result, export_c99

__all__ = ["QUICK_OPTIONS", "make_c_export", "have_make", "have_arm_gcc"]

#: what a test export checks itself: a few hundred windows and inputs, a short timing run
QUICK_OPTIONS = C99Options(windows=300, feature_inputs=300, timing_decisions=2000)


def make_c_export(source: Path, folder: Path, *, quantize: str = "none", swarm_key: bytes | None = None,
                  force: bool = False) -> C99Result:
    """Export ``source`` (a model.pt or an .onnx) to ``folder`` with :data:`QUICK_OPTIONS`."""
    options = C99Options(quantize=quantize, force=force, windows=QUICK_OPTIONS.windows,
                         feature_inputs=QUICK_OPTIONS.feature_inputs, timing_decisions=QUICK_OPTIONS.timing_decisions,
                         swarm_key=swarm_key)
    return export_c99(Path(source), Path(folder), options)


def have_make() -> bool:
    return shutil.which("make") is not None


def have_arm_gcc() -> bool:
    if shutil.which("arm-none-eabi-gcc") is None:
        return False
    return subprocess.run(["arm-none-eabi-gcc", "--version"], capture_output=True).returncode == 0

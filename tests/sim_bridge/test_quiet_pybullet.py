"""No command prints pybullet's "pybullet build time" banner; what else the import prints is kept."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BANNER = "pybullet build time"


def _python(code: str, *, path: Path | None = None) -> subprocess.CompletedProcess:
    env = None if path is None else {**os.environ, "PYTHONPATH": f"{path}{os.pathsep}{ROOT}"}  # a stand-in first
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env=env)


def test_the_real_pybullet_banner_is_gone_from_stdout_and_stderr():
    plain = _python("import pybullet")
    assert BANNER in plain.stdout + plain.stderr, "pybullet no longer prints its banner: this test proves nothing"
    twin = _python("""
        from sim_bridge.world.env import EnvConfig, SwarmEnv
        with SwarmEnv(EnvConfig(task="dispersion", n_robots=3)) as env:
            env.reset(seed=0)
        print("done")
    """)
    assert twin.returncode == 0, twin.stderr
    assert twin.stdout == "done\n" and BANNER not in twin.stderr


def test_only_the_banner_is_dropped_and_import_errors_still_surface(tmp_path):
    # a stand-in extension: prints the banner and other lines from C (fd 1 and 2, C-buffered), then fails
    (tmp_path / "pybullet.py").write_text(textwrap.dedent("""
        import ctypes, os
        libc = ctypes.CDLL(None)
        libc.printf(b"pybullet build time: Jan 1 2000\\n")
        libc.printf(b"a line of its own\\n")
        os.write(2, b"pybullet build time: Jan 1 2000\\nwarning: something real\\n")
        if os.environ.get("FAIL_IMPORT"):
            raise ImportError("the extension could not load")
        VALUE = 42
    """))
    ok = _python("""
        print("before", flush=True)
        from sim_bridge.world.quiet_pybullet import import_pybullet
        print(import_pybullet().VALUE)
    """, path=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout == "before\na line of its own\n42\n"
    assert ok.stderr == "warning: something real\n"
    failed = _python("""
        import os
        os.environ["FAIL_IMPORT"] = "1"
        from sim_bridge.world.quiet_pybullet import import_pybullet
        try:
            import_pybullet()
        except ImportError as exc:
            print("refused:", exc)
    """, path=tmp_path)
    assert failed.stdout.endswith("refused: the extension could not load\n")
    assert "warning: something real" in failed.stderr and BANNER not in failed.stdout + failed.stderr

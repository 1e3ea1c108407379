"""Ctrl-C or SIGTERM on swarm-sil keeps the run so far: the report, the JSON and the figure, marked partial."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from sim_bridge.sil.config import free_port_base
from tests.support.scripts import script_argv


@pytest.mark.slow
@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_an_interrupted_sil_run_reports_the_ticks_it_ran(tmp_path, signum, code):
    argv = script_argv("swarm-sil", "--robots", "3", "--steps", "2000", "--no-settle-stop",
                       "--port-base", str(free_port_base(3)), "--json", "sil.json", "--figure", "sil.png")
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(12)  # the runtimes join and some ticks run
        assert not (tmp_path / "sil.json").exists()  # nothing is written before the run ends
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err[-2000:]
    report = json.loads((tmp_path / "sil.json").read_text())
    assert report["partial"] is True and 0 < report["interrupted_at_tick"] < 2000
    assert report["ok"] is False and report["steps"] > 0
    assert (tmp_path / "sil.png").stat().st_size > 0
    assert out.startswith(f"PARTIAL: interrupted at tick {report['interrupted_at_tick']}")
    assert "swarm-sil: dispersion, 3 robots" in out and "report: sil.json (partial)" in out
    assert err.strip().splitlines()[-1] == "swarm-sil: interrupted; every process was stopped"

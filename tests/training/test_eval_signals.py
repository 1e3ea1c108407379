"""Ctrl-C or SIGTERM on swarm-eval keeps what finished: the table and the JSON, marked partial."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
import time

import pytest

from runtime.cli_args import EXIT_INTERRUPTED, EXIT_TERMINATED
from tests.support.scripts import script_argv


def _stop_after_some_tests(argv: list[str], signum: int, cwd, at_least: int = 3):
    """Start swarm-eval, send ``signum`` once its progress bar shows ``at_least`` tests done."""
    proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err = bytearray()

    def read_stderr() -> None:
        for chunk in iter(lambda: proc.stderr.read1(4096), b""):
            err.extend(chunk)

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            done = [int(k) for k in re.findall(rb"\| *(\d+)/\d+ \[", bytes(err))]
            if done and max(done) >= at_least:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the evaluation ended before it could be interrupted"
        proc.send_signal(signum)
        sent = time.monotonic()
        out = proc.stdout.read()
        proc.wait(timeout=60)
        stopped_s = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    return proc.returncode, out.decode(), bytes(err).decode(errors="replace"), stopped_s


@pytest.mark.slow
@pytest.mark.parametrize("signum, code, jobs", [(signal.SIGTERM, EXIT_TERMINATED, 1), (signal.SIGINT, EXIT_INTERRUPTED, 2)])
def test_an_interrupted_evaluation_writes_the_tests_it_finished(tmp_path, signum, code, jobs):
    argv = script_argv("swarm-eval", "--model", "rule:dispersion", "--baseline", "none", "--robots", "3-9",
                       "--tests", "20", "--seeds", "1-3", "--jobs", str(jobs), "--json", "eval.json")
    returncode, out, err, stopped_s = _stop_after_some_tests(argv, signum, tmp_path)
    assert returncode == code, err[-2000:]
    assert stopped_s < 20, "the queued tests were waited for"
    assert "Traceback" not in err and "Exception in thread" not in err
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["partial"] is True and 3 <= report["tests_done"] < report["tests_planned"] == 7 * 20 * 3
    assert len(report["tests"]) == report["tests_done"]
    assert sum(cell["tests"] for cell in report["cells"]) == report["tests_done"]
    assert f"PARTIAL: {report['tests_done']} of {report['tests_planned']} tests" in out
    assert "final D_T/n per size" in out  # the table of what finished
    stopped = "terminated (SIGTERM)" if signum == signal.SIGTERM else "interrupted"
    assert err.strip().splitlines()[-1].endswith(
        f"swarm-eval: {stopped} after {report['tests_done']} of {report['tests_planned']} tests")

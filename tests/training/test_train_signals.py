"""swarm-train stopped by SIGINT, SIGTERM or SIGKILL leaves files that agree, and resumes from them.

After any stop ``model.pt`` (``episodes_done``), ``metrics.csv`` (its rows) and ``checkpoint.pt``
say the same episodes, and ``--resume`` plays on from there with ``metrics.csv`` continuing the
same rows.  SLURM, systemd and ``docker stop`` send SIGTERM: it must stop the run as Ctrl-C does.
"""

from __future__ import annotations

import csv
import io
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import torch

from runtime.cli_args import EXIT_INTERRUPTED, EXIT_TERMINATED
from training.config import config_from_mapping
from training.runner import Trainer

CONFIG = "\n".join([
    'task = "dispersion"', "seed = 3",
    "[[stages]]", "robots = 3", "episodes = 60", "steps_per_episode = 30",
    "initial_temperature = 1.0", "learning_rate = 0.001",
    "[learner]", "batch_size = 32", 'optimizer = "adam"',
    "[replay]", "capacity = 20000",
    "[runner]", "checkpoint_every_episodes = 3",  # an interrupt mostly lands between checkpoints
])


def _rows(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO((out / "metrics.csv").read_text())))


def _agree(out: Path) -> int:
    """The episodes model.pt, metrics.csv and checkpoint.pt say, asserting they say the same."""
    model = torch.load(out / "model.pt", weights_only=True)
    checkpoint = torch.load(out / "checkpoint.pt", weights_only=False)
    rows = _rows(out)
    assert model["partial"] is True
    assert model["episodes_done"] == len(rows) == checkpoint["next_episode"], (
        f"model.pt {model['episodes_done']}, metrics.csv {len(rows)}, checkpoint {checkpoint['next_episode']}")
    return len(rows)


@pytest.mark.slow
@pytest.mark.parametrize("signum, code", [(signal.SIGINT, EXIT_INTERRUPTED), (signal.SIGTERM, EXIT_TERMINATED),
                                          (signal.SIGKILL, -signal.SIGKILL)])
def test_a_stopped_run_leaves_agreeing_files_and_resumes_from_them(tmp_path, signum, code):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(CONFIG)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "training.cli", "--config", str(cfg), "--out", str(out), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "metrics.csv").exists() and len(rows := _rows(out)) >= 3:  # the first checkpoint
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        episode_s = float(rows[-1]["wall_s"]) / len(rows)
        time.sleep(1.5 * episode_s)  # into the 5th episode: the 4th done, the next checkpoint after the 6th
        os.kill(proc.pid, signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err
    if signum != signal.SIGKILL:
        stopped = "terminated (SIGTERM)" if signum == signal.SIGTERM else "interrupted"
        assert err.strip().splitlines()[-1].startswith(f"swarm-train: {stopped}; partial model: ")
        assert err.strip().endswith("continue with --resume") and "Traceback" not in err
        before = _agree(out)  # a clean stop: the files agree as it left them
    rows_before = _rows(out)

    config = config_from_mapping(tomllib.loads(CONFIG))
    resumed = Trainer(config, out, resume=True)
    at = _agree(out)  # the resume makes them agree whatever the kill interrupted
    if signum != signal.SIGKILL:
        assert at == before
    assert at >= 3 and resumed.next_episode == at
    assert resumed.run(max_episodes=2) is None
    after = _agree(out)
    assert after == at + 2
    rows = _rows(out)
    assert [r["episode"] for r in rows] == [str(k) for k in range(1, after + 1)]  # no gap, no repeat
    stable = [k for k in rows[0] if k != "wall_s"]
    kept = min(at, len(rows_before))  # the resumed run's rows continue the stopped run's, bit for bit
    assert [[r[k] for k in stable] for r in rows[:kept]] == [[r[k] for k in stable] for r in rows_before[:kept]]

"""``swarm-eval --animation`` (and the animation writer it shares with ``swarm-sil``), and swarm-eval's progress bar."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from runtime.errors import ConfigError
from sim_bridge.world.animation import AnimationConfig, check_animation_path, frame_ticks, write_animation
from training.cli import eval_main

EVAL = ["--model", "rule:dispersion", "--robots", "4,5", "--tests", "2", "--max-steps", "40", "--baseline", "none"]


def test_swarm_eval_animates_the_first_test_of_the_table_as_a_gif(tmp_path, capsys):
    from PIL import Image

    gif, table = tmp_path / "eval.gif", tmp_path / "eval.json"
    assert eval_main([*EVAL, "-q", "--json", str(table), "--animation", str(gif)]) == 0
    out = capsys.readouterr().out
    first = json.loads(table.read_text())["tests"][0]  # the table's first test: n = 4, test 1
    assert first["n"] == 4 and first["test"] == 0
    assert (f"wrote {gif} (n=4, seed 0, test 1, faults none: D_T/n {first['initial_discrepancy_per_robot']:.2f} -> "
            f"{first['final_discrepancy_per_robot']:.2f})") in out
    with Image.open(gif) as im:
        frames, size = im.n_frames, im.size
        im.seek(frames - 1)
        last = np.asarray(im.convert("L"))
    # one frame per recorded tick: the start and every step the test ran
    steps = first["steps_to_end"] + 10 if first["settled"] else first["steps_to_end"]
    assert frames == steps + 1
    assert size == (AnimationConfig().width_px, AnimationConfig().height_px)
    assert (last < 40).sum() > 4 * 50, "the last frame shows no robots"
    with capsys.disabled():
        print(f"\nswarm-eval animation: {gif} ({gif.stat().st_size} bytes, {frames} frames)")


def test_an_animation_of_an_unknown_kind_is_refused_before_the_evaluation(tmp_path, capsys):
    assert eval_main([*EVAL, "--animation", str(tmp_path / "eval.avi")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"swarm-eval: error: --animation {tmp_path / 'eval.avi'}: unknown file kind '.avi'; give one of .gif, .mp4"]
    assert eval_main([*EVAL, "--animation", str(tmp_path / "no-such-folder" / "eval.gif")]) == 2
    assert "folder" in capsys.readouterr().err


def test_mp4_without_ffmpeg_is_refused_naming_gif(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shutil, "which", lambda name, *a, **k: None)
    assert eval_main([*EVAL, "--animation", str(tmp_path / "eval.mp4")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MP4 needs the ffmpeg program" in err[0] and ".gif is available" in err[0]


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="no ffmpeg on this machine")
def test_mp4_with_ffmpeg(tmp_path):
    traj = np.zeros((5, 3, 3))
    traj[:, :, 0] = np.arange(3) * 0.2
    out = write_animation(traj, tmp_path / "a.mp4", task="dispersion")
    assert out.stat().st_size > 1000


def test_long_episodes_are_subsampled_to_the_frame_budget_keeping_start_and_end():
    ticks = frame_ticks(1001, 150)
    assert len(ticks) == 150 and ticks[0] == 0 and ticks[-1] == 1000
    assert list(frame_ticks(7, 150)) == list(range(7))
    with pytest.raises(ConfigError, match=r"give one of \.gif, \.mp4"):
        check_animation_path("run.webm")


def test_swarm_eval_shows_tests_done_of_total_with_an_eta_on_stderr_and_nothing_with_quiet(capsys):
    assert eval_main(EVAL) == 0
    err = capsys.readouterr().err
    assert "swarm-eval dispersion" in err and "4/4" in err and "0/4" in err
    assert re.search(r"\[\d\d:\d\d<\d\d:\d\d, +[\d.]+(test/s|s/test)\]", err), err  # [elapsed<remaining, rate]
    assert eval_main([*EVAL, "-q"]) == 0
    assert capsys.readouterr().err == ""

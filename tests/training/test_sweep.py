"""swarm-sweep: plans refused in one line before anything runs; a real sweep on a local Ray with 2 CPUs;
failed runs recorded while the others go on; a re-run skips what is done."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from runtime.cli_args import EXIT_REFUSED
from tests.support.network import free_udp_port
from training.sweep import EvaluationPlan, SweepPlan, plan_from_mapping, run_sweep, summarise
from training.sweep_cli import main as sweep_main

ROOT = Path(__file__).resolve().parents[2]
TINY_SWEEP = ROOT / "training" / "sweeps" / "tiny.toml"


@pytest.fixture(scope="module", autouse=True)
def _no_ray_left_running():
    """A sweep starts a local Ray in this process; stop it so no Ray process outlives these tests."""
    yield
    import sys

    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def _one_line_refusal(capsys, argv: list[str], *words: str) -> str:
    assert sweep_main(argv) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("swarm-sweep: error: "), err
    for word in words:
        assert word in err, (word, err)
    return err


def test_a_sweep_file_with_an_unknown_key_is_refused_naming_the_closest_valid_one(tmp_path, capsys):
    sweep = tmp_path / "s.toml"
    sweep.write_text('tasks = ["chain"]\nprestes = ["fast"]\n')
    _one_line_refusal(capsys, [str(sweep), "--out", str(tmp_path / "out")], "'prestes'", "'presets'")
    sweep.write_text('tasks = ["chain"]\n[evaluation]\nseed = [1]\n')
    _one_line_refusal(capsys, [str(sweep), "--out", str(tmp_path / "out")], "'seed'", "'seeds'")
    assert not (tmp_path / "out").exists()  # nothing ran, nothing was written


def test_an_unknown_task_or_preset_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "out"
    _one_line_refusal(capsys, ["--tasks", "dispersion,flocking", "--out", str(out)], "'flocking'", "chain")
    _one_line_refusal(capsys, ["--tasks", "chain", "--presets", "fastest", "--out", str(out)], "'fastest'", "fast", "tiny")
    sweep = tmp_path / "s.toml"
    sweep.write_text('tasks = ["chain"]\n[evaluation]\nfaults = ["stormy"]\n')
    _one_line_refusal(capsys, [str(sweep), "--out", str(out)], "'stormy'")
    _one_line_refusal(capsys, ["--out", str(out)], "--tasks")
    assert not out.exists()


def test_an_unreachable_ray_address_is_refused_within_ten_seconds(tmp_path, capsys):
    started = time.monotonic()
    _one_line_refusal(capsys, ["--tasks", "chain", "--presets", "tiny", "--seeds", "1", "--out", str(tmp_path / "o"),
                               "--ray", f"127.0.0.1:{free_udp_port()}"], "cannot reach a Ray cluster", "ray start --head")
    assert time.monotonic() - started < 10.0
    _one_line_refusal(capsys, ["--tasks", "chain", "--out", str(tmp_path / "o"), "--ray", "nonsense"], "HOST:PORT")


def test_plans_from_mappings_take_ranges_and_lists():
    plan = plan_from_mapping({"tasks": "dispersion,chain", "seeds": "1-3", "evaluation": {"seeds": [7], "robots": "4"}})
    assert plan.tasks == ("dispersion", "chain") and plan.seeds == (1, 2, 3) and plan.presets == ("fast",)
    assert plan.evaluation == EvaluationPlan(seeds=(7,), robots=(4,))
    assert len(plan.runs()) == 6


@pytest.mark.slow
def test_the_tiny_sweep_of_every_task_on_a_local_ray_with_two_cpus(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = sweep_main([str(TINY_SWEEP), "--out", str(out), "--cpus", "2"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    summary = json.loads((out / "sweep_summary.json").read_text())
    rows = {r["task"]: r for r in summary["rows"]}
    assert set(rows) == {"dispersion", "square_lattice", "aggregation", "chain"}
    for row in rows.values():
        assert row["done"] == 3 and row["failed"] == []
        scores = list(row["scores"].values())
        assert row["best_score"] == min(scores) and row["mean_score"] == pytest.approx(sum(scores) / 3)
    for task in rows:
        for seed in (1, 2, 3):
            folder = out / task / "tiny" / f"seed-{seed}"
            assert (folder / "model.pt").is_file() and (folder / "eval.json").is_file()
            assert json.loads((folder / "status.json").read_text())["status"] == "done"
    assert (out / "sweep_summary.png").stat().st_size > 1000 and "| chain | tiny | 3/3 |" in (out / "sweep_summary.md").read_text()
    # again: every run is skipped (no training, no Ray), the same summary
    started = time.monotonic()
    assert sweep_main([str(TINY_SWEEP), "--out", str(out), "--cpus", "2"]) == 0
    assert "skipped (done before)" in capsys.readouterr().out and time.monotonic() - started < 30
    assert json.loads((out / "sweep_summary.json").read_text())["rows"] == summary["rows"]


@pytest.mark.slow
def test_a_failed_run_is_recorded_and_the_others_go_on(tmp_path):
    # square_lattice cannot be evaluated with 3 robots: those runs fail after training, dispersion's do not
    plan = SweepPlan(tasks=("dispersion", "square_lattice"), presets=("tiny",), seeds=(1,),
                     evaluation=EvaluationPlan(seeds=(100,), robots=(3,), tests=1, max_steps=30))
    results = run_sweep(plan, tmp_path, num_cpus=2)
    by_task = {r.task: r for r in results}
    assert by_task["dispersion"].status == "done" and by_task["dispersion"].score is not None
    failed = by_task["square_lattice"]
    assert failed.status == "failed" and "cannot use 3 robots" in failed.error
    status = json.loads((tmp_path / "square_lattice" / "tiny" / "seed-1" / "status.json").read_text())
    assert status["status"] == "failed" and status["error"] == failed.error
    rows = {r["task"]: r for r in summarise(results)}
    assert rows["square_lattice"]["failed"] == [1] and rows["dispersion"]["done"] == 1
    # again: the done run is skipped, the failed one is tried again (and fails again)
    again = {r.task: r for r in run_sweep(plan, tmp_path, num_cpus=2)}
    assert again["dispersion"].skipped and not again["square_lattice"].skipped
    assert again["square_lattice"].status == "failed"

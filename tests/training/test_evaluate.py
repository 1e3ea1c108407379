"""swarm-eval over seeds, fault profiles, sizes and the guard, beside the rule baseline and the paper."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.cli_args import parse_int_list
from runtime.errors import ConfigError
from runtime.guard import GuardConfig
from runtime.rules import load_rule
from training.cli import eval_main
from training.evaluate import EvalConfig, GridConfig, evaluate_grid, run_test, runaway_robots, summarise_cells


def test_int_lists_take_ranges_and_single_values_and_refuse_anything_else():
    assert parse_int_list("3-9,20,50", "--robots") == (3, 4, 5, 6, 7, 8, 9, 20, 50)
    assert parse_int_list("5,1-3", "--seeds") == (1, 2, 3, 5)
    for bad in ("", "1-", "a", "5-3", "1,,2", "-1"):
        with pytest.raises(ConfigError, match="--seeds must be integers >= 0 like"):
            parse_int_list(bad, "--seeds")


def test_a_runaway_is_a_robot_that_ends_beyond_two_metres_of_everyone():
    start = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3], [5.0, 5.0]])
    final = start.copy()
    assert runaway_robots(start, final).tolist() == [False] * 4  # robot 3 started alone and stayed
    final[0] = [-2.5, 0.0]  # left the swarm
    final[3] = [5.5, 5.5]  # started alone, drifted 0.7 m: not "driving off"
    assert runaway_robots(start, final).tolist() == [True, False, False, False]
    final[3] = [9.0, 9.0]  # started alone and drove off
    assert runaway_robots(start, final).tolist() == [True, False, False, True]
    # a robot the fault model failed cannot drive: it is left behind, not a runaway
    assert runaway_robots(start, final, np.array([False, True, True, True])).tolist() == [False, False, False, True]


def test_the_rule_baseline_disperses_and_settles_without_collisions_or_runaways():
    rule = load_rule("rule:dispersion")
    results = [run_test(rule, EvalConfig(task="dispersion", seed=11), 5, k) for k in range(2)]
    for r in results:
        assert r.settled and r.final_discrepancy_per_robot < 1.0 < r.initial_discrepancy_per_robot
        assert r.collisions == 0 and r.runaway_robots == 0


def test_the_guard_in_evaluation_overrides_the_policy_and_counts_it():
    class Backward:
        def act_batch(self, windows):
            return np.full(windows.shape[0], 2, dtype=np.int64)

    # robots that back into each other: with a 0.5 m obstacle distance the guard stops them
    free = run_test(Backward(), EvalConfig(task="dispersion", seed=2, max_steps=40), 4, 0)
    guarded = run_test(Backward(), EvalConfig(task="dispersion", seed=2, max_steps=40, guard=GuardConfig(obstacle_distance_m=0.5)), 4, 0)
    assert free.guard_stops == 0 and guarded.guard_stops > 0
    assert guarded.final_discrepancy_per_robot != free.final_discrepancy_per_robot


def test_grid_results_do_not_depend_on_the_number_of_jobs():
    grid = GridConfig(task="chain", seeds=(1, 2), faults=("none", "mild"), robots=(3, 4), tests=1, max_steps=60, guards=(False, True))
    specs = {"policy": "rule:chain", "rule": "rule:chain:spacing_m=0.3"}
    one = evaluate_grid(specs, grid, jobs=1)
    two = evaluate_grid(specs, grid, jobs=2)
    assert len(one) == 2 * 2 * 2 * 2 * 2
    assert [(r.policy, r.faults, r.guarded, r.run_seed, r.n, r.test, r.final_discrepancy_per_robot) for r in one] == \
           [(r.policy, r.faults, r.guarded, r.run_seed, r.n, r.test, r.final_discrepancy_per_robot) for r in two]
    cells = summarise_cells("chain", one)
    assert len(cells) == 2 * 2 * 2 * 2
    c = cells[0]
    assert c.seeds == 2 and c.tests == 2 and c.paper["final_discrepancy_per_robot"] == 0.35
    finals = [r.final_discrepancy_per_robot for r in one if (r.policy, r.faults, r.guarded, r.n) == ("policy", "none", False, 3)]
    assert c.final_discrepancy_per_robot == pytest.approx(np.mean(finals))
    assert c.sd_over_seeds == pytest.approx(np.std(finals))  # one test per seed: sd over seeds = sd over tests


def test_swarm_eval_writes_the_policy_the_rule_and_the_paper_in_one_table_json_and_figure(tmp_path, capsys):
    out, fig = tmp_path / "e.json", tmp_path / "e.png"
    code = eval_main(["--model", "rule:dispersion:spacing_m=0.3", "--task", "dispersion", "--robots", "3,4", "--tests", "1",
                      "--seeds", "0-1", "--faults", "none,mild", "--max-steps", "80", "--json", str(out), "--figure", str(fig),
                      "--quiet"])
    assert code == 0
    text = capsys.readouterr().out
    assert "rule" in text and "paper" in text and "<=rule" in text
    data = json.loads(out.read_text())
    assert {c["policy"] for c in data["cells"]} == {"policy", "rule"}
    assert {(c["faults"], c["n"]) for c in data["rows"]} == {("none", 3), ("none", 4), ("mild", 3), ("mild", 4)}
    assert data["models"]["rule"]["path"] == "rule:dispersion" and "runaway" in data["definitions"]
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--model", "rule:swarming"], "rules: rule:aggregation, rule:chain, rule:dispersion, rule:square_lattice"),
        (["--model", "rule:chain", "--seeds", "1-x"], "--seeds must be integers >= 0 like"),
        (["--model", "rule:chain", "--robots", "3-"], "--robots must be integers >= 2 like"),
        (["--model", "rule:chain", "--faults", "none,stormy"], "unknown fault profile 'stormy'; presets: harsh, mild, none"),
        (["--model", "rule:square_lattice", "--robots", "7"], "square_lattice cannot use 7 robots"),
        (["--model", "rule:chain", "--guard", "sometimes"], "--guard must be off, on, fallback, both, all or a comma list"),
        (["--model", "rule:chain", "--guard", "on,fallbak"], "got 'on,fallbak'"),
        (["--model", "no-such.onnx"], "--model no-such.onnx does not exist; give an ONNX file, a C export folder"),
        (["--model", "rule:chain", "--baseline", "rule:chain:x=1"], "unknown rule chain key 'x'"),
    ],
)
def test_bad_swarm_eval_input_is_one_line_exit_2_naming_what_is_valid(argv, says, capsys):
    assert eval_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("swarm-eval: error: ")
    assert says in err


@pytest.mark.slow  # the C export builds once per session
def test_swarm_eval_runs_a_c_export_as_the_onnx_it_was_exported_from(shipped_c_export, tmp_path, capsys):
    """``swarm-eval --model DIR/``: the C export's table is the ONNX model's, its format recorded."""
    from runtime.policy import shipped_model_path

    tables = {}
    for name, model in (("onnx", shipped_model_path("dispersion")), ("c99", shipped_c_export)):
        out = tmp_path / f"{name}.json"
        assert eval_main(["--model", str(model), "--robots", "3", "--tests", "2", "--baseline", "none", "--json",
                          str(out), "--quiet"]) == 0
        tables[name] = json.loads(out.read_text())
    capsys.readouterr()
    assert tables["c99"]["models"]["policy"]["format"] == "c99"
    assert tables["c99"]["models"]["policy"]["fingerprint"] == tables["onnx"]["models"]["policy"]["fingerprint"]
    assert tables["c99"]["tests"] == tables["onnx"]["tests"] and len(tables["c99"]["tests"]) == 2
    assert tables["c99"]["cells"] == tables["onnx"]["cells"]

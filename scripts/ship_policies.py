"""Train, verify and evaluate the shipped policies: the one home of how they are made.

::

    python scripts/ship_policies.py train    [--tasks dispersion,chain] [--preset fast] [--seed 0]
    python scripts/ship_policies.py verify   [--tasks ...]     # retrain, compare bit for bit
    python scripts/ship_policies.py evaluate [--tasks ...] [--jobs 2]   # eval JSON, figures, README table
    python scripts/ship_policies.py reproduce [--tasks ...] [--jobs 2]  # evaluate again, compare with the shipped JSON
    python scripts/ship_policies.py validate MODEL [MODEL ...]   # the selection figure of a candidate

``train`` runs ``swarm-train --task T --preset P --seed S`` into ``runs/ship/T`` and copies
``model.pt``, ``metrics.csv`` and ``training.png`` to ``models/T.*``; ``swarm-export`` then writes
``runtime/models/T.onnx`` (parity-checked).  The model records the preset, seed and the commit
it was trained at.

``verify`` retrains each shipped model from the preset and seed it records into a temporary
folder and checks that every weight tensor is bit-identical to ``models/T.pt`` and that the
preset file still holds the config the model was trained with.  Exit 1 on any difference.

``validate`` is how candidate presets were compared before one was shipped: validation run
seeds 100-102 (never the reported 1-5), the thesis' sizes and tests, faults none and mild,
the policy alone; it prints the mean final D_T/n over sizes per profile, the worst test and
the runaway robots.

``evaluate`` is the shipped evaluation of ``runtime/models/T.onnx`` (regenerates ``models/T.eval.json``, ``models/T.eval.png``
and the README table between its markers): run seeds 1-5 (never seed 0, the one the presets
were first looked at with), the thesis' sizes and tests plus 20 and 50 robots (1 test per
seed there), fault profiles none, mild and harsh; the learned policy alone and with the
safety guard, the task's rule baseline alone, the thesis' rows beside them.

``reproduce`` runs the same evaluation into a temporary file and compares every test and every
cell with the shipped ``models/T.eval.json`` (wall time and the model's absolute path aside);
exit 1 on any difference.  It is how a change that must not alter behaviour proves it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TASKS = ("dispersion", "square_lattice", "aggregation", "chain")
EVAL_SEEDS = (1, 2, 3, 4, 5)
EVAL_FAULTS = ("none", "mild", "harsh")
LARGE_SIZES = (20, 50)
TESTS_AT_LARGE_SIZES = 1
VALIDATION_SEEDS = (100, 101, 102)
VALIDATION_FAULTS = ("none", "mild")
TABLE_START, TABLE_END = "<!-- shipped-table:start -->", "<!-- shipped-table:end -->"


def _run(argv: list[str]) -> None:
    print("+", " ".join(argv), flush=True)
    subprocess.run(argv, check=True, cwd=ROOT)


def train(tasks: list[str], preset: str, seed: int) -> None:
    for task in tasks:
        out = ROOT / "runs" / "ship" / task
        out.parent.mkdir(parents=True, exist_ok=True)
        _run([sys.executable, "-m", "training.cli", "--task", task, "--preset", preset, "--seed", str(seed),
              "--out", str(out), "--force", "--quiet"])
        for name, suffix in (("model.pt", ".pt"), ("metrics.csv", ".metrics.csv"), ("training.png", ".training.png")):
            shutil.copyfile(out / name, ROOT / "models" / f"{task}{suffix}")
        _run([sys.executable, "-m", "export.onnx_export", str(ROOT / "models" / f"{task}.pt"),
              "-o", str(ROOT / "runtime" / "models" / f"{task}.onnx")])


def verify(tasks: list[str]) -> int:
    import torch

    from training.config import config_from_mapping, load_preset

    failures = 0
    for task in tasks:
        shipped = torch.load(ROOT / "models" / f"{task}.pt", weights_only=True)
        preset, seed = shipped["preset"], int(shipped["seed"])
        # compared as configs, not as dicts: a key added since (with today's behaviour as its
        # default) is absent from the model's record and reads back as that default
        now = load_preset(preset, task, seed=seed)
        if now != config_from_mapping(json.loads(shipped["config_json"]), preset=preset):
            print(f"{task}: MISMATCH: training/presets/{preset}/{task}.toml no longer holds the config models/{task}.pt was trained with")
            failures += 1
            continue
        with tempfile.TemporaryDirectory() as tmp:
            started = time.monotonic()
            _run([sys.executable, "-m", "training.cli", "--task", task, "--preset", preset, "--seed", str(seed),
                  "--out", str(Path(tmp) / task), "--quiet"])
            again = torch.load(Path(tmp) / task / "model.pt", weights_only=True)
            wall = time.monotonic() - started
        differ = [k for k in shipped["weights"] if not torch.equal(shipped["weights"][k], again["weights"][k])]
        if differ or set(shipped["weights"]) != set(again["weights"]):
            print(f"{task}: MISMATCH: retrained weights differ in {', '.join(differ) or 'their tensor names'}")
            failures += 1
        else:
            print(f"{task}: OK: --preset {preset} --seed {seed} retrained in {wall:.0f} s gives bit-identical weights "
                  f"(shipped at commit {shipped.get('commit', '?')}, retrained at {again.get('commit', '?')})")
    return 1 if failures else 0


def evaluate(tasks: list[str], jobs: int, out_dir: Path | None = None) -> None:
    """The shipped evaluation; into ``models/`` (with figures and the README table) or ``out_dir``."""
    from runtime.rules import RULE_PREFIX
    from training.evaluate import (
        GridConfig, evaluate_grid, format_grid_table, grid_figure, load_policy, paper_rows, summarise_cells, write_grid_json,
    )

    for task in tasks:
        model = ROOT / "runtime" / "models" / f"{task}.onnx"  # what robots run (parity-checked with models/<task>.pt)
        sizes = tuple(paper_rows(task)) + LARGE_SIZES
        common = dict(task=task, seeds=EVAL_SEEDS, faults=EVAL_FAULTS, robots=sizes, tests_beyond_paper=TESTS_AT_LARGE_SIZES)
        started = time.monotonic()
        results = evaluate_grid({"policy": str(model)}, GridConfig(guards=(False, True), **common), jobs=jobs, progress=True)
        results += evaluate_grid({"rule": f"{RULE_PREFIX}{task}"}, GridConfig(guards=(False,), **common), jobs=jobs, progress=True)
        wall_s = time.monotonic() - started
        cells = summarise_cells(task, results)
        grid = GridConfig(guards=(False, True), **common)
        models = {"policy": load_policy(model)[1], "rule": {"path": f"{RULE_PREFIX}{task}", "format": "rule"}}
        write_grid_json((out_dir or ROOT / "models") / f"{task}.eval.json", grid, models, cells, results, wall_s=wall_s)
        print(f"{task}: {len(results)} tests in {wall_s:.0f} s ({jobs} jobs)", flush=True)
        if out_dir is None:
            grid_figure(task, cells, ROOT / "models" / f"{task}.eval.png")
            print(format_grid_table(task, cells))
    if out_dir is None:
        _write_readme_table()


def _comparable(path: Path) -> dict:
    """An eval JSON without what may differ between identical evaluations (wall time, where the model lay)."""
    data = json.loads(path.read_text())
    data.pop("wall_s", None)
    data["models"]["policy"].pop("path", None)
    return data


def reproduce(tasks: list[str], jobs: int) -> int:
    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            evaluate([task], jobs, out_dir=Path(tmp))
            shipped, again = _comparable(ROOT / "models" / f"{task}.eval.json"), _comparable(Path(tmp) / f"{task}.eval.json")
            differ = sorted(k for k in set(shipped) | set(again) if shipped.get(k) != again.get(k))
            if differ:
                failed.append(task)
                n_tests = sum(a != b for a, b in zip(shipped.get("tests", []), again.get("tests", [])))
                print(f"{task}: DIFFERS in {', '.join(differ)} ({n_tests} of {len(again.get('tests', []))} tests differ)")
            else:
                print(f"{task}: reproduces exactly: {len(again['tests'])} tests and {len(again['cells'])} cells equal "
                      f"to models/{task}.eval.json", flush=True)
    return 1 if failed else 0


def validate(models: list[str], jobs: int) -> None:
    import numpy as np

    from training.evaluate import GridConfig, evaluate_grid, load_policy, summarise_cells

    for model in models:
        task = load_policy(model)[1]["task"]
        grid = GridConfig(task=task, seeds=VALIDATION_SEEDS, faults=VALIDATION_FAULTS)
        cells = summarise_cells(task, evaluate_grid({"policy": model}, grid, jobs=jobs))
        parts = []
        for faults in VALIDATION_FAULTS:
            mine = [c for c in cells if c.faults == faults]
            parts.append(f"{faults} {np.mean([c.final_discrepancy_per_robot for c in mine]):.2f} "
                         f"(worst {max(c.worst_final_discrepancy_per_robot for c in mine):.1f}, "
                         f"runaway {sum(c.runaway_robots for c in mine)})")
        print(f"{model}: validation mean final D_T/n: " + "; ".join(parts), flush=True)


def _write_figures(tasks: list[str]) -> None:
    """models/<task>.eval.png again from models/<task>.eval.json (no evaluation run)."""
    from training.evaluate import Cell, grid_figure

    for task in tasks:
        path = ROOT / "models" / f"{task}.eval.json"
        if path.exists() and "cells" in (data := json.loads(path.read_text())):
            grid_figure(task, [Cell(**c) for c in data["cells"]], ROOT / "models" / f"{task}.eval.png")


def _write_readme_table() -> None:
    """The README's shipped-policy table, from every models/<task>.eval.json."""
    import numpy as np

    lines = [
        "| task | thesis sizes: ours (sd over seeds) | rule | thesis | sizes <= thesis / <= rule | collisions per seed ours / rule / thesis | mild / harsh vs none | settled none / mild / harsh | runaway robots (policy alone; with guard) | n = 20 / 50 (start) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    walls = []
    for task in TASKS:
        path = ROOT / "models" / f"{task}.eval.json"
        if not path.exists():
            continue
        data = json.loads(path.read_text())
        if "cells" not in data:  # an evaluation from before the multi-seed protocol
            continue
        walls.append(data.get("wall_s") or 0.0)
        cells = data["cells"]

        def pick(policy, faults, guard=False, paper_only=True):
            return [c for c in cells if c["policy"] == policy and c["faults"] == faults and c["guard"] == guard
                    and (c["paper"] is not None) == paper_only]

        mine, rule = pick("policy", "none"), pick("rule", "none")
        mean = np.mean([c["final_discrepancy_per_robot"] for c in mine])
        # sd over seeds of the mean over sizes: rebuilt from the per-test results
        per_seed: dict[int, list[float]] = {}
        for t in data["tests"]:
            if t["policy"] == "policy" and t["faults"] == "none" and not t["guarded"] and t["n"] in {c["n"] for c in mine}:
                per_seed.setdefault(t["run_seed"], []).append(t["final_discrepancy_per_robot"])
        sd = float(np.std([np.mean(v) for v in per_seed.values()]))
        rule_mean = np.mean([c["final_discrepancy_per_robot"] for c in rule])
        paper_mean = np.mean([c["paper"]["final_discrepancy_per_robot"] for c in mine])
        beat_paper = sum(c["final_discrepancy_per_robot"] <= c["paper"]["final_discrepancy_per_robot"] for c in mine)
        beat_rule = sum(m["final_discrepancy_per_robot"] <= r["final_discrepancy_per_robot"] for m, r in zip(mine, rule))
        coll = (sum(c["collisions_per_seed"] for c in mine), sum(c["collisions_per_seed"] for c in rule),
                sum(c["paper"]["collisions"] for c in mine))
        ratio = [np.mean([c["final_discrepancy_per_robot"] for c in pick("policy", f)]) / max(mean, 1e-9) for f in ("mild", "harsh")]
        settled = [np.mean([c["settled_fraction"] for c in pick("policy", f)]) * 100 for f in EVAL_FAULTS]
        run_alone = sum(c["runaway_robots"] for c in cells if c["policy"] == "policy" and not c["guard"])
        run_guard = sum(c["runaway_robots"] for c in cells if c["policy"] == "policy" and c["guard"] is True)  # not "fallback"
        large = [c for c in pick("policy", "none", paper_only=False)]
        large_txt = " / ".join(f"{c['final_discrepancy_per_robot']:.3g} ({c['initial_discrepancy_per_robot']:.3g})" for c in large)
        lines.append(
            f"| {task} | {mean:.2f} ({sd:.2f}) | {rule_mean:.2f} | {paper_mean:.2f} | {beat_paper} / {beat_rule} of {len(mine)} | "
            f"{coll[0]:.1f} / {coll[1]:.1f} / {coll[2]} | {ratio[0]:.2f}x / {ratio[1]:.2f}x | "
            f"{settled[0]:.0f}% / {settled[1]:.0f}% / {settled[2]:.0f}% | {run_alone}; {run_guard} | {large_txt} |"
        )
    lines.append("")
    lines.append(f"Seeds {EVAL_SEEDS[0]}-{EVAL_SEEDS[-1]}, the thesis' tests per size ({TESTS_AT_LARGE_SIZES} per seed at "
                 f"n = 20, 50), faults none / mild / harsh; the four evaluations' wall times add up to "
                 f"{sum(walls) / 60:.0f} min on this 2-core machine (`python scripts/ship_policies.py evaluate`; "
                 "`--jobs 2` spreads each over two processes).")
    readme = ROOT / "README.md"
    text = readme.read_text()
    start, end = text.index(TABLE_START) + len(TABLE_START), text.index(TABLE_END)
    from runtime.files import atomic_write_text

    atomic_write_text(readme, text[:start] + "\n" + "\n".join(lines) + "\n" + text[end:])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("train", "verify", "evaluate", "reproduce", "validate", "table"),
                        help="table: the README table and the figures again from the eval JSON files")
    parser.add_argument("models", nargs="*", help="validate: model files (.pt or .onnx)")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated (default: all four)")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    tasks = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        print(f"ship_policies: error: unknown task {unknown[0]!r}; valid: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    if args.what == "train":
        train(tasks, args.preset, args.seed)
    elif args.what == "verify":
        return verify(tasks)
    elif args.what == "evaluate":
        evaluate(tasks, args.jobs)
    elif args.what == "reproduce":
        return reproduce(tasks, args.jobs)
    elif args.what == "validate":
        validate(args.models, args.jobs)
    else:
        _write_figures(tasks)
        _write_readme_table()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

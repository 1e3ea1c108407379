"""Speed and scale of the task discrepancies (sim_bridge.world.tasks).

Speed: for every registered task and robot count, the median wall time of one
``total(positions)`` (what the environment pays for D_T each step) and of one
``discrepancy_only_moved(prev, new)`` (D_i(t-1, t), the reward's other half), over
``--repeats`` calls on thesis-style random starts moved by one step's worth (8 mm).
The process is pinned to one CPU core (and numpy to one thread) where the OS allows.

Scale: mean initial D_T/n over ``--starts`` random starts for n = 3..9, next to the
paper's initial columns (Tables 6.6-6.9), for the thesis' start (uniform in a disc of
diameter 3 d_r n, 0.1 m minimum separation) and, as a diagnostic, a constant-density
disc of diameter 0.33 sqrt(n) m.

    python benchmarks/bench_tasks.py                        # 9 and 50 robots
    python benchmarks/bench_tasks.py --robots 4 6 8 9 10 50 --repeats 200
"""

from __future__ import annotations

import os

# one core means one thread too; set before numpy loads its thread pools
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402
from _common import pin_to_one_core  # noqa: E402

from runtime.contract import CONTRACT_V1  # noqa: E402
from sim_bridge.world.tasks import TaskSpec, get_task, task_names  # noqa: E402

BODY_DIAMETER_M = CONTRACT_V1.body_diameter_m
STEP_MOVE_M = CONTRACT_V1.action_table[1][0] * CONTRACT_V1.tau_s  # one forward tick
DEFAULT_PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "paper_results.json"


def random_start(n: int, rng: np.random.Generator, diameter_m: float, min_separation_m: float = 0.1) -> np.ndarray:
    radius = diameter_m / 2
    points: list[np.ndarray] = []
    for _ in range(200_000):
        if len(points) == n:
            break
        r, a = radius * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        if all(math.hypot(*(p - q)) >= min_separation_m for q in points):
            points.append(p)
    else:
        raise SystemExit(f"could not place {n} robots in a {diameter_m} m disc")
    return np.array(points)


def thesis_diameter(n: int) -> float:
    return 3 * BODY_DIAMETER_M * n


def constant_density_diameter(n: int) -> float:
    return 0.33 * math.sqrt(n)


def median_ms(fn: Callable[[int], object], repeats: int) -> float:
    fn(0)  # warm caches (the square lattice builds its cover tables once per robot count)
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        fn(k)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_speed(task: TaskSpec, n: int, repeats: int, seed: int) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    configs = [random_start(n, rng, thesis_diameter(n)) for _ in range(min(repeats, 20))]
    moves = [c + rng.normal(0, STEP_MOVE_M / math.sqrt(2), c.shape) for c in configs]
    total_ms = median_ms(lambda k: task.total(configs[k % len(configs)]), repeats)
    moved_ms = median_ms(
        lambda k: task.discrepancy_only_moved(configs[k % len(configs)], moves[k % len(moves)]), repeats
    )
    return total_ms, moved_ms


def initial_per_robot(task: TaskSpec, n: int, starts: int, diameter: Callable[[int], float], seed: int) -> float:
    rng = np.random.default_rng(seed)
    return float(np.mean([task.total(random_start(n, rng, diameter(n))) / n for _ in range(starts)]))


def load_paper(path: Path) -> dict[str, dict[int, float]]:
    if not path.is_file():
        return {}
    table = json.loads(path.read_text())["evaluation"]
    return {name: {int(row[0]): float(row[2]) for row in rows} for name, rows in table.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[9, 50])
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--starts", type=int, default=200, help="random starts per cell of the scale table")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--paper", type=Path, default=DEFAULT_PAPER, help="paper_results.json")
    parser.add_argument("--no-scale", action="store_true", help="skip the scale table")
    args = parser.parse_args()

    print(pin_to_one_core())
    print(f"numpy {np.__version__}, python {platform.python_version()}, {platform.machine()}")
    print()
    print(f"{'task':<16}{'robots':>7}{'D_T ms':>10}{'only_moved ms':>15}   (median of {args.repeats})")
    for name in task_names():
        task = get_task(name)
        for n in args.robots:
            problem = task.robot_count_problem(n)
            if problem:
                print(f"{name:<16}{n:>7}   skipped: {problem.split(';')[0]}")
                continue
            total_ms, moved_ms = bench_speed(task, n, args.repeats, args.seed)
            print(f"{name:<16}{n:>7}{total_ms:>10.3f}{moved_ms:>15.3f}")

    if args.no_scale:
        return
    paper = load_paper(args.paper)
    samplings = (
        ("thesis start: disc of diameter 3 d_r n", thesis_diameter),
        ("diagnostic: constant-density disc of diameter 0.33 sqrt(n) m", constant_density_diameter),
    )
    for title, diameter in samplings:
        print()
        print(f"initial D_T/n, mean of {args.starts} starts -- {title}; (paper) where known")
        print(f"{'task':<16}" + "".join(f"{'n=' + str(n):>16}" for n in range(3, 10)))
        for name in task_names():
            task = get_task(name)
            cells = []
            for n in range(3, 10):
                if task.robot_count_problem(n):
                    cells.append(f"{'-':>16}")
                    continue
                value = initial_per_robot(task, n, args.starts, diameter, args.seed + n)
                ref = paper.get(name, {}).get(n)
                cells.append(f"{value:>8.1f}" + (f" ({ref:5.1f})" if ref is not None else " " * 8))
            print(f"{name:<16}" + "".join(cells))


if __name__ == "__main__":
    main()

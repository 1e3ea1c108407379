"""``swarm-eval --animation``: one evaluation test as a GIF or MP4.

The animated test is the first one the table reports: the evaluated policy (not the rule
baseline), the first fault profile, guard setting, run seed and swarm size of the grid, test 1.
It is played again with :func:`training.evaluate.run_test` recording its poses (the same
seeded episode, so it ends as the table's first test did) and drawn by
:func:`sim_bridge.world.animation.write_animation`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sim_bridge.world.animation import write_animation
from training.evaluate import GridConfig, TestResult, run_test, sizes_of

__all__ = ["animate_first_test"]


def animate_first_test(policy: Any, grid: GridConfig, path: Path) -> tuple[Path, TestResult]:
    """Run the grid's first test again with its poses recorded and write it to ``path``."""
    faults, guard, seed = grid.faults[0], grid.guards[0], grid.seeds[0]
    config = grid.eval_config(seed, faults, guard)
    n = sizes_of(config)[0]
    result = run_test(policy, config, n, 0, record=True)
    title = (f"{grid.task}, n={n}, seed {seed}, test 1, faults {faults}, guard {'on' if guard else 'off'}: "
             f"D_T/n {result.initial_discrepancy_per_robot:.2f} -> {result.final_discrepancy_per_robot:.2f}")
    return write_animation(result.trajectory, path, task=grid.task, title=title), result

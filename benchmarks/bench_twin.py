"""Speed of the PyBullet twin: control steps per second and real-time factor.

One control step is ``step_actions`` (random contract actions) followed by
``ray_distances``, what the training environment does every tick.  The real-time
factor is ``tau_s`` divided by the wall time of one step.  The process is pinned
to one CPU core where the OS allows it, and the output says whether it was.

    python benchmarks/bench_twin.py                 # 7, 20 and 50 robots
    python benchmarks/bench_twin.py --robots 7 200 --steps 3000
"""

from __future__ import annotations

import os

# one core means one thread too; set before numpy loads its thread pools
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _common import pin_to_one_core  # noqa: E402

from runtime.contract import CONTRACT_V1  # noqa: E402
from sim_bridge.world.twin import Twin, TwinConfig  # noqa: E402


def bench(n_robots: int, steps: int, warmup: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, CONTRACT_V1.n_actions, size=(steps + warmup, n_robots))
    with Twin(TwinConfig(n_robots=n_robots)) as twin:
        t0 = time.perf_counter()
        for k in range(10):
            twin.reset(seed + k)
        reset_s = (time.perf_counter() - t0) / 10
        twin.reset(seed)
        for k in range(warmup):
            twin.step_actions(actions[k])
            twin.ray_distances()
        step_s = 0.0
        ray_s = 0.0
        collided = 0
        for k in range(warmup, warmup + steps):
            t0 = time.perf_counter()
            result = twin.step_actions(actions[k])
            t1 = time.perf_counter()
            twin.ray_distances()
            t2 = time.perf_counter()
            step_s += t1 - t0
            ray_s += t2 - t1
            collided += int(result.collided.sum())
    per_step = (step_s + ray_s) / steps
    return {
        "steps_per_s": 1.0 / per_step,
        "ms_per_step": per_step * 1e3,
        "move_ms": step_s / steps * 1e3,
        "rays_ms": ray_s / steps * 1e3,
        "rtf": CONTRACT_V1.tau_s / per_step,
        "reset_ms": reset_s * 1e3,
        "collisions_per_step": collided / steps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[7, 20, 50], help="swarm sizes to time")
    parser.add_argument("--steps", type=int, default=2000, help="timed control steps per size")
    parser.add_argument("--warmup", type=int, default=100, help="untimed steps first")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(f"bench_twin: {pin_to_one_core()}; single process; tau = {CONTRACT_V1.tau_s} s; "
          f"{args.steps} steps of random actions + ray casts per size")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.processor() or platform.machine()}")
    header = f"{'robots':>6} {'steps/s':>9} {'ms/step':>8} {'move ms':>8} {'rays ms':>8} {'x real time':>11} " \
             f"{'reset ms':>9} {'coll/step':>9}"
    print(header)
    for n in args.robots:
        r = bench(n, args.steps, args.warmup, args.seed)
        print(f"{n:>6} {r['steps_per_s']:>9.0f} {r['ms_per_step']:>8.3f} {r['move_ms']:>8.3f} {r['rays_ms']:>8.3f} "
              f"{r['rtf']:>11.0f} {r['reset_ms']:>9.2f} {r['collisions_per_step']:>9.3f}")


if __name__ == "__main__":
    main()

"""Learner and replay throughput on the CPU.

Prints, for a prioritized replay memory filled with ``--capacity`` random transitions:

* replay ``add_batch`` rate (transitions/s) for n agents at a time, into a memory with free room and
  into a full one (the lowest-priority eviction path);
* replay ``sample`` and ``update_priorities`` rates per batch size;
* full learner steps per second (sample + Double-DQN update + priority update) per batch size and
  torch thread count, with the thesis' network (LSTM 50, MLP 50-50, 5 actions) and SGD.

Usage::

    python benchmarks/bench_learner.py                  # batches 256 512 2000, threads 1 2
    python benchmarks/bench_learner.py --batches 2000 --threads 1 --seconds 5
"""

from __future__ import annotations

import argparse
import platform
import time
from typing import Callable

import numpy as np
import torch

from runtime.contract import CONTRACT_V1
from training.algorithm import DoubleDQN, DQNConfig
from training.replay import PrioritizedReplay


def rate(fn: Callable[[], object], seconds: float, min_calls: int = 3) -> float:
    """Calls per second of ``fn`` over about ``seconds`` (after one warm-up call)."""
    fn()
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds and calls >= min_calls:
            return calls / elapsed


def random_transitions(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    shape = (n, *CONTRACT_V1.window_shape)
    return (
        rng.random(shape, dtype=np.float32),
        rng.integers(0, CONTRACT_V1.n_actions, n),
        rng.normal(size=n).astype(np.float32),
        rng.random(shape, dtype=np.float32),
        rng.random(n) < 0.05,
    )


def filled_replay(capacity: int, rng: np.random.Generator) -> PrioritizedReplay:
    replay = PrioritizedReplay(capacity, rng=rng)
    chunk = 10_000
    for start in range(0, capacity, chunk):
        replay.add_batch(*random_transitions(rng, min(chunk, capacity - start)))
    # spread the priorities, as after some training
    replay.update_priorities(np.arange(capacity), rng.exponential(size=capacity))
    return replay


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=100_000)
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 512, 2000])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--agents", type=int, nargs="+", default=[7, 50])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    print(f"python {platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}, "
          f"cpu: {platform.processor() or platform.machine()}, torch default threads {torch.get_num_threads()}")
    t0 = time.perf_counter()
    replay = filled_replay(args.capacity, rng)
    print(f"filled replay of {args.capacity} in {time.perf_counter() - t0:.2f} s")

    print("\n-- replay --")
    for n in args.agents:
        data = random_transitions(rng, n)
        room = PrioritizedReplay(args.capacity, rng=np.random.default_rng(1))
        calls = args.capacity // n
        start = time.perf_counter()
        for _ in range(calls):  # never reaches the eviction path
            room.add_batch(*data)
        r_room = calls / (time.perf_counter() - start)
        r_full = rate(lambda: replay.add_batch(*data), args.seconds)
        print(f"add_batch n={n:3d}: {r_room * n:10.0f} transitions/s with room, "
              f"{r_full * n:10.0f} transitions/s full (evicting lowest priority)")
    for b in args.batches:
        r_sample = rate(lambda: replay.sample(b, beta=0.5), args.seconds)
        idx = replay.sample(b, beta=0.5).indices
        td = rng.normal(size=b)
        r_update = rate(lambda: replay.update_priorities(idx, td), args.seconds)
        print(f"batch {b:5d}: sample {r_sample:8.0f} /s ({r_sample * b / 1e6:.2f} M transitions/s), "
              f"update_priorities {r_update:8.0f} /s")

    print("\n-- learner step (sample + Double-DQN update + priority update), SGD, thesis network --")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for b in args.batches:
            learner = DoubleDQN(DQNConfig(batch_size=b), seed=0)

            def step() -> None:
                batch = replay.sample(b, beta=0.5)
                stats = learner.update(batch)
                replay.update_priorities(batch.indices, stats["td_errors"])

            r = rate(step, args.seconds)
            print(f"threads {threads}, batch {b:5d}: {r:7.1f} learner steps/s ({1e3 / r:7.2f} ms/step, "
                  f"{r * b / 1e3:6.1f} k transitions/s)")


if __name__ == "__main__":
    main()

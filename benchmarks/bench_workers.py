"""Training with workers: environment steps/s and learner updates/s, 1 process vs ``--workers N``.

One run, side by side, on the same training (7 robots, 400-step episodes, batch 128, Adam, the
fast presets' learner; no faults, so every robot's transition is stored and env steps =
transitions / 7):

* ``1 process``      -- ``swarm-train`` as it is (``Trainer``, one core);
* ``N workers``      -- ``swarm-train --workers N``: N actor processes, the learner here, the
  preset's 1 update per env step held (``training.distributed``'s replay-ratio rule);
* ``N workers, free`` -- the same with the actors never held (``max_owed_updates`` infinite): what the
  actors can deliver when the replay ratio is allowed to fall.  ``swarm-train`` does not run
  this way; it shows where the limit is.

Each figure counts what reaches the learner (transitions stored, updates made) over ``--seconds``
after a short warm-up that excludes process start and the replay's warm-up.  Prints the machine's
load average before and after: the figures are only comparable on a quiet machine.  Usage::

    python benchmarks/bench_workers.py [--seconds 30] [--workers 2]     # about 2 minutes
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import tempfile
import time
from pathlib import Path

from training.config import load_preset
from training.distributed import DistributedTrainer, WorkerConfig
from training.runner import Trainer

ROBOTS = 7
WARM_S = 3.0  # after the first update: actors started, caches warm


class _WindowDone(Exception):
    """Raised from inside the learner to end a measured run."""


def bench_config():
    preset = load_preset("fast", "dispersion")
    stage = dataclasses.replace(preset.stages[2], robots=ROBOTS, episodes=1000, steps_per_episode=400,
                                start_spread_factors=())
    runner = dataclasses.replace(preset.runner, fault_profiles=("none",), end_on_collision=False,
                                 checkpoint_every_episodes=10_000, updates_per_step=1)
    return dataclasses.replace(preset, stages=(stage,), runner=runner)


def measure(make_trainer, seconds: float) -> tuple[float, float]:
    """(env steps/s, updates/s) reaching the learner over ``seconds`` after the warm-up."""
    trainer = make_trainer()
    add_batch, update = trainer.replay.add_batch, trainer.algo.update
    counts = {"transitions": 0, "updates": 0}
    window: dict[str, float] = {}

    def counting_add(obs, *rest):
        if "start" in window:
            counts["transitions"] += len(obs)
        return add_batch(obs, *rest)

    def counting_update(batch):
        now = time.perf_counter()
        window.setdefault("first_update", now)
        if "start" not in window and now - window["first_update"] >= WARM_S:
            window["start"] = now
        elif "start" in window:
            counts["updates"] += 1
            if now - window["start"] >= seconds:
                window["end"] = now
                raise _WindowDone
        return update(batch)

    trainer.replay.add_batch = counting_add
    trainer.algo.update = counting_update
    try:
        trainer.run()
    except _WindowDone:
        pass
    elapsed = window["end"] - window["start"]
    return counts["transitions"] / ROBOTS / elapsed, counts["updates"] / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="measured seconds per row (default 30)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    config = bench_config()
    load_before = os.getloadavg()
    print(f"{os.cpu_count()} cores, load average {load_before[0]:.2f} (1 min) before; {ROBOTS} robots, "
          f"batch {config.learner.batch_size}, {config.runner.updates_per_step} update per env step, "
          f"{args.seconds:.0f} s per row")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        rows.append(("1 process", measure(lambda: Trainer(config, out / "one"), args.seconds)))
        n = args.workers
        held = WorkerConfig(workers=n)
        rows.append((f"{n} workers", measure(lambda: DistributedTrainer(config, out / "held", workers=held), args.seconds)))
        free = WorkerConfig(workers=n, max_owed_updates=math.inf)
        rows.append((f"{n} workers, free", measure(lambda: DistributedTrainer(config, out / "free", workers=free),
                                                   args.seconds)))
    base_steps, base_updates = rows[0][1]
    print(f"{'':<18} {'env steps/s':>11} {'updates/s':>9} {'updates/step':>12} | {'steps x':>7} {'updates x':>9}")
    for name, (steps, updates) in rows:
        print(f"{name:<18} {steps:>11.0f} {updates:>9.1f} {updates / steps:>12.2f} | "
              f"{steps / base_steps:>7.2f} {updates / base_updates:>9.2f}")
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) after; goal: env steps >= 1.8x with updates >= 0.9x")


if __name__ == "__main__":
    main()

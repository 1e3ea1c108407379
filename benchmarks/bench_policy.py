"""Per-robot step latency and batch throughput of the deployed policy: ONNX Runtime vs torch eager.

One robot's step, as ``runtime.loop`` runs it, on one core at batch 1:
``build_step_features`` (n = 1 robot, ~6 neighbour messages, some stale or missing),
``ObservationWindow.push`` and the policy's greedy action (``OnnxPolicy.act``, or the torch
network's argmax on the same window).  Printed: p50 / p99 / mean per part and for the whole
step, and the goal from issue 5 (<= 30 us p50, <= 300 us p99 for the whole step).  Then
throughput at batch 256 (windows/s) for both.

The model is ``--model FILE.onnx`` with its torch twin unknown, so by default the benchmark
builds the test policy of :mod:`tests.support.policies` (the thesis' LSTM Q-network with
seeded random weights, exported like a shipped model; latency does not depend on the
weights).  The runtime loop's tick runs on a ``memory:`` link nobody listens on.  With
``--model`` only the ONNX side runs.

Usage::

    python benchmarks/bench_policy.py                  # 20000 steps, pinned to one CPU
    python benchmarks/bench_policy.py --steps 50000 --cpu 3
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from runtime.contract import CONTRACT_V1, ObservationWindow, build_step_features, readings_from_distances  # noqa: E402
from runtime.links import open_link  # noqa: E402
from runtime.loop import RobotRuntime, RuntimeConfig  # noqa: E402
from runtime.messages import NeighbourState, SensorFrame  # noqa: E402
from runtime.policy import OnnxPolicy  # noqa: E402
from tests.support.policies import export_test_network, make_test_network  # noqa: E402

GOAL_P50_US = 30.0
GOAL_P99_US = 300.0
NEIGHBOURS = 6
#: seed of the benchmark's test policy (latency does not depend on the weights)
MODEL_SEED = 9


def step_inputs(steps: int, seed: int = 0) -> list[tuple[np.ndarray, ...]]:
    """What a robot feeds the contract each tick: own readings/pose, 6 neighbour messages, previous action."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        own = readings_from_distances(rng.uniform(0.0, 0.7, (1, 8)))
        pose = np.array([[rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)]])
        nb_pose = pose[:, None, :] + rng.uniform(-0.5, 0.5, (1, NEIGHBOURS, 3))
        nb_read = readings_from_distances(rng.uniform(0.0, 0.7, (1, NEIGHBOURS, 8)))
        ages = rng.choice([0.0, 0.2, 0.4, 0.8, np.nan], size=(1, NEIGHBOURS))
        prev = rng.integers(0, 5, 1)
        out.append((own, pose, nb_pose, nb_read, ages, prev))
    return out


def percentiles(ns: np.ndarray) -> tuple[float, float, float]:
    us = ns / 1000.0
    return float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.mean())


def time_steps(inputs, act) -> tuple[dict[str, np.ndarray], list[int]]:
    window = ObservationWindow(1)
    n = len(inputs)
    feat, push, pol, total = (np.empty(n, dtype=np.int64) for _ in range(4))
    actions = []
    clock = time.perf_counter_ns
    for i, (own, pose, nbp, nbr, ages, prev) in enumerate(inputs):
        t0 = clock()
        f = build_step_features(own, pose, nbp, nbr, ages, prev)
        t1 = clock()
        w = window.push(f)
        t2 = clock()
        a = act(w[0])
        t3 = clock()
        feat[i], push[i], pol[i], total[i] = t1 - t0, t2 - t1, t3 - t2, t3 - t0
        actions.append(a)
    return {"features": feat, "window push": push, "policy act": pol, "whole step": total}, actions


def time_batched_path(inputs) -> np.ndarray:
    from runtime import contract

    out = np.empty(len(inputs), dtype=np.int64)
    clock = time.perf_counter_ns
    for i, (own, pose, nbp, nbr, ages, prev) in enumerate(inputs):
        t0 = clock()
        contract._batched_features(own, pose.astype(np.float32).astype(np.float64),
                                   nbp.astype(np.float32).astype(np.float64), nbr, ages, prev, CONTRACT_V1)
        out[i] = clock() - t0
    return out


def time_runtime_steps(policy, steps: int, seed: int = 2) -> np.ndarray:
    """``RobotRuntime.step`` on SensorFrame records with 6 neighbour states held: the loop's whole tick."""
    rng = np.random.default_rng(seed)
    # a memory link nobody else listens on: the step's own cost, without a socket
    link = open_link(f"memory:bench-{uuid.uuid4().hex}", robot_id=1)
    rt = RobotRuntime(RuntimeConfig(1), policy, link)
    for k in range(NEIGHBOURS):
        rt.handle(NeighbourState(k + 2, 10, 2.0, (rng.uniform(-1, 1), rng.uniform(-1, 1), 0.3),
                                 tuple(rng.uniform(0.0, 0.7, 8))), 0.0)
    frames = [SensorFrame(1, 10, 2.0, tuple(np.round(rng.uniform(0.0, 0.7, 8), 2)),
                          (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3))) for _ in range(steps)]
    out = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    for i, fr in enumerate(frames):
        t0 = clock()
        rt.step(fr, now_s=0.0)
        out[i] = clock() - t0
    link.close()
    return out


def throughput(run, windows: np.ndarray, seconds: float = 2.0) -> float:
    run(windows)  # warm-up
    done, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        run(windows)
        done += len(windows)
    return done / elapsed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: the first one allowed)")
    p.add_argument("--model", type=Path, default=None, help="an ONNX policy (then no torch comparison)")
    p.add_argument("--batch", type=int, default=256)
    args = p.parse_args(argv)

    cpu = args.cpu if args.cpu is not None else min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    print(f"python {platform.python_version()}, {platform.machine()}, {platform.processor() or platform.platform()}, "
          f"pinned to CPU {cpu} of {os.cpu_count()}; load average {os.getloadavg()[0]:.2f}")

    network = None
    if args.model is None:
        import torch

        torch.set_num_threads(1)
        torch.set_num_interop_threads(1)
        network = make_test_network(MODEL_SEED)
        model_path = export_test_network(network, Path(tempfile.mkdtemp()) / "bench.onnx", seed=MODEL_SEED)
    else:
        model_path = args.model
    policy = OnnxPolicy(model_path, threads=1)
    inputs = step_inputs(args.steps)
    warm = inputs[: min(2000, len(inputs))]

    sides: list[tuple[str, object]] = [("onnxruntime", policy.act)]
    if network is not None:
        import torch

        def torch_act(window: np.ndarray) -> int:
            with torch.inference_mode():
                return int(network(torch.from_numpy(window[None])).argmax())

        sides.append(("torch eager", torch_act))

    results = {}
    for name, act in sides:
        time_steps(warm, act)
        results[name] = time_steps(inputs, act)

    print(f"\nper-robot step at batch 1, {args.steps} steps, {NEIGHBOURS} neighbour messages (us):")
    print(f"{'':13s} {'part':12s} {'p50':>8s} {'p99':>8s} {'mean':>8s}")
    for name, (parts, _) in results.items():
        for part, ns in parts.items():
            p50, p99, mean = percentiles(ns)
            print(f"{name:13s} {part:12s} {p50:8.1f} {p99:8.1f} {mean:8.1f}")
    p50b, p99b, meanb = percentiles(time_batched_path(inputs))
    print(f"{'(reference)':13s} {'features':12s} {p50b:8.1f} {p99b:8.1f} {meanb:8.1f}"
          "   (the contract's batched path at n = 1, which the one-robot path replaces bit for bit)")
    time_runtime_steps(policy, 1000)
    p50r, p99r, meanr = percentiles(time_runtime_steps(policy, args.steps))
    print(f"{'runtime loop':13s} {'whole tick':12s} {p50r:8.1f} {p99r:8.1f} {meanr:8.1f}"
          "   (RobotRuntime.step: records in, NeighbourState + WheelCommand out, memory link)")
    p50, p99, _ = percentiles(results["onnxruntime"][0]["whole step"])
    verdict = "met" if p50 <= GOAL_P50_US and p99 <= GOAL_P99_US else "NOT met"
    print(f"goal (whole step, onnxruntime): p50 <= {GOAL_P50_US:.0f} us and p99 <= {GOAL_P99_US:.0f} us: {verdict} "
          f"(p50 {p50:.1f} us, p99 {p99:.1f} us)")
    if len(results) == 2:
        a_onnx, a_torch = results["onnxruntime"][1], results["torch eager"][1]
        agree = float(np.mean(np.asarray(a_onnx) == np.asarray(a_torch)))
        print(f"greedy actions agree on {100 * agree:.2f} % of the steps")

    windows = np.random.default_rng(1).uniform(0.0, 1.0, (args.batch, *CONTRACT_V1.window_shape)).astype(np.float32)
    print(f"\nthroughput at batch {args.batch} (windows/s):")
    print(f"onnxruntime   {throughput(policy.q_values, windows):12,.0f}")
    if network is not None:
        import torch

        def torch_q(w: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return network(torch.from_numpy(w)).numpy()

        print(f"torch eager   {throughput(torch_q, windows):12,.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

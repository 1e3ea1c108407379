"""The policy compiled from C against onnxruntime and torch, and the C footprint of the shipped policies.

Latency: one robot's whole decision (features from raw distances, window, network, greedy
action) per path, on one pinned core, over the same ticks (8 own distances, 6 neighbour
messages with ages 0-0.8 s or none, as benchmarks/bench_policy.py):

* ``C, timed in C``: ``swarm_robot_decide`` in the export's timing program (what a firmware runs);
* ``C via ctypes``: the same call from Python (the crossing included);
* ``Python features + window, then`` the C network (``CPolicy``: what ``swarm-runtime --model DIR``
  runs), onnxruntime (``OnnxPolicy``) or torch eager -- the runtime loop's own steps
  (``readings_from_distances``, ``build_robot_step``, ``ObservationWindow.push``, ``act``).

Footprint: every shipped policy (models/*.pt) exported with ``swarm-export --target c99``,
float32 and int8: the export's own report (flash, RAM, FLOPs, time, the Cortex-M4F build when
arm-none-eabi-gcc is installed) and its parity and feature lines.

Usage::

    python benchmarks/bench_c_policy.py                      # latency + footprint of the four policies
    python benchmarks/bench_c_policy.py --decisions 50000 --windows 12000
    python benchmarks/bench_c_policy.py --skip-footprint
"""

from __future__ import annotations

import argparse
import ctypes
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks._common import pin_to_one_core  # noqa: E402
from export.c99.binding import FeatureBinding, RobotInputs  # noqa: E402
from export.c99.exporter import C99Options, export_c99  # noqa: E402
from export.c99.toolchain import find_host_compiler, time_decisions  # noqa: E402
from export.onnx_export import export_onnx  # noqa: E402
from runtime.contract import ObservationWindow, build_robot_step, readings_from_distances  # noqa: E402
from runtime.policy import OnnxPolicy  # noqa: E402
from runtime.policy_c import CPolicy  # noqa: E402
from training.model_io import load_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NEIGHBOURS = 6
GOAL_P50_US = 5.0


def typical_ticks(count: int, seed: int = 0) -> list[RobotInputs]:
    """What a robot sees each tick (bench_policy.py's mix): distances 0-0.7 m, 6 neighbours around it."""
    rng = np.random.default_rng(seed)
    ticks = []
    for _ in range(count):
        pose = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)], dtype=np.float32)
        nb = (pose + rng.uniform(-0.5, 0.5, (NEIGHBOURS, 3))).astype(np.float32)
        ages = rng.choice([0.0, 0.2, 0.4, 0.8, np.nan], size=NEIGHBOURS)
        ticks.append(RobotInputs(rng.uniform(0.0, 0.7, 8).astype(np.float32), pose, nb,
                                 rng.uniform(0.0, 0.7, (NEIGHBOURS, 8)).astype(np.float32), ages, 0))
    return ticks


def percentiles_us(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / 1000.0
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def python_path(ticks: list[RobotInputs], act) -> tuple[float, float]:
    """The runtime loop's steps around ``act``: readings, build_robot_step, window, greedy action."""
    window = ObservationWindow(1)
    previous = 0
    times = []
    for tick in ticks:
        t0 = time.perf_counter_ns()
        readings = readings_from_distances(np.array([tick.own_distances_m, *tick.neighbour_distances_m], dtype=np.float64))
        step = build_robot_step(readings[0], tick.own_pose, tick.neighbour_poses, readings[1:], tick.ages_s, previous)
        previous = int(act(window.push(step.features[None])[0]))
        times.append(time.perf_counter_ns() - t0)
    return percentiles_us(times[len(times) // 10:])


def ctypes_path(binding: FeatureBinding, ticks: list[RobotInputs]) -> tuple[float, float]:
    """swarm_robot_decide from Python, its arguments prepared before the clock starts."""
    robot = binding.new_robot()
    prepared = [(np.ascontiguousarray(t.own_distances_m), np.ascontiguousarray(t.own_pose), binding.messages(t),
                 len(t.ages_s)) for t in ticks]
    decide = binding.cdll.swarm_robot_decide
    robot_address = ctypes.addressof(robot)
    times = []
    for own, pose, messages, m in prepared:
        own_address, pose_address, messages_address = own.ctypes.data, pose.ctypes.data, ctypes.addressof(messages)
        t0 = time.perf_counter_ns()
        decide(robot_address, own_address, pose_address, messages_address, m, None)
        times.append(time.perf_counter_ns() - t0)
    return percentiles_us(times[len(times) // 10:])


def latency_table(decisions: int, work: Path) -> None:
    import torch

    torch.set_num_threads(1)
    model = load_model(ROOT / "models" / "dispersion.pt")
    onnx_path = export_onnx(model, work / "dispersion.onnx")
    folder = export_c99(ROOT / "models" / "dispersion.pt", work / "dispersion_c99",
                        C99Options(windows=300, feature_inputs=300, timing_decisions=2000)).folder
    c_policy, onnx_policy = CPolicy(folder), OnnxPolicy(onnx_path, threads=1)
    binding = FeatureBinding(c_policy.library)
    ticks = typical_ticks(decisions)

    def torch_act(window: np.ndarray) -> int:
        with torch.inference_mode():
            return int(model.network(torch.from_numpy(window[None])).argmax(1)[0])

    core = sorted(os.sched_getaffinity(0))[0] if hasattr(os, "sched_getaffinity") else None
    in_c = time_decisions(folder, find_host_compiler(), decisions=decisions, messages=NEIGHBOURS, core=core)
    rows = [
        ("C: swarm_robot_decide, timed in C", (in_c.decide_ns[0] / 1000, in_c.decide_ns[1] / 1000)),
        ("C: swarm_robot_decide via ctypes", ctypes_path(binding, ticks)),
        ("Python features + window, C network (CPolicy)", python_path(ticks, c_policy.act)),
        ("Python features + window, onnxruntime", python_path(ticks, onnx_policy.act)),
        ("Python features + window, torch eager", python_path(ticks[: max(1000, decisions // 5)], torch_act)),
    ]
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(f"\ndecision latency (features + window + network), {decisions} decisions, {NEIGHBOURS} neighbour messages, "
          f"shipped dispersion policy; load average {', '.join(f'{x:.2f}' for x in load)} on {os.cpu_count()} CPUs")
    print(f"{'path':<50} {'p50 us':>8} {'p99 us':>8}")
    for name, (p50, p99) in rows:
        print(f"{name:<50} {p50:8.2f} {p99:8.2f}")
    print(f"goal: the C decision <= {GOAL_P50_US:g} us p50 -> {'met' if rows[0][1][0] <= GOAL_P50_US else 'NOT met'} "
          f"({in_c.flags}; the C network alone p50 {in_c.network_ns[0] / 1000:.2f} us, features "
          f"{in_c.features_ns[0] / 1000:.2f} us)")


def footprints(windows: int, work: Path) -> None:
    for pt in sorted((ROOT / "models").glob("*.pt")):
        for quantize in ("none", "int8"):
            result = export_c99(pt, work / f"{pt.stem}_{quantize}", C99Options(quantize=quantize, windows=windows))
            print(f"\n== {pt.name}, --quantize {quantize} ==")
            print(result.parity.text() if result.parity else "parity: not checked (no host C compiler)")
            print(result.features.text() if result.features else "features: not checked")
            print(result.footprint.text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--decisions", type=int, default=20000, help="decisions per latency row (default 20000)")
    parser.add_argument("--windows", type=int, default=1500, help="parity windows per footprint export (default 1500)")
    parser.add_argument("--skip-footprint", action="store_true", help="only the latency table")
    args = parser.parse_args()
    if find_host_compiler() is None:
        print("no host C compiler (cc, gcc, clang): nothing to measure", file=sys.stderr)
        return 2
    print(pin_to_one_core())
    with tempfile.TemporaryDirectory(prefix="bench-c-policy-") as work:
        latency_table(args.decisions, Path(work))
        if not args.skip_footprint:
            footprints(args.windows, Path(work))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

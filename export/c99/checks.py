"""What proves a C export: the network against the ONNX model, the features against the Python contract.

Network parity (:func:`network_parity`), over windows from twin rollouts of the policy and random
windows in the contract's ranges (:func:`export.onnx_export.rollout_windows`, ``random_windows``):

* float32 weights: the ONNX check's own rule (:data:`export.onnx_export.ARGMAX_GAP`): no greedy
  action may differ where the ONNX model's top two Q-values are more than 1e-4 apart, and
  max |Q_onnx - Q_c| / max(1, max_a |Q|) must stay within :data:`~export.onnx_export.MAX_ABS_DIFF`
  or max |Q_onnx - Q_c| within twice the ONNX model's own float32 rounding noise (against the
  same network in float64): the C then agrees with ONNX as closely as ONNX agrees with exact
  arithmetic;
* int8 weights: the argmax agreement with the float ONNX model is the figure (goal
  :data:`INT8_AGREEMENT_GOAL`), and the int8 C must compute its own dequantised network
  (float64 numpy) within :data:`INT8_KERNEL_LIMIT` -- the proof that the kernel is right, whatever
  rounding to int8 costs.

Feature equality (:func:`feature_equality`): the C feature step against ``build_robot_step`` on
the same one-robot inputs (readings from the same float32 distances), feature by feature in
float32 ulps, the neighbours chosen, and against the batched ``build_step_features`` too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from export.c99.binding import FeatureBinding, RobotInputs
from export.onnx_export import ARGMAX_GAP, MAX_ABS_DIFF
from runtime.contract import CONTRACT_V1, Contract, build_robot_step, build_step_features, readings_from_distances

__all__ = ["INT8_AGREEMENT_GOAL", "INT8_KERNEL_LIMIT", "NetworkParity", "network_parity", "FeatureEquality",
           "feature_equality", "ulp_distance"]

#: int8 weights: the share of windows whose greedy action must equal the float model's
INT8_AGREEMENT_GOAL = 0.99
#: int8 C against its own dequantised network, scaled by max(1, max |Q|): float32 rounding only
INT8_KERNEL_LIMIT = 1e-4


@dataclass(frozen=True)
class NetworkParity:
    """The C network's Q-values against the ONNX model's on the same windows."""

    weights_format: str
    windows: int
    rollout_windows: int
    max_abs_diff: float
    max_scaled_diff: float  # max |dQ| / max(1, max_a |Q|)
    median_abs_diff: float
    argmax_agreement: float
    mismatches_beyond_gap: int  # greedy actions that differ where the top-2 gap > ARGMAX_GAP
    near_ties: float  # share of windows whose top-2 gap is below the median |dQ|
    onnx_float32_noise: float  # max |Q_onnx - Q_float64|: the rounding the ONNX model does on its own
    kernel_scaled_diff: float | None = None  # int8: C against its dequantised network

    @property
    def ok(self) -> bool:
        if self.weights_format == "int8":
            return self.kernel_scaled_diff is not None and self.kernel_scaled_diff <= INT8_KERNEL_LIMIT
        within = self.max_scaled_diff <= MAX_ABS_DIFF or self.max_abs_diff <= 2.0 * self.onnx_float32_noise
        return self.mismatches_beyond_gap == 0 and within

    @property
    def meets_int8_goal(self) -> bool:
        return self.argmax_agreement >= INT8_AGREEMENT_GOAL

    def text(self) -> str:
        head = (f"parity ({self.weights_format} C against the ONNX model) over {self.windows} windows "
                f"({self.rollout_windows} from twin rollouts): max |Q_onnx - Q_c| = {self.max_abs_diff:.3g}, "
                f"scaled by max(1, max_a |Q|) = {self.max_scaled_diff:.3g}, median {self.median_abs_diff:.3g}; "
                f"argmax agreement {100 * self.argmax_agreement:.3f}%")
        if self.weights_format == "int8":
            goal = "meets" if self.meets_int8_goal else "below"
            kernel = "n/a" if self.kernel_scaled_diff is None else f"{self.kernel_scaled_diff:.3g}"
            return (f"{head} ({goal} the {100 * INT8_AGREEMENT_GOAL:g}% goal; {100 * self.near_ties:.1f}% of the "
                    f"windows have a top-2 gap below the median |dQ|); the int8 kernel against its own dequantised "
                    f"network: {kernel} scaled (limit {INT8_KERNEL_LIMIT:g})")
        return (f"{head}, disagreements with top-2 gap > {ARGMAX_GAP:g}: {self.mismatches_beyond_gap} "
                f"(limits: 0, and {MAX_ABS_DIFF:g} scaled or twice ONNX's own float32 noise "
                f"{self.onnx_float32_noise:.3g})")

    def to_dict(self) -> dict[str, object]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _scaled(a: np.ndarray, b: np.ndarray) -> float:
    return float((np.abs(a - b) / np.maximum(1.0, np.abs(b).max(axis=1, keepdims=True))).max()) if len(a) else 0.0


def network_parity(q_c: np.ndarray, q_onnx: np.ndarray, q_float64: np.ndarray, *, weights_format: str,
                   rollout_windows: int, q_dequantized: np.ndarray | None = None) -> NetworkParity:
    """Compare the C's Q-values with the ONNX model's (and, for int8, with the dequantised network's).

    ``q_float64``: the float network in float64 (:meth:`LstmQNetworkWeights.q_values`), for ONNX's noise.
    """
    c, ref = np.asarray(q_c, dtype=np.float64), np.asarray(q_onnx, dtype=np.float64)
    diff = np.abs(c - ref)
    top2 = np.sort(ref, axis=1)[:, -2:]
    gap = top2[:, 1] - top2[:, 0]
    mismatch = c.argmax(axis=1) != ref.argmax(axis=1)
    median = float(np.median(diff)) if diff.size else 0.0
    return NetworkParity(
        weights_format=weights_format,
        windows=len(c),
        rollout_windows=rollout_windows,
        max_abs_diff=float(diff.max()) if diff.size else 0.0,
        max_scaled_diff=_scaled(c, ref),
        median_abs_diff=median,
        argmax_agreement=float(1.0 - mismatch.mean()) if len(c) else 1.0,
        mismatches_beyond_gap=int((mismatch & (gap > ARGMAX_GAP)).sum()),
        near_ties=float((gap < median).mean()) if len(c) else 0.0,
        onnx_float32_noise=float(np.abs(ref - np.asarray(q_float64, dtype=np.float64)).max()) if len(c) else 0.0,
        kernel_scaled_diff=None if q_dequantized is None else _scaled(c, np.asarray(q_dequantized, dtype=np.float64)),
    )


# ---- features ---------------------------------------------------------------------------------------
def _ordered(values: np.ndarray) -> np.ndarray:
    """float32 bit patterns as integers that count ulps (sign-magnitude to two's complement)."""
    bits = np.asarray(values, dtype=np.float32).view(np.int32).astype(np.int64)
    return np.where(bits >= 0, bits, -(bits & 0x7FFFFFFF))


def ulp_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """How many float32 steps apart, elementwise (0 when both are NaN, a huge number when one is)."""
    a32, b32 = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    both_nan = np.isnan(a32) & np.isnan(b32)
    one_nan = np.isnan(a32) ^ np.isnan(b32)
    dist = np.abs(_ordered(a32) - _ordered(b32))
    return np.where(both_nan, 0, np.where(one_nan, np.iinfo(np.int64).max, dist))


@dataclass(frozen=True)
class FeatureEquality:
    """The C feature step against the Python contract on the same one-robot inputs."""

    inputs: int
    bit_identical: int  # step blocks equal bit for bit to build_robot_step's
    max_ulp: int  # the largest float32 distance of any feature
    chosen_identical: int  # the same neighbours, in the same order
    batched_inputs: int  # of those, compared with the batched build_step_features as well
    batched_bit_identical: int
    batched_max_ulp: int
    refused: int  # inputs the C refused (must be 0: every input here is valid)

    @property
    def ok(self) -> bool:
        return self.max_ulp <= 1 and self.batched_max_ulp <= 1 and self.chosen_identical == self.inputs and self.refused == 0

    def text(self) -> str:
        return (f"features over {self.inputs} random one-robot inputs: {self.bit_identical} bit-identical to "
                f"build_robot_step, max {self.max_ulp} float32 ulp, the same neighbours chosen in "
                f"{self.chosen_identical}; {self.batched_bit_identical} of {self.batched_inputs} bit-identical to the "
                f"batched build_step_features")

    def to_dict(self) -> dict[str, object]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _python_step(inputs: RobotInputs, contract: Contract):
    own = readings_from_distances(inputs.own_distances_m.astype(np.float64), contract)
    nb = readings_from_distances(inputs.neighbour_distances_m.astype(np.float64), contract)
    return build_robot_step(own, inputs.own_pose, inputs.neighbour_poses.reshape(-1, 3), nb.reshape(-1, contract.n_sensors),
                            inputs.ages_s, inputs.previous_action, contract)


def _batched(group: list[RobotInputs], contract: Contract) -> np.ndarray:
    own = readings_from_distances(np.stack([g.own_distances_m for g in group]).astype(np.float64), contract)
    m = len(group[0].ages_s)
    nb = readings_from_distances(np.stack([g.neighbour_distances_m.reshape(m, contract.n_sensors) for g in group])
                                 .astype(np.float64), contract)
    return build_step_features(own, np.stack([g.own_pose for g in group]),
                               np.stack([g.neighbour_poses.reshape(m, 3) for g in group]), nb,
                               np.stack([g.ages_s for g in group]), np.array([g.previous_action for g in group]), contract)


def feature_equality(binding: FeatureBinding, inputs: list[RobotInputs], contract: Contract = CONTRACT_V1) -> FeatureEquality:
    c_blocks, py_blocks = [], []
    chosen_same = refused = 0
    for tick in inputs:
        features, chosen, rc = binding.features_step(tick)
        step = _python_step(tick, contract)
        refused += rc < 0
        chosen_same += chosen == tuple(step.chosen) and rc == len(step.chosen)
        c_blocks.append(features)
        py_blocks.append(step.features)
    c_all, py_all = np.stack(c_blocks), np.stack(py_blocks)
    ulps = ulp_distance(c_all, py_all)
    batched = batched_same = batched_ulp = 0
    by_m: dict[int, list[int]] = {}
    for index, tick in enumerate(inputs):
        by_m.setdefault(len(tick.ages_s), []).append(index)
    for indices in by_m.values():
        if len(indices) < 2:  # build_step_features takes the one-robot path for n = 1
            continue
        rows = _batched([inputs[i] for i in indices], contract)
        batched += len(indices)
        group_ulps = ulp_distance(c_all[indices], rows).max(axis=1)
        batched_same += int((group_ulps == 0).sum())
        batched_ulp = max(batched_ulp, int(group_ulps.max()))
    return FeatureEquality(
        inputs=len(inputs),
        bit_identical=int((ulps.max(axis=1) == 0).sum()) if len(inputs) else 0,
        max_ulp=int(ulps.max()) if len(inputs) else 0,
        chosen_identical=int(chosen_same),
        batched_inputs=batched,
        batched_bit_identical=batched_same,
        batched_max_ulp=batched_ulp,
        refused=int(refused),
    )

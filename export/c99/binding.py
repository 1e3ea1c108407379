"""ctypes access to a generated library's feature step, window and whole decision (checks, tests, benchmarks).

The structs mirror ``swarm_policy.h`` (the C compiler and ctypes lay them out alike: natural
alignment, no packing).  The runtime needs none of this -- it builds features in Python and
calls only the network (:class:`runtime.policy_c.CLibrary`).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.policy_c import CLibrary

__all__ = ["RobotInputs", "FeatureBinding", "random_robot_inputs"]


@dataclass(frozen=True)
class RobotInputs:
    """One robot's tick as the firmware has it: distances (float32), poses (float32), ages (float64)."""

    own_distances_m: np.ndarray  # [8] float32
    own_pose: np.ndarray  # [3] float32
    neighbour_poses: np.ndarray  # [m, 3] float32
    neighbour_distances_m: np.ndarray  # [m, 8] float32
    ages_s: np.ndarray  # [m] float64
    previous_action: int


class FeatureBinding:
    """The C feature functions of a loaded :class:`CLibrary`, with numpy in and out."""

    def __init__(self, library: CLibrary, contract: Contract = CONTRACT_V1) -> None:
        self.contract = contract
        n_sensors, k, f = contract.n_sensors, contract.history_k, contract.features_per_step

        class Message(ctypes.Structure):
            _fields_ = [("pose", ctypes.c_float * 3), ("distances_m", ctypes.c_float * n_sensors),
                        ("age_s", ctypes.c_double)]

        class Window(ctypes.Structure):
            _fields_ = [("steps", (ctypes.c_float * f) * k), ("primed", ctypes.c_int32)]

        class Robot(ctypes.Structure):
            _fields_ = [("window", Window), ("previous_action", ctypes.c_int32)]

        self.Message, self.Window, self.Robot = Message, Window, Robot
        lib = library.handle
        vp = ctypes.c_void_p
        lib.swarm_features_step.argtypes = [vp, vp, vp, ctypes.c_int, ctypes.c_int, vp, vp]
        lib.swarm_features_step.restype = ctypes.c_int
        lib.swarm_reading_from_distance.argtypes = [ctypes.c_float]
        lib.swarm_reading_from_distance.restype = ctypes.c_float
        lib.swarm_window_reset.argtypes = [vp]
        lib.swarm_window_push.argtypes = [vp, vp]
        lib.swarm_robot_reset.argtypes = [vp]
        lib.swarm_robot_decide.argtypes = [vp, vp, vp, vp, ctypes.c_int, vp]
        lib.swarm_robot_decide.restype = ctypes.c_int
        self._lib = lib
        self._features = np.zeros(f, dtype=np.float32)
        self._chosen = np.zeros(contract.n_neighbours, dtype=np.int32)

    @property
    def cdll(self) -> ctypes.CDLL:
        """The bound library (a benchmark calls swarm_robot_decide on it with prepared arguments)."""
        return self._lib

    def messages(self, inputs: RobotInputs) -> ctypes.Array:
        m = len(inputs.ages_s)
        array = (self.Message * max(m, 1))()
        for i in range(m):
            array[i].pose[:] = [float(v) for v in inputs.neighbour_poses[i]]
            array[i].distances_m[:] = [float(v) for v in inputs.neighbour_distances_m[i]]
            array[i].age_s = float(inputs.ages_s[i])
        return array

    def features_step(self, inputs: RobotInputs) -> tuple[np.ndarray, tuple[int, ...], int]:
        """(features [33], chosen message indices nearest first, the C return value)."""
        own = np.ascontiguousarray(inputs.own_distances_m, dtype=np.float32)
        pose = np.ascontiguousarray(inputs.own_pose, dtype=np.float32)
        messages = self.messages(inputs)
        rc = self._lib.swarm_features_step(own.ctypes.data, pose.ctypes.data, ctypes.addressof(messages),
                                           len(inputs.ages_s), int(inputs.previous_action),
                                           self._features.ctypes.data, self._chosen.ctypes.data)
        chosen = tuple(int(i) for i in self._chosen if i >= 0)
        return self._features.copy(), chosen, int(rc)

    def reading(self, distance_m: float) -> float:
        return float(self._lib.swarm_reading_from_distance(distance_m))

    def new_robot(self) -> ctypes.Structure:
        robot = self.Robot()
        self._lib.swarm_robot_reset(ctypes.addressof(robot))
        return robot

    def decide(self, robot: ctypes.Structure, inputs: RobotInputs) -> tuple[int, np.ndarray]:
        """One whole decision on ``robot`` (features, window, network): (action, Q-values)."""
        own = np.ascontiguousarray(inputs.own_distances_m, dtype=np.float32)
        pose = np.ascontiguousarray(inputs.own_pose, dtype=np.float32)
        messages = self.messages(inputs)
        q = np.zeros(self.contract.n_actions, dtype=np.float32)
        action = self._lib.swarm_robot_decide(ctypes.addressof(robot), own.ctypes.data, pose.ctypes.data,
                                              ctypes.addressof(messages), len(inputs.ages_s), q.ctypes.data)
        return int(action), q

    @staticmethod
    def window_of(robot: ctypes.Structure) -> np.ndarray:
        return np.ctypeslib.as_array(robot.window.steps).copy()


def random_robot_inputs(count: int, rng: np.random.Generator, contract: Contract = CONTRACT_V1) -> list[RobotInputs]:
    """One-robot ticks covering the contract's cases.

    Distances inside and beyond the range, on the 1 cm grid's half-way points, 0, negative,
    +inf and NaN; 0-8 neighbour messages, some at the same position (ties), some with NaN or
    far-away poses; ages fresh, stale, exactly at the limit, a hair over it, negative, NaN;
    yaw anywhere in (-2 pi, 2 pi); every previous action.
    """
    n_sensors = contract.n_sensors
    limit = contract.max_message_age_s
    ages_pool = np.array([0.0, 0.1, 0.2, 0.4, limit, np.nextafter(limit, np.inf), 3 * contract.tau_s, 0.8, -0.1,
                          np.nan, np.inf])
    special = np.array([0.0, -0.05, np.inf, np.nan, contract.range_max_m, contract.range_min_m, 0.005, 0.015,
                        0.495, 0.505, 0.4999, 10.0], dtype=np.float64)

    def distances(shape: tuple[int, ...]) -> np.ndarray:
        d = rng.uniform(-0.02, 0.7, shape)
        pick = rng.random(shape) < 0.15
        d[pick] = rng.choice(special, size=int(pick.sum()))
        return d.astype(np.float32)

    out = []
    for _ in range(count):
        m = int(rng.integers(0, 9))
        pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-2 * np.pi, 2 * np.pi)], dtype=np.float32)
        nb = np.empty((m, 3), dtype=np.float32)
        nb[:, :2] = pose[:2] + rng.uniform(-1.5, 1.5, (m, 2))
        nb[:, 2] = rng.uniform(-np.pi, np.pi, m)
        if m >= 2 and rng.random() < 0.3:
            nb[1] = nb[0]  # two messages at one position: the earlier one must win
        if m and rng.random() < 0.1:
            nb[int(rng.integers(0, m)), 0] = np.nan
        if m and rng.random() < 0.1:
            nb[int(rng.integers(0, m)), :2] = pose[:2] + np.float32(3.0)  # beyond the distance scale
        ages = rng.choice(ages_pool, size=m) if rng.random() < 0.5 else rng.uniform(0.0, 0.7, m)
        out.append(RobotInputs(distances((n_sensors,)), pose, nb, distances((m, n_sensors)), ages.astype(np.float64),
                               int(rng.integers(0, contract.n_actions))))
    return out

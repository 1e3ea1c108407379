"""Builders of the records the tests send: SensorFrames and NeighbourStates on the wire grids.

Readings on the contract's 1 cm grid and float32 poses are what every link carries
exactly, so a record built here arrives field for field as it was sent.
"""

from __future__ import annotations

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.messages import NeighbourState, SensorFrame

__all__ = ["TEST_ROBOT", "on_reading_grid", "as_float32", "random_sensor_frame", "neighbour_state_near", "sensor_frame"]

#: the robot id the runtime tests use unless they need another
TEST_ROBOT = 3
_READING_GRID_M = 0.01


def on_reading_grid(values) -> tuple[float, ...]:
    """Distances on the contract's 1 cm grid (what every link carries exactly)."""
    return tuple(float(v) for v in np.round(np.asarray(values) / _READING_GRID_M) * _READING_GRID_M)


def as_float32(values) -> tuple[float, ...]:
    """``values`` rounded to float32, as poses travel."""
    return tuple(float(np.float32(v)) for v in values)


def random_sensor_frame(seq: int, rng: np.random.Generator, pose=None, robot: int = TEST_ROBOT,
                        time_s: float | None = None) -> SensorFrame:
    """A SensorFrame with random grid readings (every third sensor sees nothing) and, unless given, a random pose.

    ``time_s`` defaults to ``seq`` ticks of the contract (rounded to the millisecond).
    """
    readings = on_reading_grid(rng.uniform(0.0, 0.45, 8))
    readings = tuple(np.inf if k % 3 == 0 else r for k, r in enumerate(readings))
    if pose is None:
        pose = as_float32((rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3.0, 3.0)))
    return SensorFrame(robot, seq, round(seq * CONTRACT_V1.tau_s, 3) if time_s is None else time_s, readings, pose)


def neighbour_state_near(robot: int, seq: int, time_s: float, around: SensorFrame,
                         rng: np.random.Generator) -> NeighbourState:
    """Robot ``robot``'s NeighbourState from within 0.4 m (each axis) of ``around``'s pose, random grid readings."""
    x, y, _ = around.pose
    pose = as_float32((x + rng.uniform(-0.4, 0.4), y + rng.uniform(-0.4, 0.4), rng.uniform(-3.0, 3.0)))
    return NeighbourState(robot, seq, time_s, pose, on_reading_grid(rng.uniform(0.0, 0.45, 8)))


def sensor_frame(seq: int, robot: int = TEST_ROBOT) -> SensorFrame:
    """A fixed SensorFrame (some sensors seeing nothing) at ``seq`` ticks of the contract."""
    return SensorFrame(robot, seq, round(seq * CONTRACT_V1.tau_s, 3),
                       (0.12, np.inf, 0.3, 0.05, np.inf, 0.45, 0.2, 0.33), (0.25, -0.5, 1.0))

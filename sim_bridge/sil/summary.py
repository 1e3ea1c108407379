"""What a bridge run measured, tick by tick, and its JSON summary file.

:class:`EpisodeRecord` keeps the per-tick figures of one episode (total discrepancy D_T, poses,
actions, how many robots answered) and the evaluation protocol's episode end
(:class:`sim_bridge.world.episode.EpisodeMonitor`: settled, collisions), so ``swarm-sim`` and
``swarm-eval`` report the same quantities.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import Contract
from runtime.files import atomic_write_text
from sim_bridge.world.episode import EpisodeMonitor

__all__ = ["EpisodeRecord", "TickReport", "write_summary", "jsonable"]


@dataclass(frozen=True)
class TickReport:
    """What one tick did (the bridge prints one line per tick from it)."""

    tick: int  # ticks completed (1 = after the first step)
    total_discrepancy: float  # D_T
    discrepancy_per_robot: float  # D_T / n
    answered: int  # robots whose WheelCommand drove this step
    live: int
    collisions: int  # contact onsets so far
    wall_s: float


class EpisodeRecord:
    """Per-tick figures of one episode and its end by the evaluation protocol."""

    def __init__(self, contract: Contract, settle_ticks: int, settle_distance_m: float) -> None:
        self.monitor = EpisodeMonitor(contract, settle_ticks, settle_distance_m)
        self.initial_discrepancy_per_robot = math.nan
        self.final_discrepancy_per_robot = math.nan
        self.total_discrepancy: list[float] = []
        self.trajectory: list[list[list[float]]] = []
        self.actions: list[list[int]] = []
        self.answered: list[int] = []

    def start(self, poses: np.ndarray, discrepancy_per_robot: float) -> None:
        self.initial_discrepancy_per_robot = discrepancy_per_robot
        self.final_discrepancy_per_robot = discrepancy_per_robot
        self.monitor.start(poses)
        self.trajectory = [poses.tolist()]

    def add(self, tick: int, info: dict[str, Any], actions: list[int], answered: int) -> bool:
        """Record the step that completed ``tick``; True when the swarm has settled."""
        poses = info["poses"]
        settled = self.monitor.update(tick, poses)
        self.final_discrepancy_per_robot = info["discrepancy_per_robot"]
        self.total_discrepancy.append(info["total_discrepancy"])
        self.trajectory.append(poses.tolist())
        self.actions.append(actions)
        self.answered.append(answered)
        return settled

    def as_dict(self, steps: int) -> dict[str, Any]:
        """The episode part of the summary (per tick arrays included)."""
        m = self.monitor
        return {
            "settled": m.settled,
            "steps_to_end": m.steps_to_end if m.settled else steps,
            "initial_discrepancy_per_robot": self.initial_discrepancy_per_robot,
            "final_discrepancy_per_robot": self.final_discrepancy_per_robot,
            "collisions": m.collisions,
            "total_discrepancy": self.total_discrepancy,
            "answered": self.answered,
            "actions": self.actions,
            "trajectory": self.trajectory,
        }


def jsonable(value: Any) -> Any:
    """``value`` with non-finite floats as strings ("inf", "nan"), so strict JSON readers accept it."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def write_summary(path: str | Path, summary: dict[str, Any]) -> None:
    """The summary as JSON, atomically (``inf``/``nan`` written as strings)."""
    atomic_write_text(path, json.dumps(jsonable(summary), indent=1))

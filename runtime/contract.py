"""The observation/action contract: the ONE code path from twin to robot.

The policy's input window is built here and nowhere else.  The training
environment (``sim_bridge``) calls :func:`build_step_features` for all its robots at
once; the deployed runtime (``runtime.loop``) calls :func:`build_robot_step` for its one
robot (bit-identical blocks, plus which neighbours it chose, for the tick log).  Both push
the result into an :class:`ObservationWindow`; neither builds features its own way.  ``swarm-export`` writes
:meth:`Contract.to_dict` and :meth:`Contract.fingerprint` into the ONNX model, and
the runtime refuses a model whose contract differs from :data:`CONTRACT_V1`.

Contract v1 (the thesis' layout, 4 steps x 33 features, oldest step first):

======  =========  =============================================================
offset  features   meaning
======  =========  =============================================================
0       8          own readings, sensors ps0..ps7 (see ``sensor_angles_rad``)
8       8          neighbour 1 (nearest fresh neighbour): its 8 readings
16      1          neighbour 1: centre distance, ``min(d, distance_scale_m)/distance_scale_m``
17      1          neighbour 1: bearing in my body frame, ``wrap(atan2 - yaw)/pi`` in [-1, 1)
18      10         neighbour 2 (second nearest), same layout as neighbour 1
28      5          previous action (the action taken at the tick before), one-hot
======  =========  =============================================================

Readings.  A sensor sees a distance ``d`` measured from the body surface along its
ray.  ``d`` is first quantised to ``reading_quantum_m`` (1 cm: what MAVLink's
DISTANCE_SENSOR carries, so training sees what the robot will see).  Then
``reading = 0`` when nothing is within ``[range_min_m, range_max_m]`` (``d`` is
``inf``/``nan`` or beyond the maximum) and ``1 - (d - range_min_m) / (range_max_m -
range_min_m)`` otherwise, so 1 is the closest.  A distance below the minimum range
(touching) reads 1.

Neighbours.  A neighbour message carries the sender's pose and readings and has an
age (seconds since it was sent, as known by the receiver).  A message is *fresh*
when ``0 <= age_s <= max_message_age_s``.  The two nearest fresh neighbours, by
centre distance computed from my current pose and their reported pose, fill the
two neighbour blocks, nearest first.  Poses are quantised to float32 (what every
link carries) before any geometry.

Absent neighbour (fewer than two fresh neighbours): its block is readings 0,
distance 1 (as far as the scale can express) and bearing 0 -- the encoding of a
neighbour at or beyond ``distance_scale_m``, so "nobody near" and "nobody at all"
look alike to the policy.

Window.  :class:`ObservationWindow` keeps the last ``history_k`` step blocks,
oldest first, each block built from one tick.  At episode start the window is
padded by repeating the first block (whose previous action is "stop").
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.errors import ContractError

__all__ = [
    "Action",
    "Contract",
    "CONTRACT_V1",
    "ObservationWindow",
    "build_step_features",
    "build_robot_step",
    "RobotStep",
    "readings_from_distances",
    "distances_from_readings",
    "quantise_distances",
    "contract_diff",
]


class Action:
    """Action indices of contract v1 (Table 6.1 of the thesis)."""

    STOP = 0
    FORWARD = 1
    BACKWARD = 2
    ROTATE_CCW = 3
    ROTATE_CW = 4


@dataclass(frozen=True)
class Contract:
    """Every field that decides what the policy sees and what its outputs mean.

    Two contracts with equal fingerprints produce bit-identical windows for the
    same inputs.  Units are in the field names.
    """

    version: str = "swarm-contract/1"
    history_k: int = 4
    n_sensors: int = 8
    n_neighbours: int = 2
    n_actions: int = 5
    tau_s: float = 0.2
    # e-puck IR sensor directions ps0..ps7, counter-clockwise from the heading
    # (body x forward, y left).  ps0 is front-right, numbering runs clockwise.
    sensor_angles_rad: tuple[float, ...] = (
        -0.2967, -0.8029, -1.5708, -2.6180, 2.6180, 1.5708, 0.8029, 0.2967,
    )
    body_diameter_m: float = 0.070
    wheel_diameter_m: float = 0.041
    axle_length_m: float = 0.053
    range_min_m: float = 0.01
    range_max_m: float = 0.50
    reading_quantum_m: float = 0.01
    distance_scale_m: float = 2.0
    max_message_age_s: float = 0.6
    absent_neighbour_distance: float = 1.0
    absent_neighbour_bearing: float = 0.0
    # action index -> (linear velocity m/s, angular velocity rad/s, ccw positive)
    action_table: tuple[tuple[float, float], ...] = (
        (0.0, 0.0),
        (0.040, 0.0),
        (-0.040, 0.0),
        (0.0, 1.0),
        (0.0, -1.0),
    )
    action_names: tuple[str, ...] = (
        "stop", "forward 40 mm/s", "backward 40 mm/s", "rotate ccw 1 rad/s", "rotate cw 1 rad/s",
    )

    def __post_init__(self) -> None:
        if len(self.sensor_angles_rad) != self.n_sensors:
            raise ContractError(
                f"sensor_angles_rad has {len(self.sensor_angles_rad)} angles; n_sensors is {self.n_sensors}"
            )
        if len(self.action_table) != self.n_actions or len(self.action_names) != self.n_actions:
            raise ContractError(f"action_table and action_names must both have n_actions={self.n_actions} rows")
        if not 0 < self.range_min_m < self.range_max_m:
            raise ContractError("need 0 < range_min_m < range_max_m")

    # ---- layout ---------------------------------------------------------------------------
    @property
    def neighbour_block(self) -> int:
        """Features per neighbour: its readings, distance, bearing."""
        return self.n_sensors + 2

    @property
    def features_per_step(self) -> int:
        return self.n_sensors + self.n_neighbours * self.neighbour_block + self.n_actions

    @property
    def window_shape(self) -> tuple[int, int]:
        return (self.history_k, self.features_per_step)

    def feature_slices(self) -> dict[str, slice]:
        """Named slices into one step block, in layout order."""
        out: dict[str, slice] = {"own_readings": slice(0, self.n_sensors)}
        start = self.n_sensors
        for j in range(self.n_neighbours):
            out[f"neighbour{j + 1}_readings"] = slice(start, start + self.n_sensors)
            out[f"neighbour{j + 1}_distance"] = slice(start + self.n_sensors, start + self.n_sensors + 1)
            out[f"neighbour{j + 1}_bearing"] = slice(start + self.n_sensors + 1, start + self.n_sensors + 2)
            start += self.neighbour_block
        out["previous_action"] = slice(start, start + self.n_actions)
        return out

    # ---- identity -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every field plus the derived layout, JSON-ready."""
        data = dataclasses.asdict(self)
        data["features_per_step"] = self.features_per_step
        data["feature_layout"] = {k: [s.start, s.stop] for k, s in self.feature_slices().items()}
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def fingerprint(self) -> str:
        """sha256 (first 16 hex digits) over every field, canonical JSON."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Contract":
        """Rebuild a contract from :meth:`to_dict` output (derived keys ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in names:
                continue
            kwargs[key] = _tuplify(value)
        return cls(**kwargs)

    def wheel_speeds_mps(self, action: int) -> tuple[float, float]:
        """(left, right) wheel surface speeds in m/s for an action."""
        v, w = self.action_table[action]
        half_axle = self.axle_length_m / 2.0
        return v - w * half_axle, v + w * half_axle


def _tuplify(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


CONTRACT_V1 = Contract()


def contract_diff(mine: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """Names of the fields on which two contract dicts differ (sorted)."""
    keys = set(mine) | set(theirs)
    return sorted(k for k in keys if _tuplify(mine.get(k)) != _tuplify(theirs.get(k)))


# ---- features ---------------------------------------------------------------------------------
def quantise_distances(distances_m: np.ndarray, contract: Contract = CONTRACT_V1) -> np.ndarray:
    """Distances on the contract's grid (1 cm), ``inf`` for nothing within range.

    The twin applies this before readings leave the robot (in-process and over every
    link), so every transport carries the values exactly and no double rounding can
    make the deployed robot see something the trained policy did not.
    """
    d = np.asarray(distances_m, dtype=np.float64)
    quantised = np.round(d / contract.reading_quantum_m) * contract.reading_quantum_m
    with np.errstate(invalid="ignore"):
        seen = np.isfinite(quantised) & (quantised <= contract.range_max_m + 1e-9)
    return np.where(seen, quantised, np.inf)


def readings_from_distances(distances_m: np.ndarray, contract: Contract = CONTRACT_V1) -> np.ndarray:
    """Normalised readings in [0, 1] from ray distances (any shape; inf/nan = nothing seen).

    Idempotent on the output of :func:`quantise_distances` (it quantises first).
    """
    d = np.asarray(distances_m, dtype=np.float64)
    quantised = np.round(d / contract.reading_quantum_m) * contract.reading_quantum_m
    span = contract.range_max_m - contract.range_min_m
    with np.errstate(invalid="ignore"):
        reading = 1.0 - (np.maximum(quantised, contract.range_min_m) - contract.range_min_m) / span
        seen = np.isfinite(quantised) & (quantised <= contract.range_max_m + 1e-9)
    return np.where(seen, reading, 0.0).astype(np.float32)


def distances_from_readings(readings: np.ndarray, contract: Contract = CONTRACT_V1) -> np.ndarray:
    """The inverse of :func:`readings_from_distances`: metres from the body surface on the 1 cm
    grid, ``inf`` for a reading of 0 (nothing seen).

    Snapped back to the grid because the float32 reading does not round-trip exactly (2 cm
    would come back as 1.99999 cm).  A reading of 1 gives ``range_min_m`` (touching).
    """
    r = np.asarray(readings, dtype=np.float64)
    span = contract.range_max_m - contract.range_min_m
    q = contract.reading_quantum_m
    return np.where(r > 0.0, np.round((contract.range_min_m + (1.0 - r) * span) / q) * q, np.inf)


def _wrap_pi(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def build_step_features(
    own_readings: np.ndarray,
    own_pose: np.ndarray,
    neighbour_poses: np.ndarray,
    neighbour_readings: np.ndarray,
    neighbour_ages_s: np.ndarray,
    previous_actions: np.ndarray,
    contract: Contract = CONTRACT_V1,
) -> np.ndarray:
    """One step block per robot, batched over robots (the training environment's call).

    Shapes (n robots, m candidate neighbour messages per robot; m may be 0)::

        own_readings       [n, 8]     normalised readings (readings_from_distances)
        own_pose           [n, 3]     x_m, y_m, yaw_rad in the shared world frame
        neighbour_poses    [n, m, 3]  each message's sender pose
        neighbour_readings [n, m, 8]  each message's normalised readings
        neighbour_ages_s   [n, m]     age of each message; nan (or > limit) = no message
        previous_actions   [n]        action index taken at the previous tick
        -> features        [n, 33]    float32

    A deployed robot calls :func:`build_robot_step` instead (one robot, and it also says
    which neighbours it chose).  For n = 1 this function takes that one-robot path too; it
    returns bit-identical blocks, which ``tests/runtime/test_contract_fast_path.py`` checks
    against the batched path.
    """
    c = contract
    own_readings = np.asarray(own_readings, dtype=np.float32)
    own_pose = np.asarray(own_pose, dtype=np.float32).astype(np.float64)
    nb_pose = np.asarray(neighbour_poses, dtype=np.float32).astype(np.float64)
    nb_read = np.asarray(neighbour_readings, dtype=np.float32)
    ages = np.asarray(neighbour_ages_s, dtype=np.float64)
    prev = np.asarray(previous_actions)
    n = own_readings.shape[0]
    if own_readings.shape != (n, c.n_sensors) or own_pose.shape != (n, 3):
        raise ContractError(
            f"own_readings must be [n, {c.n_sensors}] and own_pose [n, 3]; got {own_readings.shape} and {own_pose.shape}"
        )
    if nb_pose.ndim != 3 or nb_pose.shape[0] != n or nb_pose.shape[2] != 3:
        raise ContractError(f"neighbour_poses must be [n, m, 3]; got {nb_pose.shape}")
    m = nb_pose.shape[1]
    if nb_read.shape != (n, m, c.n_sensors) or ages.shape != (n, m):
        raise ContractError(
            f"neighbour_readings must be [n, m, {c.n_sensors}] and neighbour_ages_s [n, m]; "
            f"got {nb_read.shape} and {ages.shape} for m={m}"
        )
    if prev.shape != (n,) or not ((prev >= 0) & (prev < c.n_actions)).all():
        raise ContractError(f"previous_actions must be [n] ints in 0..{c.n_actions - 1}; got {prev!r}")
    if n == 1:
        step = _one_robot_step(own_readings[0], own_pose[0], nb_pose[0], nb_read[0], ages[0], int(prev.astype(np.int64)[0]), c)
        return step.features[None]
    return _batched_features(own_readings, own_pose, nb_pose, nb_read, ages, prev, c)


def _batched_features(
    own_readings: np.ndarray,
    own_pose: np.ndarray,
    nb_pose: np.ndarray,
    nb_read: np.ndarray,
    ages: np.ndarray,
    prev: np.ndarray,
    c: Contract,
) -> np.ndarray:
    """The batched path of :func:`build_step_features` (inputs converted and checked there).

    One of the two places that apply the neighbour-selection rule (the module docstring),
    vectorised over robots; :func:`_one_robot_step` is the other, for one robot.
    """
    n = own_readings.shape[0]
    m = nb_pose.shape[1]
    out = np.zeros((n, c.features_per_step), dtype=np.float32)
    out[:, : c.n_sensors] = own_readings
    out[np.arange(n), c.features_per_step - c.n_actions + prev.astype(np.int64)] = 1.0

    # absent-neighbour encoding first; present neighbours overwrite it below
    for j in range(c.n_neighbours):
        base = c.n_sensors + j * c.neighbour_block
        out[:, base + c.n_sensors] = c.absent_neighbour_distance
        out[:, base + c.n_sensors + 1] = c.absent_neighbour_bearing
    if m == 0:
        return out

    dx = nb_pose[:, :, 0] - own_pose[:, None, 0]  # [n, m]
    dy = nb_pose[:, :, 1] - own_pose[:, None, 1]
    dist = np.hypot(dx, dy)
    with np.errstate(invalid="ignore"):
        fresh = np.isfinite(ages) & (ages >= 0.0) & (ages <= c.max_message_age_s) & np.isfinite(dist)
    key = np.where(fresh, dist, np.inf)
    # stable sort: ties resolved by message order, identical on every machine
    order = np.argsort(key, axis=1, kind="stable")[:, : c.n_neighbours]  # [n, <=2]
    rows = np.arange(n)[:, None]
    chosen_fresh = fresh[rows, order]  # [n, k]
    bearing = _wrap_pi(np.arctan2(dy, dx) - own_pose[:, None, 2]) / math.pi
    for j in range(order.shape[1]):
        sel = chosen_fresh[:, j]
        if not np.any(sel):
            continue
        idx = order[sel, j]
        who = np.nonzero(sel)[0]
        base = c.n_sensors + j * c.neighbour_block
        out[who, base : base + c.n_sensors] = nb_read[who, idx]
        out[who, base + c.n_sensors] = np.minimum(dist[who, idx], c.distance_scale_m) / c.distance_scale_m
        out[who, base + c.n_sensors + 1] = bearing[who, idx]
    return out


@dataclass(frozen=True)
class RobotStep:
    """One robot's step block and the neighbour messages it was built from.

    ``features`` [features_per_step] float32 (the caller owns it).  Per candidate message,
    in the order given: ``distances_m`` (centre distance from my pose, both float32-
    quantised) and ``fresh`` (``0 <= age_s <= max_message_age_s``).  ``chosen``: indices of
    the messages that fill the neighbour blocks, nearest first -- fresh ones with a finite
    distance, at most ``n_neighbours``.
    """

    features: np.ndarray
    distances_m: tuple[float, ...]
    fresh: tuple[bool, ...]
    chosen: tuple[int, ...]


def build_robot_step(
    own_readings: np.ndarray,
    own_pose: np.ndarray,
    neighbour_poses: np.ndarray,
    neighbour_readings: np.ndarray,
    neighbour_ages_s: np.ndarray,
    previous_action: int,
    contract: Contract = CONTRACT_V1,
) -> RobotStep:
    """One robot's step block (the deployed runtime's call); :func:`build_step_features` for n = 1.

    Shapes (m candidate neighbour messages, may be 0)::

        own_readings       [8]     normalised readings (readings_from_distances)
        own_pose           [3]     x_m, y_m, yaw_rad
        neighbour_poses    [m, 3]  each message's sender pose
        neighbour_readings [m, 8]  each message's normalised readings
        neighbour_ages_s   [m]     age of each message; nan (or > limit) = no message
        previous_action    int     action index taken at the previous tick

    The features are bit-identical to row 0 of :func:`build_step_features` on the same
    inputs with a leading axis of 1.
    """
    c = contract
    own_readings = np.asarray(own_readings, dtype=np.float32)
    own_pose = np.asarray(own_pose, dtype=np.float32).astype(np.float64)
    nb_pose = np.asarray(neighbour_poses, dtype=np.float32).astype(np.float64)
    nb_read = np.asarray(neighbour_readings, dtype=np.float32)
    ages = np.asarray(neighbour_ages_s, dtype=np.float64)
    prev = np.asarray(previous_action)
    if own_readings.shape != (c.n_sensors,) or own_pose.shape != (3,):
        raise ContractError(
            f"own_readings must be [{c.n_sensors}] and own_pose [3]; got {own_readings.shape} and {own_pose.shape}"
        )
    if nb_pose.ndim != 2 or nb_pose.shape[1] != 3:
        raise ContractError(f"neighbour_poses must be [m, 3]; got {nb_pose.shape}")
    m = nb_pose.shape[0]
    if nb_read.shape != (m, c.n_sensors) or ages.shape != (m,):
        raise ContractError(
            f"neighbour_readings must be [m, {c.n_sensors}] and neighbour_ages_s [m]; "
            f"got {nb_read.shape} and {ages.shape} for m={m}"
        )
    if prev.shape != () or not 0 <= prev < c.n_actions:
        raise ContractError(f"previous_action must be an int in 0..{c.n_actions - 1}; got {previous_action!r}")
    return _one_robot_step(own_readings, own_pose, nb_pose, nb_read, ages, int(prev), c)


@functools.lru_cache(maxsize=16)
def _absent_block(contract: Contract) -> np.ndarray:
    """A step block [F] with zero readings, no previous action and both neighbours absent (read-only)."""
    out = np.zeros(contract.features_per_step, dtype=np.float32)
    for j in range(contract.n_neighbours):
        base = contract.n_sensors + j * contract.neighbour_block
        out[base + contract.n_sensors] = contract.absent_neighbour_distance
        out[base + contract.n_sensors + 1] = contract.absent_neighbour_bearing
    out.setflags(write=False)
    return out


def _one_robot_step(
    own_readings: np.ndarray,
    own_pose: np.ndarray,
    nb_pose: np.ndarray,
    nb_read: np.ndarray,
    ages: np.ndarray,
    prev: int,
    c: Contract,
) -> RobotStep:
    """:func:`_batched_features` for one robot (inputs converted and checked by the caller).

    The second place that applies the neighbour-selection rule: plain Python over the m
    messages is several times cheaper than numpy's per-call overhead at the m a robot hears
    (and no slower up to ~50), which is what keeps a robot's whole step within its budget.
    Why it is bit-identical to the batched path on the same (converted) inputs:

    * distances and bearings come from the same ufuncs (``np.hypot``, ``np.arctan2``) on the
      same float64 values, each over a fresh contiguous array of the same length m as the
      batched [1, m] arrays, so numpy runs the same inner loop (SIMD or not);
    * the rest is IEEE arithmetic that is correctly rounded whether numpy or Python does it
      (subtraction, division, the float32 casts); Python's float ``%`` is the same algorithm as
      numpy's ``remainder`` (fmod, then the divisor's sign); comparisons are the same IEEE
      comparisons, and ``min(d, scale)`` picks the double ``np.minimum`` picks (``d`` is
      finite for a chosen neighbour);
    * selection: sorting the usable messages by (distance, message index) is exactly the
      batched stable argsort with the others keyed ``inf`` (usable distances are finite, so
      there are no NaN keys).
    """
    out = _absent_block(c).copy()
    out[: c.n_sensors] = own_readings
    out[c.features_per_step - c.n_actions + prev] = 1.0
    if nb_pose.shape[0] == 0:
        return RobotStep(out, (), (), ())
    x, y, yaw = own_pose
    dx = nb_pose[:, 0] - x
    dy = nb_pose[:, 1] - y
    dists = np.hypot(dx, dy).tolist()
    limit = c.max_message_age_s
    isfinite = math.isfinite
    fresh = [isfinite(a) and 0.0 <= a <= limit for a in ages.tolist()]
    usable = sorted([(d, i) for i, d in enumerate(dists) if fresh[i] and isfinite(d)])
    chosen = tuple(i for _, i in usable[: c.n_neighbours])
    if chosen:
        angles = np.arctan2(dy, dx).tolist()
        two_pi = 2.0 * math.pi
        scale = c.distance_scale_m
        for j, idx in enumerate(chosen):
            base = c.n_sensors + j * c.neighbour_block
            out[base : base + c.n_sensors] = nb_read[idx]
            out[base + c.n_sensors] = min(dists[idx], scale) / scale
            out[base + c.n_sensors + 1] = ((angles[idx] - yaw + math.pi) % two_pi - math.pi) / math.pi
    return RobotStep(out, tuple(dists), tuple(fresh), chosen)


class ObservationWindow:
    """The last ``history_k`` step blocks per robot, oldest first.

    ``push`` returns the window ``[n, history_k, features_per_step]`` to feed the
    policy.  The first push after ``reset`` fills every slot with that block, the
    contract's padding rule.  Rows can be reset individually (a robot that
    rejoins).
    """

    def __init__(self, n_robots: int, contract: Contract = CONTRACT_V1) -> None:
        self.contract = contract
        self._window = np.zeros((n_robots, contract.history_k, contract.features_per_step), dtype=np.float32)
        self._empty = np.ones(n_robots, dtype=bool)

    @property
    def n_robots(self) -> int:
        return self._window.shape[0]

    def reset(self, rows: np.ndarray | None = None) -> None:
        if rows is None:
            self._empty[:] = True
        else:
            self._empty[rows] = True

    def push(self, step_features: np.ndarray) -> np.ndarray:
        step = np.asarray(step_features, dtype=np.float32)
        if step.shape != (self.n_robots, self.contract.features_per_step):
            raise ContractError(
                f"step features must be [{self.n_robots}, {self.contract.features_per_step}]; got {step.shape}"
            )
        self._window[:, :-1] = self._window[:, 1:]
        self._window[:, -1] = step
        if np.any(self._empty):
            self._window[self._empty] = step[self._empty][:, None, :]
            self._empty[:] = False
        return self._window.copy()

    @property
    def window(self) -> np.ndarray:
        return self._window.copy()

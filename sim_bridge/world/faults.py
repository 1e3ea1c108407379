"""Sensor and communication fault models, as data.

A :class:`FaultProfile` says *how often* things go wrong (reading noise, reading
dropout, sensor failure, neighbour-message loss / latency / range, one robot failing
mid-episode).  A :class:`FaultModel` samples one episode's faults from a profile and
applies them tick by tick.  Nothing here knows about PyBullet: the training twin
feeds it ray-cast distances and robot positions, and the software-in-the-loop link
layer feeds it the same arrays, so both see the same faults for the same seed.

Presets ``none``, ``mild`` and ``harsh`` ship as TOML files in
``sim_bridge/world/fault_profiles/``; :func:`load_fault_profile` also accepts a path.

Randomness.  Every function takes an explicit :class:`numpy.random.Generator`; the
global RNG is never touched.  The number and order of draws depend only on the
profile and on the array shapes, never on the data (distances, positions, who is
alive), so a given seed gives the same faults whatever the robots do.  Draw order:

``reset(rng)``
    1. if ``sensor_failure_prob > 0``: ``rng.random((n, s))`` -- sensor fails when ``< p``;
    2. if also ``sensor_failure_stuck_fraction > 0``: ``rng.random((n, s))`` -- a failed
       sensor is stuck when ``< fraction``, then ``rng.uniform(range_min_m, range_max_m,
       (n, s))`` -- its stuck distance;
    3. if ``robot_failure_prob > 0``: ``rng.random()`` -- a robot fails when ``< p``, then
       ``rng.integers(n)`` -- which one, then ``rng.integers(earliest, latest + 1)`` -- when.
``apply_to_readings(distances_m, tick, rng)``
    1. if ``reading_noise_std_m > 0``: ``rng.normal(0, std, (n, s))``;
    2. if ``reading_dropout_prob > 0``: ``rng.random((n, s))`` -- dropped when ``< p``.
``deliveries(positions_m, tick, rng)``
    1. if ``message_loss_prob > 0``: ``rng.random((n, n))`` -- lost when ``< p``;
    2. if ``message_latency_jitter_ticks > 0``: ``rng.integers(0, jitter + 1, (n, n))``.

Every block is drawn in full (all robots, all sensors, all pairs, the diagonal
included) so the stream stays aligned.  With the identity profile (``none``) no
function draws anything and every input comes back unchanged, so a run with the
``none`` profile is bit-identical to a run without a fault model.

Departures from the thesis: the thesis trains and evaluates with perfect sensors and
perfect communication; this module is the toolkit's addition (thesis ch. 7 names
noise, delays and packet loss as what a real deployment must face).
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import logging
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, ContractError, SimulationError, UnknownNameError, check_known_keys

__all__ = [
    "EpisodeFaults",
    "FaultModel",
    "FaultProfile",
    "fault_profile_names",
    "load_fault_profile",
]

logger = logging.getLogger(__name__)

_PRESET_PACKAGE = "sim_bridge.world"
_PRESET_DIR = "fault_profiles"

_PROB_FIELDS = (
    "reading_dropout_prob",
    "sensor_failure_prob",
    "sensor_failure_stuck_fraction",
    "message_loss_prob",
    "robot_failure_prob",
)
_TICK_FIELDS = ("message_latency_ticks", "message_latency_jitter_ticks")


@dataclass(frozen=True)
class FaultProfile:
    """How often each fault happens.  Every default means "no fault".

    Fields (units in the names):

    - ``reading_noise_std_m``: std of zero-mean Gaussian noise added to every sensor
      distance before the contract normalises it; the result is clipped at 0 and an
      infinite distance ("nothing seen") stays infinite.
    - ``reading_dropout_prob``: per reading per tick, the reading becomes "nothing"
      (distance ``inf``, i.e. reading 0).
    - ``sensor_failure_prob``: per sensor per episode, the sensor fails for the whole
      episode.  A failed sensor is *stuck* with probability
      ``sensor_failure_stuck_fraction``: it reads a constant distance drawn uniformly
      in the contract's ``[range_min_m, range_max_m]`` at episode start (a fixed
      phantom obstacle, independent of what the sensor saw, so the fault does not
      depend on the trajectory).  The other failed sensors are *dead*: always
      ``inf``.  Noise and dropout do not touch a failed sensor.
    - ``message_loss_prob``: per sender -> receiver message per tick, the message is
      lost.
    - ``message_latency_ticks`` + uniform ``{0..message_latency_jitter_ticks}``: the
      delay of each delivered message, in control ticks.
    - ``message_range_m``: messages between robots whose centres are farther apart
      than this are not delivered (``inf``: no limit).
    - ``robot_failure_prob``: per episode, the probability that one robot (chosen
      uniformly) fails at a tick drawn uniformly in ``robot_failure_tick_range``
      (inclusive).  A failed robot stops moving, sends nothing and receives nothing.
    """

    name: str = "custom"
    reading_noise_std_m: float = 0.0
    reading_dropout_prob: float = 0.0
    sensor_failure_prob: float = 0.0
    sensor_failure_stuck_fraction: float = 0.0
    message_loss_prob: float = 0.0
    message_latency_ticks: int = 0
    message_latency_jitter_ticks: int = 0
    message_range_m: float = math.inf
    robot_failure_prob: float = 0.0
    robot_failure_tick_range: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"fault profile name must be a non-empty string, got {self.name!r}")
        for field in _PROB_FIELDS:
            value = _as_float(field, getattr(self, field))
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"fault profile {self.name!r}: {field} must be in [0, 1], got {value!r}")
            object.__setattr__(self, field, value)
        noise = _as_float("reading_noise_std_m", self.reading_noise_std_m)
        if not (math.isfinite(noise) and noise >= 0.0):
            raise ConfigError(
                f"fault profile {self.name!r}: reading_noise_std_m must be finite and >= 0, got {noise!r}"
            )
        object.__setattr__(self, "reading_noise_std_m", noise)
        for field in _TICK_FIELDS:
            value = _as_int(field, getattr(self, field))
            if value < 0:
                raise ConfigError(f"fault profile {self.name!r}: {field} must be an integer >= 0, got {value!r}")
            object.__setattr__(self, field, value)
        range_m = _as_float("message_range_m", self.message_range_m)
        if not range_m > 0.0:  # also rejects nan
            raise ConfigError(
                f"fault profile {self.name!r}: message_range_m must be > 0 (inf = no limit), got {range_m!r}"
            )
        object.__setattr__(self, "message_range_m", range_m)
        ticks = self.robot_failure_tick_range
        if isinstance(ticks, (str, bytes)) or not hasattr(ticks, "__len__") or len(ticks) != 2:
            raise ConfigError(
                f"fault profile {self.name!r}: robot_failure_tick_range must be [earliest, latest], got {ticks!r}"
            )
        earliest = _as_int("robot_failure_tick_range", ticks[0])
        latest = _as_int("robot_failure_tick_range", ticks[1])
        if not 0 <= earliest <= latest:
            raise ConfigError(
                f"fault profile {self.name!r}: robot_failure_tick_range must satisfy "
                f"0 <= earliest <= latest, got [{earliest}, {latest}]"
            )
        object.__setattr__(self, "robot_failure_tick_range", (earliest, latest))

    # ---- derived ---------------------------------------------------------------------------
    @property
    def is_identity(self) -> bool:
        """True when no fault can happen: the model then draws nothing and changes nothing."""
        return (
            not self.has_reading_faults
            and self.sensor_failure_prob == 0.0
            and not self.has_message_faults
            and self.robot_failure_prob == 0.0
        )

    @property
    def has_reading_faults(self) -> bool:
        """True when per-tick reading noise or dropout is on."""
        return self.reading_noise_std_m > 0.0 or self.reading_dropout_prob > 0.0

    @property
    def has_message_faults(self) -> bool:
        """True when loss, latency or range limits messages (robot failure aside)."""
        return (
            self.message_loss_prob > 0.0
            or self.message_latency_ticks > 0
            or self.message_latency_jitter_ticks > 0
            or math.isfinite(self.message_range_m)
        )

    @property
    def max_latency_ticks(self) -> int:
        """Largest delay a message can have: how much broadcast history the caller must keep."""
        return self.message_latency_ticks + self.message_latency_jitter_ticks

    # ---- (de)serialisation -----------------------------------------------------------------
    @classmethod
    def valid_keys(cls) -> tuple[str, ...]:
        """Keys accepted by :meth:`from_dict` and in a profile TOML file."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str | None = None) -> "FaultProfile":
        """Build a profile from a mapping; missing keys keep their "no fault" default.

        ``name`` overrides a ``name`` key in ``data``.  Infinite floats may be given as
        the string ``"inf"`` (what :meth:`to_dict` writes).  An unknown key raises
        :class:`ConfigError` naming it, the closest valid key and every valid key.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"a fault profile must be a table/mapping, got {type(data).__name__}")
        valid = cls.valid_keys()
        check_known_keys(data, valid, "fault profile")
        kwargs: dict[str, Any] = dict(data)
        if name is not None:
            kwargs["name"] = name
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str], name: str | None = None) -> "FaultProfile":
        """Read a profile TOML file (flat table of :meth:`valid_keys`).

        The name is ``name`` if given, else the file's ``name`` key, else the file stem.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read fault profile file {str(path)!r}: {exc.strerror or exc}") from exc
        return _profile_from_toml_text(text, origin=str(path), name=name, default_name=path.stem)

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready: the tick range as a list, an infinite float as ``"inf"``."""
        out: dict[str, Any] = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, float) and math.isinf(value):
                value = "inf"
            elif isinstance(value, tuple):
                value = list(value)
            out[field.name] = value
        return out

    def to_toml(self) -> str:
        """TOML text that :meth:`from_toml` reads back to an equal profile."""
        lines = []
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            lines.append(f"{field.name} = {_toml_value(value)}")
        return "\n".join(lines) + "\n"


def _as_float(field: str, value: Any) -> float:
    if isinstance(value, str) and value.strip().lower() in ("inf", "+inf", "infinity", "+infinity"):
        return math.inf
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"fault profile field {field} must be a number, got {value!r}")
    return float(value)


def _as_int(field: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"fault profile field {field} must be an integer, got {value!r}")
    return int(value)


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # shortest round-tripping form, valid TOML
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return str(value)


def _profile_from_toml_text(text: str, origin: str, name: str | None, default_name: str) -> FaultProfile:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"fault profile file {origin!r} is not valid TOML: {exc}") from exc
    if name is None and "name" not in data:
        name = default_name
    try:
        return FaultProfile.from_dict(data, name=name)
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from exc


def _preset_dir() -> Any:
    return importlib.resources.files(_PRESET_PACKAGE).joinpath(_PRESET_DIR)


def fault_profile_names() -> tuple[str, ...]:
    """Names of the shipped presets, sorted (``harsh``, ``mild``, ``none``)."""
    return tuple(
        sorted(entry.name[: -len(".toml")] for entry in _preset_dir().iterdir() if entry.name.endswith(".toml"))
    )


def load_fault_profile(name_or_path: str | os.PathLike[str]) -> FaultProfile:
    """A preset by name (``none``, ``mild``, ``harsh``) or a profile from a ``.toml`` path.

    A string is a path when it ends in ``.toml`` or contains a path separator.  An
    unknown preset name raises :class:`UnknownNameError` listing the presets.
    """
    if isinstance(name_or_path, os.PathLike):
        return FaultProfile.from_toml(name_or_path)
    if not isinstance(name_or_path, str):
        raise ConfigError(f"fault profile must be a preset name or a .toml path, got {name_or_path!r}")
    text = name_or_path.strip()
    if text.endswith(".toml") or os.sep in text or (os.altsep and os.altsep in text):
        return FaultProfile.from_toml(text)
    names = fault_profile_names()
    if text not in names:
        close = difflib.get_close_matches(text, names, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UnknownNameError(
            f"unknown fault profile {text!r}{hint}; presets: {', '.join(names)}; or give a path to a .toml file"
        )
    resource = _preset_dir().joinpath(f"{text}.toml")
    return _profile_from_toml_text(
        resource.read_text(encoding="utf-8"), origin=f"preset {text!r}", name=text, default_name=text
    )


@dataclass(frozen=True)
class EpisodeFaults:
    """One episode's sampled faults (what :meth:`FaultModel.reset` drew).

    Arrays are read-only.  ``stuck_distance_m`` is ``nan`` where a sensor is not stuck.
    ``failed_robot``/``failure_tick`` are ``None`` when no robot fails this episode.
    """

    failed_sensors: np.ndarray  # bool [n_robots, n_sensors], stuck or dead
    stuck_sensors: np.ndarray  # bool [n_robots, n_sensors], subset of failed_sensors
    stuck_distance_m: np.ndarray  # float [n_robots, n_sensors]
    failed_robot: int | None
    failure_tick: int | None

    @property
    def dead_sensors(self) -> np.ndarray:
        """Failed sensors that always read nothing."""
        return self.failed_sensors & ~self.stuck_sensors

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: failed sensors as ``[robot, sensor]`` pairs."""
        stuck = np.argwhere(self.stuck_sensors)
        return {
            "dead_sensors": np.argwhere(self.dead_sensors).tolist(),
            "stuck_sensors": [
                [int(r), int(s), float(self.stuck_distance_m[r, s])] for r, s in stuck
            ],
            "failed_robot": self.failed_robot,
            "failure_tick": self.failure_tick,
        }


class FaultModel:
    """Samples one episode's faults from a profile and applies them each tick.

    Call :meth:`reset` at every episode start, then per tick
    :meth:`apply_to_readings`, :meth:`robot_alive` and :meth:`deliveries`.  The
    caller (the environment, or the SIL radio) keeps a history of broadcast states
    and serves each delivered message from ``tick - latency`` with age ``latency *
    tau_s``; a message whose source tick is before the episode start is the caller's
    to drop.  See the module docstring for the fixed draw order.
    """

    def __init__(
        self,
        profile: FaultProfile,
        n_robots: int,
        n_sensors: int | None = None,
        *,
        contract: Contract = CONTRACT_V1,
    ) -> None:
        if not isinstance(profile, FaultProfile):
            raise ConfigError(f"profile must be a FaultProfile, got {type(profile).__name__}")
        n_sensors = contract.n_sensors if n_sensors is None else n_sensors
        if isinstance(n_robots, bool) or not isinstance(n_robots, (int, np.integer)) or n_robots < 1:
            raise ConfigError(f"n_robots must be an integer >= 1, got {n_robots!r}")
        if isinstance(n_sensors, bool) or not isinstance(n_sensors, (int, np.integer)) or n_sensors < 1:
            raise ConfigError(f"n_sensors must be an integer >= 1, got {n_sensors!r}")
        self.profile = profile
        self.n_robots = int(n_robots)
        self.n_sensors = int(n_sensors)
        self.contract = contract
        self._episode: EpisodeFaults | None = None
        self._off_diagonal = ~np.eye(self.n_robots, dtype=bool)
        self._off_diagonal.setflags(write=False)

    # ---- episode ---------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> EpisodeFaults:
        """Sample this episode's failed sensors and failing robot (see draw order)."""
        p = self.profile
        shape = (self.n_robots, self.n_sensors)
        failed = np.zeros(shape, dtype=bool)
        stuck = np.zeros(shape, dtype=bool)
        stuck_distance = np.full(shape, np.nan)
        if p.sensor_failure_prob > 0.0:
            failed = rng.random(shape) < p.sensor_failure_prob
            if p.sensor_failure_stuck_fraction > 0.0:
                stuck = failed & (rng.random(shape) < p.sensor_failure_stuck_fraction)
                draws = rng.uniform(self.contract.range_min_m, self.contract.range_max_m, shape)
                stuck_distance = np.where(stuck, draws, np.nan)
        failed_robot: int | None = None
        failure_tick: int | None = None
        if p.robot_failure_prob > 0.0:
            fails = rng.random() < p.robot_failure_prob
            robot = int(rng.integers(self.n_robots))
            earliest, latest = p.robot_failure_tick_range
            tick = int(rng.integers(earliest, latest + 1))
            if fails:
                failed_robot, failure_tick = robot, tick
        for array in (failed, stuck, stuck_distance):
            array.setflags(write=False)
        self._episode = EpisodeFaults(failed, stuck, stuck_distance, failed_robot, failure_tick)
        if failed_robot is not None or failed.any():
            logger.debug(
                "fault profile %s: %d dead, %d stuck sensors; robot %s fails at tick %s",
                p.name, int((failed & ~stuck).sum()), int(stuck.sum()), failed_robot, failure_tick,
            )
        return self._episode

    @property
    def episode(self) -> EpisodeFaults:
        """The faults sampled by the last :meth:`reset`."""
        if self._episode is None:
            raise SimulationError("FaultModel.reset(rng) must be called before using the fault model")
        return self._episode

    # ---- per tick --------------------------------------------------------------------------
    def apply_to_readings(self, distances_m: np.ndarray, tick: int, rng: np.random.Generator) -> np.ndarray:
        """Sensor distances ``[n_robots, n_sensors]`` (m, ``inf`` = nothing) as the faulty sensors report them.

        Noise (clipped at 0; ``inf`` stays ``inf``), then dropout (-> ``inf``), then
        failed sensors (dead -> ``inf``, stuck -> their stuck distance).  Returns a new
        array of the input's float dtype, or, when the profile has no sensor fault at
        all, the input itself (no copy, no draw).  ``tick`` is accepted for symmetry
        with the other per-tick calls; sensor faults do not depend on it.
        """
        episode = self.episode
        distances = np.asarray(distances_m)
        if distances.shape != (self.n_robots, self.n_sensors):
            raise ContractError(
                f"distances_m must have shape ({self.n_robots}, {self.n_sensors}), got {distances.shape}"
            )
        p = self.profile
        if not p.has_reading_faults and p.sensor_failure_prob == 0.0:
            return distances_m if isinstance(distances_m, np.ndarray) else distances
        dtype = distances.dtype if np.issubdtype(distances.dtype, np.floating) else np.dtype(np.float64)
        out = distances.astype(np.float64, copy=True)
        if p.reading_noise_std_m > 0.0:
            noise = rng.normal(0.0, p.reading_noise_std_m, out.shape)
            with np.errstate(invalid="ignore"):  # inf + x is inf; nan stays nan
                out = np.maximum(out + noise, 0.0)
        if p.reading_dropout_prob > 0.0:
            out[rng.random(out.shape) < p.reading_dropout_prob] = np.inf
        if p.sensor_failure_prob > 0.0:
            out[episode.dead_sensors] = np.inf
            out[episode.stuck_sensors] = episode.stuck_distance_m[episode.stuck_sensors]
        return out.astype(dtype, copy=False)

    def robot_alive(self, tick: int) -> np.ndarray:
        """bool ``[n_robots]``: False for the failed robot from its failure tick on."""
        episode = self.episode
        alive = np.ones(self.n_robots, dtype=bool)
        if episode.failed_robot is not None and tick >= episode.failure_tick:
            alive[episode.failed_robot] = False
        return alive

    def deliveries(
        self, positions_m: np.ndarray, tick: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Which broadcasts arrive this tick, and how late.

        ``positions_m`` are robot centres ``[n_robots, 2]`` (m).  Returns
        ``(delivered, latency_ticks)``, both ``[n_receiver, n_sender]``: ``delivered`` is
        False on the diagonal, for a failed sender or receiver, beyond
        ``message_range_m`` (strictly farther than it) and for a lost message;
        ``latency_ticks`` (int64) is the message's delay where delivered and 0
        elsewhere.  Fresh arrays each call.
        """
        episode = self.episode
        p = self.profile
        n = self.n_robots
        delivered = self._off_diagonal.copy()
        if episode.failed_robot is not None and tick >= episode.failure_tick:
            delivered[episode.failed_robot, :] = False
            delivered[:, episode.failed_robot] = False
        positions = np.asarray(positions_m, dtype=np.float64)
        if positions.shape != (n, 2):
            raise ContractError(f"positions_m must have shape ({n}, 2), got {positions.shape}")
        if math.isfinite(p.message_range_m):
            gap = positions[:, None, :] - positions[None, :, :]
            # sqrt, not a squared comparison, so the cut-off agrees with np.hypot/np.linalg.norm
            distance_m = np.sqrt(np.einsum("ijk,ijk->ij", gap, gap))
            delivered &= distance_m <= p.message_range_m
        if p.message_loss_prob > 0.0:
            delivered &= ~(rng.random((n, n)) < p.message_loss_prob)
        latency = np.full((n, n), p.message_latency_ticks, dtype=np.int64)
        if p.message_latency_jitter_ticks > 0:
            latency += rng.integers(0, p.message_latency_jitter_ticks + 1, (n, n), dtype=np.int64)
        latency[~delivered] = 0
        return delivered, latency

"""Training configuration: frozen dataclasses, loaded from TOML presets.

A run is a :class:`TrainConfig`: the task, the seed, the curriculum (a list of
:class:`StageConfig`, thesis Tables 6.2-6.5), the learner (:class:`DQNConfig`), the
replay memory (:class:`ReplayConfig`) and how the runner uses the machine
(:class:`RunnerConfig`).  Presets live in ``training/presets/<preset>/<task>.toml``;
``--config file.toml`` loads any file of the same shape, and every key is checked:
an unknown key is refused with the closest valid one.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from runtime.errors import ConfigError, UnknownNameError, check_known_keys
from training.algorithm import DQNConfig
from training.imitation import ExpertConfig
from training.modules import QNetworkConfig
from training.shaping import ShapingConfig

__all__ = [
    "StageConfig",
    "ReplayConfig",
    "RunnerConfig",
    "ExpertConfig",
    "ShapingConfig",
    "TrainConfig",
    "load_preset",
    "load_config_file",
    "preset_names",
    "config_from_mapping",
    "config_to_dict",
    "check_known_keys",
]


@dataclass(frozen=True)
class StageConfig:
    """One curriculum stage (a row of thesis Tables 6.2-6.5)."""

    robots: int
    episodes: int
    steps_per_episode: int
    initial_temperature: float
    learning_rate: float
    # random-start scale for this stage (max pairwise distance <= factor * d_r * n);
    # None = the task's own (thesis: 3).  A curriculum may start denser and widen it.
    start_spread_factor: float | None = None
    # several scales, one drawn per episode (uniformly, like runner.fault_profiles): starts
    # denser and sparser than the thesis' in one stage.  Empty = start_spread_factor alone.
    start_spread_factors: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.start_spread_factor is not None and not self.start_spread_factor > 0.0:
            raise ConfigError(f"stage start_spread_factor must be > 0 or absent; got {self.start_spread_factor}")
        object.__setattr__(self, "start_spread_factors", tuple(float(f) for f in self.start_spread_factors))
        if any(not f > 0.0 for f in self.start_spread_factors):
            raise ConfigError(f"stage start_spread_factors must all be > 0; got {list(self.start_spread_factors)}")
        if self.start_spread_factors and self.start_spread_factor is not None:
            raise ConfigError("give a stage start_spread_factor or start_spread_factors, not both")
        for name in ("robots", "episodes", "steps_per_episode"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"stage {name} must be an integer >= 1; got {value!r}")
        if self.robots < 2:
            raise ConfigError(f"stage robots must be >= 2 (a swarm); got {self.robots}")
        if not self.initial_temperature >= 0.0:
            raise ConfigError(f"stage initial_temperature must be >= 0; got {self.initial_temperature}")
        if not self.learning_rate > 0.0:
            raise ConfigError(f"stage learning_rate must be > 0; got {self.learning_rate}")


@dataclass(frozen=True)
class ReplayConfig:
    capacity: int = 500_000
    alpha: float = 0.9
    xi: float = 1e-3
    beta_start: float = 0.1
    beta_end: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.capacity, bool) or not isinstance(self.capacity, int) or self.capacity < 1:
            raise ConfigError(f"replay capacity must be an integer >= 1; got {self.capacity!r}")
        for name in ("beta_start", "beta_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"replay {name} must be in [0, 1]; got {getattr(self, name)}")


@dataclass(frozen=True)
class RunnerConfig:
    """How the runner spends the machine; none of these change the algorithm's definition."""

    updates_per_step: int = 1  # learner steps per environment step (thesis: 1)
    min_replay_before_learning: int = 0  # transitions stored before the first update
    checkpoint_every_episodes: int = 5
    torch_threads: int = 1
    exploration: str = "boltzmann"  # or "epsilon_greedy"
    min_temperature: float = 0.05  # below this the Boltzmann policy is greedy
    end_on_collision: bool = True  # thesis: a collision ends a training episode
    # the episode is "completed" when D_T falls below this (thesis: 1); 0 = never, so the
    # swarm also learns to hold a near-perfect formation instead of the episode ending there
    completed_total: float = 1.0
    # fault profiles drawn per episode (uniformly); ["none"] = no faults (thesis)
    fault_profiles: tuple[str, ...] = ("none",)

    def __post_init__(self) -> None:
        if self.exploration not in ("boltzmann", "epsilon_greedy"):
            raise ConfigError(f"exploration must be 'boltzmann' or 'epsilon_greedy'; got {self.exploration!r}")
        for name in ("updates_per_step", "checkpoint_every_episodes", "torch_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"runner {name} must be an integer >= 1; got {value!r}")
        if not self.fault_profiles:
            raise ConfigError("runner fault_profiles must name at least one profile (e.g. ['none'])")
        object.__setattr__(self, "fault_profiles", tuple(self.fault_profiles))


@dataclass(frozen=True)
class TrainConfig:
    task: str
    stages: tuple[StageConfig, ...]
    seed: int = 0
    learner: DQNConfig = field(default_factory=DQNConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    preset: str = "custom"
    notes: str = ""
    # Overrides of the task's discrepancy parameters for the training *reward* only
    # (TOML table ``[reward_task_params]``, keys = fields of the task's params dataclass,
    # e.g. ``sensing_range_m`` of aggregation).  Metrics, episode ends and evaluation keep
    # the task's own discrepancy.  Empty = the thesis reward exactly.
    reward_task_params: dict[str, float] = field(default_factory=dict)
    # Learning from an expert (TOML table ``[expert]``, ``swarm-train --expert``): None = pure RL,
    # the thesis.  Absent from a config's dict when None, so older configs read back equal.
    expert: ExpertConfig | None = None
    # Reward shaping terms on top of the thesis reward (``[shaping]``): None = the thesis reward.
    shaping: ShapingConfig | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", tuple(self.stages))
        if not self.stages and (self.expert is None or self.expert.dagger_episodes < 1):
            raise ConfigError("a training config needs at least one stage (or [expert] dagger_episodes >= 1: "
                              "imitation alone)")
        params = self.reward_task_params
        if not isinstance(params, Mapping):
            raise ConfigError(f"reward_task_params must be a table of name = number; got {params!r}")
        for key, value in params.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"reward_task_params.{key} must be a number; got {value!r}")
        object.__setattr__(self, "reward_task_params", {str(k): float(v) for k, v in sorted(params.items())})


_SECTIONS: dict[str, type] = {"learner": DQNConfig, "replay": ReplayConfig, "runner": RunnerConfig}
#: sections that are absent (None) unless the config has their table
_OPTIONAL_SECTIONS: dict[str, type] = {"expert": ExpertConfig, "shaping": ShapingConfig}


def _dataclass_from(cls: type, data: Mapping[str, Any], where: str) -> Any:
    names = [f.name for f in dataclasses.fields(cls)]
    check_known_keys(data, names, where)
    kwargs = dict(data)
    if cls is DQNConfig and isinstance(kwargs.get("network"), Mapping):
        net_names = [f.name for f in dataclasses.fields(QNetworkConfig)]
        check_known_keys(kwargs["network"], net_names, "learner.network")
        kwargs["network"] = QNetworkConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in kwargs["network"].items()})
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in kwargs.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad {where} settings: {exc}") from None


def config_from_mapping(data: Mapping[str, Any], *, preset: str = "custom") -> TrainConfig:
    """Build a TrainConfig from a TOML-shaped mapping, checking every key."""
    top = ["task", "seed", "notes", "stages", "reward_task_params", *_SECTIONS, *_OPTIONAL_SECTIONS]
    if data.get("algo", "ddqn") != "ddqn":  # a PPO file (training/presets/ppo/): another learner's shape
        raise ConfigError(f"this is an algo = {data['algo']!r} config; train it with swarm-train --algo {data['algo']}")
    check_known_keys(data, [*top, "algo"], "top-level")
    if "task" not in data or ("stages" not in data and "expert" not in data):
        raise ConfigError("a training config needs 'task' and at least one [[stages]] table")
    stages = []
    for k, stage in enumerate(data.get("stages", [])):
        stages.append(_dataclass_from(StageConfig, stage, f"stages[{k}]"))
    sections = {name: _dataclass_from(cls, data.get(name, {}), name) for name, cls in _SECTIONS.items()}
    for name, cls in _OPTIONAL_SECTIONS.items():
        sections[name] = _dataclass_from(cls, data[name], name) if name in data else None
    return TrainConfig(
        task=str(data["task"]),
        stages=tuple(stages),
        seed=int(data.get("seed", 0)),
        notes=str(data.get("notes", "")),
        preset=preset,
        reward_task_params=data.get("reward_task_params", {}),
        **sections,
    )


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """Plain dict (JSON/TOML-ready, no tuples) of a config; inverse of config_from_mapping."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {
                f.name: plain(getattr(value, f.name))
                for f in dataclasses.fields(value)
                if getattr(value, f.name) is not None  # TOML has no null: absent = default
            }
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, Mapping):
            return {k: plain(v) for k, v in value.items()}
        return value

    out = plain(config)
    out.pop("preset", None)
    return out


def _preset_root() -> Any:
    return resources.files("training").joinpath("presets")


def preset_names() -> tuple[str, ...]:
    return tuple(sorted(p.name for p in _preset_root().iterdir() if p.is_dir()))


def load_preset(preset: str, task: str, *, seed: int | None = None) -> TrainConfig:
    """The committed preset for a task, e.g. ``load_preset("fast", "dispersion")``."""
    from sim_bridge.world.tasks import task_names

    if preset not in preset_names():
        raise UnknownNameError(f"unknown preset {preset!r}; valid presets: {', '.join(preset_names())}")
    if task not in task_names():
        raise UnknownNameError(f"unknown task {task!r}; valid tasks: {', '.join(task_names())}")
    path = _preset_root().joinpath(preset, f"{task}.toml")
    if not path.is_file():
        have = sorted(p.name.removesuffix(".toml") for p in _preset_root().joinpath(preset).iterdir())
        raise UnknownNameError(f"preset {preset!r} has no file for task {task!r}; it has: {', '.join(have)}")
    config = config_from_mapping(tomllib.loads(path.read_text()), preset=preset)
    if config.task != task:
        raise ConfigError(f"preset file {path} is for task {config.task!r}, not {task!r}")
    return dataclasses.replace(config, seed=seed) if seed is not None else config


def load_config_file(path: str | Path, *, seed: int | None = None) -> TrainConfig:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    config = config_from_mapping(data, preset=f"file:{path.name}")
    return dataclasses.replace(config, seed=seed) if seed is not None else config

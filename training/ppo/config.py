"""PPO run configuration: frozen dataclasses, loaded from ``training/presets/ppo/<task>.toml``.

A PPO run is a :class:`PPOTrainConfig`: the task, the seed, the curriculum (a list of
:class:`PPOStageConfig`: the thesis' swarm sizes and episode lengths), the learner's settings
(:class:`PPOConfig`, the ``[ppo]`` table), the actor's network (``[network]``, the DDQN's
:class:`~training.modules.QNetworkConfig`: same LSTM, its 5 outputs read as action logits) and
the world's settings (``[runner]``: fault profiles, episode ends, checkpoints).  Every key is
checked: an unknown key is refused with the closest valid one.  The file says ``algo = "ppo"``;
the DDQN loader refuses it (and this one refuses a DDQN file), each naming the other.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from runtime.errors import ConfigError, UnknownNameError, check_known_keys
from training.modules import QNetworkConfig

__all__ = [
    "ALGO",
    "PRESET",
    "PPOStageConfig",
    "PPOConfig",
    "PPORunnerConfig",
    "PPOTrainConfig",
    "ppo_config_from_mapping",
    "ppo_config_to_dict",
    "load_ppo_preset",
    "load_ppo_config_file",
    "is_ppo_mapping",
]

#: the value of the ``algo`` key of a PPO file, and of ``--algo``
ALGO = "ppo"
#: the preset folder of the PPO presets (training/presets/ppo/<task>.toml)
PRESET = "ppo"
CRITICS = ("centralised", "local")


def _positive_int(owner: str, name: str, value: Any, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{owner} {name} must be an integer >= {minimum}; got {value!r}")


@dataclass(frozen=True)
class PPOStageConfig:
    """One curriculum stage: ``episodes`` episodes of ``steps_per_episode`` ticks with ``robots`` robots.

    The episodes are played ``swarms`` at a time (one PPO update per round), so a stage runs
    ``ceil(episodes / swarms)`` updates.
    """

    robots: int
    episodes: int
    steps_per_episode: int
    learning_rate: float
    # as the DDQN stages: one start spread (None = the task's own) or several, one drawn per episode
    start_spread_factor: float | None = None
    start_spread_factors: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("robots", "episodes", "steps_per_episode"):
            _positive_int("stage", name, getattr(self, name), 2 if name == "robots" else 1)
        if not self.learning_rate > 0.0:
            raise ConfigError(f"stage learning_rate must be > 0; got {self.learning_rate}")
        object.__setattr__(self, "start_spread_factors", tuple(float(f) for f in self.start_spread_factors))
        if self.start_spread_factor is not None and not self.start_spread_factor > 0.0:
            raise ConfigError(f"stage start_spread_factor must be > 0 or absent; got {self.start_spread_factor}")
        if any(not f > 0.0 for f in self.start_spread_factors):
            raise ConfigError(f"stage start_spread_factors must all be > 0; got {list(self.start_spread_factors)}")
        if self.start_spread_factors and self.start_spread_factor is not None:
            raise ConfigError("give a stage start_spread_factor or start_spread_factors, not both")


@dataclass(frozen=True)
class PPOConfig:
    """The ``[ppo]`` table: the learner (CleanRL's names where they exist)."""

    swarms: int = 8  # swarms stepped together in one process; one episode each per update
    gamma: float = 0.9  # thesis 6.1
    gae_lambda: float = 0.95
    update_epochs: int = 4
    minibatch_size: int = 1024  # robot-steps per gradient step
    clip_coef: float = 0.2
    clip_value_loss: bool = True
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    target_kl: float | None = None  # stop an update's epochs early above this approximate KL
    critic: str = "centralised"  # privileged global state (training only) or the actor's own window
    critic_lstm_units: int = 64
    critic_mlp: tuple[int, ...] = (64, 64)
    # potential-based shaping on top of the thesis reward: F = gamma Phi(s') - Phi(s) with
    # Phi_i = -potential_coef * log(1 + D_i); 0 = the thesis reward alone
    potential_coef: float = 0.0

    def __post_init__(self) -> None:
        for name in ("swarms", "update_epochs", "minibatch_size", "critic_lstm_units"):
            _positive_int("ppo", name, getattr(self, name))
        object.__setattr__(self, "critic_mlp", tuple(int(m) for m in self.critic_mlp))
        if any(m < 1 for m in self.critic_mlp):
            raise ConfigError(f"ppo critic_mlp sizes must be >= 1; got {list(self.critic_mlp)}")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"ppo {name} must be in [0, 1]; got {getattr(self, name)}")
        for name in ("clip_coef", "value_coef", "entropy_coef", "max_grad_norm", "potential_coef"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"ppo {name} must be >= 0; got {getattr(self, name)}")
        if self.target_kl is not None and not self.target_kl > 0.0:
            raise ConfigError(f"ppo target_kl must be > 0 or absent; got {self.target_kl}")
        if self.critic not in CRITICS:
            raise ConfigError(f"ppo critic must be one of {', '.join(CRITICS)}; got {self.critic!r}")


@dataclass(frozen=True)
class PPORunnerConfig:
    """The ``[runner]`` table: the world of the episodes and how the run uses the machine."""

    checkpoint_every_updates: int = 5
    torch_threads: int = 1
    end_on_collision: bool = True  # thesis 5.3.6: a collision ends a training episode
    completed_total: float = 1.0  # D_T below this ends the episode ("completed"); 0 = never
    fault_profiles: tuple[str, ...] = ("none",)  # one drawn per episode

    def __post_init__(self) -> None:
        for name in ("checkpoint_every_updates", "torch_threads"):
            _positive_int("runner", name, getattr(self, name))
        if not self.fault_profiles:
            raise ConfigError("runner fault_profiles must name at least one profile (e.g. ['none'])")
        object.__setattr__(self, "fault_profiles", tuple(self.fault_profiles))


@dataclass(frozen=True)
class PPOTrainConfig:
    task: str
    stages: tuple[PPOStageConfig, ...]
    seed: int = 0
    ppo: PPOConfig = field(default_factory=PPOConfig)
    network: QNetworkConfig = field(default_factory=QNetworkConfig)
    runner: PPORunnerConfig = field(default_factory=PPORunnerConfig)
    preset: str = "custom"
    notes: str = ""
    # as the DDQN's: the training reward's discrepancy with other task parameters
    reward_task_params: dict[str, float] = field(default_factory=dict)
    algo: str = ALGO

    def __post_init__(self) -> None:
        if not self.stages:
            raise ConfigError("a training config needs at least one stage")
        object.__setattr__(self, "stages", tuple(self.stages))
        if self.algo != ALGO:
            raise ConfigError(f"a PPO config has algo = {ALGO!r}; got {self.algo!r}")
        params = self.reward_task_params
        if not isinstance(params, Mapping) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in params.values()):
            raise ConfigError(f"reward_task_params must be a table of name = number; got {params!r}")
        object.__setattr__(self, "reward_task_params", {str(k): float(v) for k, v in sorted(params.items())})

    def updates_in(self, stage: PPOStageConfig) -> int:
        """PPO updates of a stage: one per round of ``swarms`` episodes."""
        return -(-stage.episodes // self.ppo.swarms)

    @property
    def updates_planned(self) -> int:
        return sum(self.updates_in(s) for s in self.stages)


def _section(cls: type, data: Mapping[str, Any], where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{where}] must be a table; got {data!r}")
    check_known_keys(data, [f.name for f in dataclasses.fields(cls)], where)
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except TypeError as exc:
        raise ConfigError(f"bad {where} settings: {exc}") from None


def is_ppo_mapping(data: Mapping[str, Any]) -> bool:
    return data.get("algo") == ALGO


def ppo_config_from_mapping(data: Mapping[str, Any], *, preset: str = "custom") -> PPOTrainConfig:
    """Build a PPOTrainConfig from a TOML-shaped mapping, checking every key."""
    top = ["algo", "task", "seed", "notes", "stages", "reward_task_params", "ppo", "network", "runner"]
    if data.get("algo", "ddqn") != ALGO:
        raise ConfigError(f"this is a {data.get('algo', 'ddqn')!r} config (no algo = \"ppo\"); train it with --algo ddqn")
    check_known_keys(data, top, "top-level")
    if "task" not in data or "stages" not in data:
        raise ConfigError("a training config needs 'task' and at least one [[stages]] table")
    stages = tuple(_section(PPOStageConfig, s, f"stages[{k}]") for k, s in enumerate(data["stages"]))
    return PPOTrainConfig(
        task=str(data["task"]),
        stages=stages,
        seed=int(data.get("seed", 0)),
        ppo=_section(PPOConfig, data.get("ppo", {}), "ppo"),
        network=_section(QNetworkConfig, data.get("network", {}), "network"),
        runner=_section(PPORunnerConfig, data.get("runner", {}), "runner"),
        preset=preset,
        notes=str(data.get("notes", "")),
        reward_task_params=data.get("reward_task_params", {}),
    )


def ppo_config_to_dict(config: PPOTrainConfig) -> dict[str, Any]:
    """Plain dict (JSON/TOML-ready) of a config; inverse of :func:`ppo_config_from_mapping`."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                    if getattr(value, f.name) is not None}  # TOML has no null: absent = default
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, Mapping):
            return {k: plain(v) for k, v in value.items()}
        return value

    out = plain(config)
    out.pop("preset", None)
    return out


def _preset_dir() -> Any:
    return resources.files("training").joinpath("presets", PRESET)


def load_ppo_preset(task: str, *, seed: int | None = None) -> PPOTrainConfig:
    """``training/presets/ppo/<task>.toml``."""
    from sim_bridge.world.tasks import task_names

    if task not in task_names():
        raise UnknownNameError(f"unknown task {task!r}; valid tasks: {', '.join(task_names())}")
    path = _preset_dir().joinpath(f"{task}.toml")
    if not path.is_file():
        have = sorted(p.name.removesuffix(".toml") for p in _preset_dir().iterdir() if p.name.endswith(".toml"))
        raise UnknownNameError(f"the ppo presets have no file for task {task!r}; they have: {', '.join(have)}")
    config = ppo_config_from_mapping(tomllib.loads(path.read_text()), preset=PRESET)
    if config.task != task:
        raise ConfigError(f"preset file {path} is for task {config.task!r}, not {task!r}")
    return dataclasses.replace(config, seed=seed) if seed is not None else config


def load_ppo_config_file(path: str | Path, *, seed: int | None = None) -> PPOTrainConfig:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    config = ppo_config_from_mapping(data, preset=f"file:{path.name}")
    return dataclasses.replace(config, seed=seed) if seed is not None else config

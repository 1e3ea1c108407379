"""The batched swarm environment: the twin, a task, a fault profile and the contract.

Arrays over agents, for speed::

    env = SwarmEnv(EnvConfig(task="dispersion", n_robots=5))
    obs, info = env.reset(seed=0)            # obs [n, 4, 33] float32
    obs, terminated, truncated, info = env.step(actions)   # actions int [n]

``terminated`` and ``truncated`` are episode-level booleans (the swarm shares one
episode, as in the thesis): *terminated* when the task is completed (D_T < 1), has
failed (D_T > 150 n) or, when ``end_on_collision`` is set (training, thesis 5.3.6), a
collision happened; *truncated* at the step limit.  ``info["end_reason"]`` names
which (``"completed"``, ``"diverged"``, ``"collision"``, ``"step_limit"`` or ``None``).

Per-agent rewards are not computed here (training does it with
:func:`sim_bridge.world.rewards.thesis_reward`); ``info`` carries everything they need:
``discrepancy`` D_i(t), ``discrepancy_prev`` D_i(t-1), ``discrepancy_only_moved``
D_i(t-1, t), ``moved`` (commanded a motion), ``collided``.  For reinforcement learning with
a library, use :mod:`sim_bridge.world.pettingzoo_env`: the same world as a PettingZoo
``ParallelEnv`` whose ``step`` returns the Gymnasium-style
``(observations, rewards, terminations, truncations, infos)`` per agent, rewards being the
thesis reward with the task's constants.

Observation pipeline, per tick, exactly what firmware and the radio would give a
robot: ray distances from the twin -> sensor faults -> the contract's 1 cm grid
-> normalised readings; each robot broadcasts (pose, readings); the fault model
decides which broadcasts reach whom and how late; each robot keeps the newest broadcast
delivered from each neighbour (a lost one leaves the previous in use, one tick older,
until the contract's age limit drops it: what ``swarm-runtime`` does); the contract's one function
:func:`runtime.contract.build_step_features` builds each robot's step block, and
:class:`runtime.contract.ObservationWindow` keeps the 4-step window.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.contract import (
    CONTRACT_V1,
    Action,
    Contract,
    ObservationWindow,
    build_step_features,
    quantise_distances,
    readings_from_distances,
)
from runtime.errors import ConfigError
from sim_bridge.world.faults import FaultModel, FaultProfile, load_fault_profile
from sim_bridge.world.tasks import TaskSpec, get_task
from sim_bridge.world.twin import StepResult, Twin, TwinConfig

__all__ = ["EnvConfig", "SwarmEnv", "TickSensing", "END_REASONS", "evaluation_seed"]

END_REASONS = ("completed", "diverged", "collision", "step_limit")


def evaluation_seed(run_seed: int, n_robots: int, test: int) -> int:
    """The environment seed of evaluation test ``test`` with ``n_robots`` robots.

    ``swarm-eval`` (in process) and ``swarm-sil`` (real processes) both use it, so the
    same ``--seed`` gives the same starts; it is a stream of its own, never one a
    training episode used.
    """
    return int(np.random.SeedSequence([run_seed, 0xE7A1, n_robots, test]).generate_state(1)[0])


@dataclass(frozen=True, eq=False)
class TickSensing:
    """What the world gave the robots at one tick: the inputs of every robot's observation.

    The software-in-the-loop bridge sends exactly these over the links, so a deployed
    runtime sees what the in-process observation was built from (one world code path).
    Arrays are read-only.

    - ``distances_m`` [n, n_sensors]: each firmware's readings (sensor faults applied, on
      the contract's 1 cm grid, ``inf`` = nothing in range);
    - ``poses`` [n, 3]: x_m, y_m, yaw_rad of every robot;
    - ``alive`` [n]: False for a robot the fault model has failed (it sends and hears nothing);
    - ``delivered``, ``latency_ticks`` [receiver, sender]: the fault model's radio verdict for
      the broadcasts of this tick (a message older than the episode is already dropped).
    """

    tick: int
    distances_m: np.ndarray
    poses: np.ndarray
    alive: np.ndarray
    delivered: np.ndarray
    latency_ticks: np.ndarray


@dataclass(frozen=True)
class EnvConfig:
    """One episode's setting.  ``faults`` is a preset name, a TOML path or a FaultProfile."""

    task: str
    n_robots: int
    max_steps: int = 200
    faults: str | FaultProfile = "none"
    end_on_collision: bool = True
    diverged_per_robot: float = 150.0  # D_T > 150 n ends the episode (thesis 6.1)
    completed_total: float = 1.0  # D_T < 1 ends the episode
    # None: TwinConfig(n_robots, start_spread_factor=the task's own), see TaskSpec
    twin: TwinConfig | None = field(default=None)

    def __post_init__(self) -> None:
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ConfigError(f"max_steps must be an integer >= 1; got {self.max_steps!r}")
        if isinstance(self.n_robots, bool) or not isinstance(self.n_robots, int) or self.n_robots < 2:
            raise ConfigError(f"n_robots must be an integer >= 2 (a swarm); got {self.n_robots!r}")


class SwarmEnv:
    """Batched environment; see the module docstring."""

    def __init__(self, config: EnvConfig, contract: Contract = CONTRACT_V1) -> None:
        self.config = config
        self.contract = contract
        self.task: TaskSpec = get_task(config.task)
        self.task.validate_robot_count(config.n_robots)
        profile = config.faults if isinstance(config.faults, FaultProfile) else load_fault_profile(config.faults)
        self.fault_profile = profile
        n = config.n_robots
        twin_config = (
            config.twin
            if config.twin is not None
            else TwinConfig(n_robots=n, start_spread_factor=self.task.start_spread_factor)
        )
        if twin_config.n_robots != n:
            raise ConfigError(f"twin config has n_robots={twin_config.n_robots} but the environment has {n}")
        self.twin = Twin(twin_config, contract=contract)
        self.faults = FaultModel(profile, n, contract.n_sensors, contract=contract)
        self._window = ObservationWindow(n, contract)
        history = profile.max_latency_ticks + 1
        # ring buffers of what each robot broadcast at recent ticks (latency serves older ones)
        self._sent_pose = np.zeros((history, n, 3))
        self._sent_readings = np.zeros((history, n, contract.n_sensors), dtype=np.float32)
        # what each receiver holds of each sender: the newest broadcast it was delivered
        # (a robot keeps a neighbour's last state until the contract calls it stale)
        self._held_pose = np.zeros((n, n, 3))
        self._held_readings = np.zeros((n, n, contract.n_sensors), dtype=np.float32)
        self._held_sent_tick = np.full((n, n), -1, dtype=np.int64)  # -1: nothing held
        self._fault_rng = np.random.default_rng(0)
        self._tick = 0
        self._prev_actions = np.zeros(n, dtype=np.int64)
        self._discrepancy = np.zeros(n)
        self._sensing: TickSensing | None = None
        self._needs_reset = True
        self._ended = False

    @property
    def n_robots(self) -> int:
        return self.config.n_robots

    @property
    def tick(self) -> int:
        return self._tick

    # ---- episode ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Random start (thesis 6.1) and the first observation window.

        The same seed gives the same start, faults and trajectory for the same actions.
        The twin and the fault model draw from independent streams of the seed.
        """
        twin_seed, fault_seed = np.random.SeedSequence(seed).spawn(2)
        self.twin.reset(int(twin_seed.generate_state(1)[0]))
        self._fault_rng = np.random.default_rng(fault_seed)
        self.faults.reset(self._fault_rng)
        self._tick = 0
        self._prev_actions[:] = Action.STOP
        self._window.reset()
        self._held_sent_tick[:] = -1
        self._discrepancy = self.task.discrepancy(self.twin.positions)
        self._needs_reset = False
        self._ended = False
        obs = self._observe()
        info = self._info(
            discrepancy_prev=self._discrepancy,
            only_moved=self._discrepancy,
            moved=np.zeros(self.n_robots, dtype=bool),
            collided=np.zeros(self.n_robots, dtype=bool),
            end_reason=None,
        )
        return obs, info

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, bool, bool, dict]:
        """One tick with ``actions`` int [n] (contract action indices): ``(obs, terminated, truncated, info)``.

        No reward (see the module docstring: ``thesis_reward`` of ``info``, or the PettingZoo adapter).
        """
        if self._needs_reset:
            raise ConfigError("call reset() before step()")
        if self._ended:
            raise ConfigError("the episode has ended (terminated or truncated); call reset()")
        acts = np.asarray(actions)
        n = self.n_robots
        if acts.shape != (n,) or not np.issubdtype(acts.dtype, np.integer):
            raise ConfigError(f"actions must be an int array of shape ({n},); got {acts.dtype} {acts.shape}")
        if np.any((acts < 0) | (acts >= self.contract.n_actions)):
            raise ConfigError(f"actions must be in 0..{self.contract.n_actions - 1}; got {acts.tolist()}")
        alive = self.faults.robot_alive(self._tick)
        # a failed robot stops moving whatever its policy says
        acts = np.where(alive, acts, Action.STOP).astype(np.int64)
        prev_positions = self.twin.positions
        result = self.twin.step_actions(acts, frozen=~alive)
        return self._after_motion(prev_positions, result, acts, acts != Action.STOP)

    def step_velocities(
        self, v_mps: np.ndarray, w_radps: np.ndarray, actions: np.ndarray | None = None
    ) -> tuple[np.ndarray, bool, bool, dict]:
        """:meth:`step` with body velocities [n] (m/s, rad/s ccw) instead of action indices.

        For the software-in-the-loop bridge, whose robots send wheel commands.  ``actions``
        [n] are the action indices that produced the commands (-1: not a policy action,
        e.g. a failsafe stop or a robot that did not answer); they only feed this
        environment's own "previous action" feature (-1 counts as stop).  Everything else
        (failed robots frozen, collisions, discrepancy, end of episode, the next
        observation) is :meth:`step`'s code path.  A command equal to a row of the
        contract's action table moves a robot exactly as that action does in :meth:`step`.
        """
        if self._needs_reset:
            raise ConfigError("call reset() before step_velocities()")
        if self._ended:
            raise ConfigError("the episode has ended (terminated or truncated); call reset()")
        n = self.n_robots
        v = np.asarray(v_mps, dtype=np.float64)
        w = np.asarray(w_radps, dtype=np.float64)
        if v.shape != (n,) or w.shape != (n,):
            raise ConfigError(f"v_mps and w_radps must have shape ({n},); got {v.shape} and {w.shape}")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            raise ConfigError("v_mps and w_radps must be finite (0 for a robot that holds still)")
        if actions is None:
            acts = np.full(n, -1, dtype=np.int64)
        else:
            acts = np.asarray(actions)
            if acts.shape != (n,) or not np.issubdtype(acts.dtype, np.integer):
                raise ConfigError(f"actions must be an int array of shape ({n},); got {acts.dtype} {acts.shape}")
            if np.any((acts < -1) | (acts >= self.contract.n_actions)):
                raise ConfigError(f"actions must be -1 or in 0..{self.contract.n_actions - 1}; got {acts.tolist()}")
        alive = self.faults.robot_alive(self._tick)
        prev_actions = np.where(alive & (acts >= 0), acts, Action.STOP).astype(np.int64)
        moved = alive & ((v != 0.0) | (w != 0.0))
        prev_positions = self.twin.positions
        result = self.twin.step_velocities(np.where(alive, v, 0.0), np.where(alive, w, 0.0), frozen=~alive)
        return self._after_motion(prev_positions, result, prev_actions, moved)

    def _after_motion(
        self, prev_positions: np.ndarray, result: StepResult, acts: np.ndarray, moved: np.ndarray
    ) -> tuple[np.ndarray, bool, bool, dict]:
        n = self.n_robots
        # a robot hit while standing still has collided too (it gets U_C like the mover)
        collided = result.collided.copy()
        for i, j in result.contacts:
            collided[i] = collided[j] = True
        positions = self.twin.positions
        discrepancy_prev = self._discrepancy
        self._discrepancy = self.task.discrepancy(positions)
        only_moved = self.task.discrepancy_only_moved(prev_positions, positions)
        self._prev_actions = acts
        self._tick += 1
        obs = self._observe()

        total = float(self._discrepancy.sum())
        end_reason = None
        if self.config.end_on_collision and bool(collided.any()):
            end_reason = "collision"
        elif total < self.config.completed_total:
            end_reason = "completed"
        elif total > self.config.diverged_per_robot * n:
            end_reason = "diverged"
        elif self._tick >= self.config.max_steps:
            end_reason = "step_limit"
        terminated = end_reason in ("completed", "diverged", "collision")
        truncated = end_reason == "step_limit"
        self._ended = terminated or truncated
        info = self._info(
            discrepancy_prev=discrepancy_prev,
            only_moved=only_moved,
            moved=moved,
            collided=collided,
            end_reason=end_reason,
        )
        return obs, terminated, truncated, info

    def close(self) -> None:
        self.twin.close()

    def __enter__(self) -> "SwarmEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def sensing(self) -> TickSensing:
        """The inputs of the current observation (the tick of the last reset/step).

        Reading it draws nothing: it is what :meth:`reset`/:meth:`step` already sampled.
        """
        if self._sensing is None:
            raise ConfigError("call reset() before reading sensing")
        return self._sensing

    # ---- internals -------------------------------------------------------------------------
    def sensor_distances(self) -> np.ndarray:
        """What each robot's firmware reports this tick: faulted distances on the contract grid."""
        raw = self.twin.ray_distances()
        faulted = self.faults.apply_to_readings(raw, self._tick, self._fault_rng)
        return quantise_distances(faulted, self.contract)

    def _observe(self) -> np.ndarray:
        poses = self.twin.poses
        distances = self.sensor_distances()
        readings = readings_from_distances(distances, self.contract)
        slot = self._tick % self._sent_pose.shape[0]
        self._sent_pose[slot] = poses
        self._sent_readings[slot] = readings
        delivered, latency = self.faults.deliveries(poses[:, :2], self._tick, self._fault_rng)
        # a message older than the episode does not exist
        delivered &= latency <= self._tick
        # keep the newest delivered broadcast per (receiver, sender), as the runtime does; a
        # lost, out-of-range or late message leaves the last one held, with its growing age
        sent_tick = self._tick - latency
        newer = delivered & (sent_tick > self._held_sent_tick)  # [receiver, sender]
        if newer.any():
            recv, send = np.nonzero(newer)
            slot_of = sent_tick[recv, send] % self._sent_pose.shape[0]
            self._held_pose[recv, send] = self._sent_pose[slot_of, send]
            self._held_readings[recv, send] = self._sent_readings[slot_of, send]
            self._held_sent_tick[recv, send] = sent_tick[recv, send]
        held = self._held_sent_tick >= 0
        nb_pose = self._held_pose  # [n, n, 3]
        nb_readings = self._held_readings  # [n, n, 8]
        # the contract drops states older than its age limit (absent-neighbour encoding)
        ages = np.where(held, (self._tick - self._held_sent_tick) * self.contract.tau_s, np.nan)
        sensing = TickSensing(
            self._tick, np.asarray(distances, dtype=np.float64).copy(), poses.copy(),
            self.faults.robot_alive(self._tick), delivered.copy(), latency.copy(),
        )
        for array in (sensing.distances_m, sensing.poses, sensing.alive, sensing.delivered, sensing.latency_ticks):
            array.setflags(write=False)
        self._sensing = sensing
        step = build_step_features(readings, poses, nb_pose, nb_readings, ages, self._prev_actions, self.contract)
        return self._window.push(step)

    def _info(self, *, discrepancy_prev, only_moved, moved, collided, end_reason) -> dict:
        n = self.n_robots
        return {
            "tick": self._tick,
            "discrepancy": self._discrepancy.copy(),
            "discrepancy_prev": np.asarray(discrepancy_prev).copy(),
            "discrepancy_only_moved": np.asarray(only_moved).copy(),
            "total_discrepancy": float(self._discrepancy.sum()),
            "discrepancy_per_robot": float(self._discrepancy.sum()) / n,
            "moved": np.asarray(moved, dtype=bool),
            "collided": np.asarray(collided, dtype=bool),
            "alive": self.faults.robot_alive(self._tick),
            "poses": self.twin.poses,
            "end_reason": end_reason,
        }

"""Learning from an expert before and during DDQN (TOML table ``[expert]``, ``swarm-train --expert``).

The recipe (DAgger, Ross et al. 2011, with the losses of DQfD, Hester et al. 2018)::

    imitation phase, episodes k = 0 .. dagger_episodes-1         (metrics rows: stage 0)
        mix_k = mix_start -> mix_end (linear)                     # DAgger's beta
        every tick, every robot: a_E = expert(ground truth)       # the label
                                 a   = a_E with prob mix_k, else argmax Q(window)   # who drives
        (window, a, r, window', terminated, a_E) -> prioritized replay
        updates: L = dagger_td_weight * L_TD (Double DQN, n-step if set) + margin_weight * L_E
    then the preset's RL stages, from the imitation's network (online = target)
        Boltzmann exploration on Q as usual; labels stored while rl_margin_weight > 0
        updates: L = L_TD + rl_margin_weight * L_E

``L_E`` is DQfD's large-margin loss on labelled rows, ``max_a [Q(s, a) + m [a != a_E]] - Q(s, a_E)``
(:meth:`training.algorithm.DoubleDQN.update`): the expert's action must beat every other by the
margin ``m``, and the TD loss keeps the Q-values on the task's reward scale, so the RL stages go
on from a network whose values mean something (behaviour cloning's logits would not).  The student
only ever sees its own contract window; the expert sees what it sees (:mod:`training.experts`).

Copycat.  The window holds the robot's previous action (contract v1), and an expert's actions
run in streaks, so "do what I did last tick" predicts the label well while the expert drives --
and once the student drives, it repeats its own actions: it spins or drives off (de Haan et al.
2019, causal confusion in imitation).  ``scramble_previous_action`` p: L_E scores a copy of the
batch in which a share p of the rows carry a random previous action in every step of the window,
so the label cannot be read off it; the TD loss keeps the true windows.

Departures from DAgger and DQfD (deliberate): the expert labels every state the student visits for
free (the twin is there), so no separate demonstration set is kept and no data set is aggregated
beyond the replay memory; demonstrations get no priority bonus; the IS weights also weight L_E.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.errors import ConfigError

__all__ = ["ExpertConfig", "linear_schedule", "mix_actions", "scramble_previous_action"]


@dataclass(frozen=True)
class ExpertConfig:
    """The expert and how the student learns from it; the defaults are the recipe ``--expert`` adds."""

    name: str = "global"  # training.experts.load_expert: global, rule, global:<task>, rule:<task>[:k=v]
    # ---- imitation phase (before the RL stages) ----
    dagger_episodes: int = 40
    dagger_robots: tuple[int, ...] = ()  # swarm size of episode k: cycled; () = the first stage's
    dagger_steps: int = 250
    dagger_spread_factors: tuple[float, ...] = ()  # drawn per episode; () = the task's own start
    dagger_fault_profiles: tuple[str, ...] = ()  # drawn per episode; () = the runner's fault_profiles
    mix_start: float = 1.0  # probability a robot executes the expert's action, first episode
    mix_end: float = 0.0  # ... last episode (the student drives alone)
    dagger_learning_rate: float = 1e-3
    dagger_updates_per_step: int = 1
    # ---- DQfD losses ----
    margin_m: float = 0.8  # m of L_E (DQfD: 0.8)
    margin_weight: float = 1.0  # lambda of L_E in the imitation phase
    dagger_td_weight: float = 1.0  # weight of L_TD in the imitation phase (0: behaviour cloning by L_E alone)
    # share of rows whose previous-action features L_E sees replaced by a random action's (0: none)
    scramble_previous_action: float = 0.0
    rl_margin_weight: float = 0.0  # lambda of L_E in the RL stages: 0 = plain DDQN fine-tuning

    def __post_init__(self) -> None:
        object.__setattr__(self, "dagger_robots", tuple(int(r) for r in self.dagger_robots))
        object.__setattr__(self, "dagger_spread_factors", tuple(float(f) for f in self.dagger_spread_factors))
        object.__setattr__(self, "dagger_fault_profiles", tuple(str(f) for f in self.dagger_fault_profiles))
        for name in ("dagger_episodes",):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"expert {name} must be an integer >= 0; got {value!r}")
        for name in ("dagger_steps", "dagger_updates_per_step"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"expert {name} must be an integer >= 1; got {value!r}")
        if any(r < 2 for r in self.dagger_robots):
            raise ConfigError(f"expert dagger_robots must all be >= 2; got {list(self.dagger_robots)}")
        if any(not f > 0.0 for f in self.dagger_spread_factors):
            raise ConfigError(f"expert dagger_spread_factors must all be > 0; got {list(self.dagger_spread_factors)}")
        for name in ("mix_start", "mix_end", "scramble_previous_action"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"expert {name} must be in [0, 1]; got {getattr(self, name)}")
        for name in ("margin_m", "margin_weight", "rl_margin_weight", "dagger_learning_rate", "dagger_td_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"expert {name} must be a finite number >= 0; got {value!r}")
        if not self.dagger_learning_rate > 0.0:
            raise ConfigError(f"expert dagger_learning_rate must be > 0; got {self.dagger_learning_rate}")

    def mix(self, episode: int) -> float:
        """DAgger's beta for imitation episode ``episode`` (0-based)."""
        return linear_schedule(self.mix_start, self.mix_end, episode, self.dagger_episodes)

    def robots(self, episode: int, default: int) -> int:
        return self.dagger_robots[episode % len(self.dagger_robots)] if self.dagger_robots else default


def linear_schedule(start: float, end: float, index: int, count: int) -> float:
    """``start`` at index 0, ``end`` at index count-1, linear between (``start`` when count <= 1)."""
    if count <= 1:
        return float(start)
    return float(start + (end - start) * min(max(index, 0), count - 1) / (count - 1))


def mix_actions(expert: np.ndarray, student: np.ndarray, mix: float, rng: np.random.Generator) -> np.ndarray:
    """Per robot: the expert's action with probability ``mix``, else the student's ([n] int64).

    One uniform draw per robot every tick, whatever ``mix`` is, so the stream a seeded run
    draws does not depend on the schedule's values.
    """
    take = rng.random(expert.shape[0]) < mix
    return np.where(take, expert, student).astype(np.int64)


def scramble_previous_action(obs: np.ndarray, share: float, rng: np.random.Generator, prev_slice: slice) -> np.ndarray:
    """A copy of windows [B, K, F] whose rows (a share ``share``) carry a random previous action.

    The same random one-hot goes into every step of a chosen row's window.
    """
    out = np.array(obs, dtype=np.float32, copy=True)
    b, n_actions = out.shape[0], prev_slice.stop - prev_slice.start
    rows = np.flatnonzero(rng.random(b) < share)
    if rows.size:
        one_hot = np.eye(n_actions, dtype=np.float32)[rng.integers(n_actions, size=rows.size)]  # [r, A]
        out[rows, :, prev_slice] = one_hot[:, None, :]
    return out

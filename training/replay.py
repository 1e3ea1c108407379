"""Prioritized replay memory (thesis 4.x, 5.7, 6.1; Schaul et al. proportional variant).

The memory stores one transition per row: the window ``obs`` [4, 33] an agent saw, the action
it took, the reward, the next window and whether the episode *terminated* there.  Which agent
produced a row is not stored (thesis 5.7: irrelevant for training).

Priorities follow eq. (4.7): ``p_j = |delta_j| + xi``.  The trees hold ``p_j ** alpha``, so a
transition is sampled with probability ``P_j = p_j^alpha / sum_i p_i^alpha`` (eq. 4.6) and its
importance-sampling weight is ``w_j = (min_i P_i / P_j) ** beta`` -- the same as
``(N P_j)^-beta`` normalised by its maximum over the whole memory.

Two array-based binary trees with a power-of-two number of leaves back the priorities:

* a sum-tree: each node is the sum of its children, the root is ``sum_i p_i^alpha``;
  stratified proportional sampling descends it level by level for the whole batch at once;
* a min-tree: each node is the minimum of its children (empty leaves are ``+inf``), the root is
  ``min_i p_i^alpha`` for the importance weights, and a level-by-level "k smallest" descent finds
  the lowest-priority transitions to evict.

Every operation is O(log N) per transition and vectorised over the batch: no Python loop runs over
batch elements, only over the ~log2(N) tree levels.  Parents are recomputed from their children
(never patched by deltas), so the sums do not drift however many updates are made.

Departures from the thesis and from the thesis' own code (deliberate):

* Sampling probabilities are used at full float64 precision.  The thesis' code rounded them to
  three decimals, which made the memory effectively uniform.
* Leaves hold ``p ** alpha``; the thesis' code skipped the exponent.
* ``beta`` is annealed from 0.1 towards 1 over a stage (:func:`linear_beta`, as the thesis'
  text says); the thesis' code annealed it towards 0.
* ``p_MAX`` (the priority new transitions enter with) is reset to 1 by :meth:`begin_stage` and is
  the maximum priority *seen since then* (Schaul et al.), not ``max_i p_i`` recomputed over the
  memory as Algorithm 4 literally reads; a running maximum never lets a new transition enter
  below a priority already assigned in the stage.
* When full, the lowest-priority transitions are evicted (thesis 5.7), chosen among the rows
  stored *before* the current :meth:`add_batch` call; ties between equal priorities are broken
  arbitrarily (deterministically).  A batch larger than the capacity is refused.
* ``terminated`` marks termination only; an episode cut by its step limit is *not* terminated, so
  its last transition still bootstraps.
"""

from __future__ import annotations

import json
import logging
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.contract import CONTRACT_V1
from runtime.errors import ConfigError, ContractError

__all__ = ["Batch", "PrioritizedReplay", "linear_beta", "read_replay_file"]

logger = logging.getLogger(__name__)

_STATE_KEYS = (
    "capacity", "window_shape", "alpha", "xi", "size", "max_priority",
    "obs", "action", "reward", "next_obs", "terminated", "priority", "rng_state",
)


@dataclass(frozen=True)
class Batch:
    """A sampled minibatch; every array has the batch size B as its first dimension."""

    indices: np.ndarray  # [B] int64, rows in the memory (pass back to update_priorities)
    obs: np.ndarray  # [B, 4, 33] float32
    action: np.ndarray  # [B] int64
    reward: np.ndarray  # [B] float32
    next_obs: np.ndarray  # [B, 4, 33] float32
    terminated: np.ndarray  # [B] bool
    weights: np.ndarray  # [B] float32, importance-sampling weights in (0, 1]
    # [B] int64, the expert's action in that state (-1: none); None when the memory keeps no labels
    expert_action: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.indices.shape[0])


def read_replay_file(path: Path) -> dict[str, np.ndarray]:
    """Every array of a ``replay-*.npz`` written by the runner, read in full; a ConfigError if it is damaged.

    A file cut short (a full disk, a copy interrupted) or otherwise not what the runner wrote
    is one line naming it, not numpy's traceback.
    """
    try:
        with np.load(path, allow_pickle=False) as arrays:
            return {name: np.asarray(arrays[name]) for name in arrays.files}
    except FileNotFoundError:
        raise ConfigError(f"--resume: the replay file {path} the checkpoint names does not exist") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise ConfigError(f"--resume: {path} is damaged or truncated ({type(exc).__name__}: {exc}); "
                          "restore it or start the run afresh") from None


def linear_beta(progress: float, start: float = 0.1, end: float = 1.0) -> float:
    """Importance-sampling exponent at ``progress`` in [0, 1] through a stage (thesis 6.1).

    Linear from ``start`` (0.1 at the beginning of the stage) to ``end`` (1 at its end); progress
    outside [0, 1] is clipped.
    """
    p = min(max(float(progress), 0.0), 1.0)
    return start + (end - start) * p


class PrioritizedReplay:
    """Proportional prioritized replay with lowest-priority eviction.

    Parameters
    ----------
    capacity:
        Maximum number of transitions (thesis: 500 000).
    window_shape:
        Shape of one observation window (``contract.window_shape``, (4, 33) for contract v1).
    alpha:
        Prioritisation exponent (thesis: 0.9); 0 is uniform sampling.
    xi:
        Constant added to ``|delta|`` so no transition gets zero priority (thesis: 1e-3).
    seed, rng:
        Randomness for sampling: an explicit ``numpy.random.Generator`` (shared with the caller),
        or a seed for a private one.  Its state is part of :meth:`state_dict`.

    The memory is meant to live across training stages (thesis 5.7): call :meth:`begin_stage` at
    the start of each stage instead of building a new one.
    """

    def __init__(
        self,
        capacity: int,
        window_shape: tuple[int, ...] = CONTRACT_V1.window_shape,
        alpha: float = 0.9,
        xi: float = 1e-3,
        seed: int | None = None,
        rng: np.random.Generator | None = None,
        labelled: bool = False,
    ) -> None:
        if int(capacity) < 1:
            raise ConfigError(f"replay capacity must be a positive integer, got {capacity}")
        if not alpha >= 0.0:
            raise ConfigError(f"alpha must be >= 0, got {alpha}")
        if not xi > 0.0:
            raise ConfigError(f"xi must be > 0 (it keeps every priority positive), got {xi}")
        if rng is not None and seed is not None:
            raise ConfigError("give either seed or rng to PrioritizedReplay, not both")
        self.capacity = int(capacity)
        self.window_shape = tuple(int(s) for s in window_shape)
        self.alpha = float(alpha)
        self.xi = float(xi)
        self._rng = rng if rng is not None else np.random.default_rng(seed)

        n = self.capacity
        self._obs = np.zeros((n, *self.window_shape), dtype=np.float32)
        self._next_obs = np.zeros((n, *self.window_shape), dtype=np.float32)
        self._action = np.zeros(n, dtype=np.int64)
        self._reward = np.zeros(n, dtype=np.float32)
        self._terminated = np.zeros(n, dtype=bool)
        self._priority = np.zeros(n, dtype=np.float64)  # p, before the alpha exponent
        # labelled: every row also keeps an expert's action (-1 = none) for DQfD's margin loss
        self.labelled = bool(labelled)
        self._expert_action = np.full(n if labelled else 0, -1, dtype=np.int64)

        self._depth = max(1, int(np.ceil(np.log2(n))))  # levels below the root
        self._leaves = 1 << self._depth
        # Node 1 is the root, node i has children 2i and 2i+1, leaf for row r is node leaves + r.
        self._sum = np.zeros(2 * self._leaves, dtype=np.float64)
        self._min = np.full(2 * self._leaves, np.inf, dtype=np.float64)
        self._size = 0
        self._max_priority = 1.0

    # ---- introspection ----------------------------------------------------------------------
    def __len__(self) -> int:
        return self._size

    @property
    def rng(self) -> np.random.Generator:
        return self._rng

    @property
    def max_priority(self) -> float:
        """``p_MAX``: the (un-exponentiated) priority a new transition enters with."""
        return self._max_priority

    @property
    def total_priority(self) -> float:
        """``sum_i p_i^alpha`` over the stored transitions."""
        return float(self._sum[1])

    def priorities(self, indices: np.ndarray | None = None) -> np.ndarray:
        """Priorities ``p`` (before the alpha exponent) of ``indices`` (default: every row)."""
        idx = self._check_indices(np.arange(self._size) if indices is None else indices)
        return self._priority[idx].copy()

    def probabilities(self, indices: np.ndarray | None = None) -> np.ndarray:
        """Sampling probabilities ``P_j = p_j^alpha / sum_i p_i^alpha`` of ``indices``."""
        idx = self._check_indices(np.arange(self._size) if indices is None else indices)
        return self._sum[self._leaves + idx] / self._sum[1]

    # ---- writing ------------------------------------------------------------------------------
    def begin_stage(self) -> None:
        """Start a training stage: ``p_MAX = 1`` (Algorithm 4); stored transitions are kept."""
        logger.debug("replay: new stage, p_MAX 1 (was %.4g), %d transitions kept", self._max_priority, self._size)
        self._max_priority = 1.0

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        expert_action: np.ndarray | None = None,
    ) -> np.ndarray:
        """Store n transitions (one per agent) at priority ``p_MAX``; returns their rows [n].

        ``obs``/``next_obs`` are [n, *window_shape]; ``action``, ``reward``, ``terminated`` are
        [n].  When fewer than n rows are free, the lowest-priority stored transitions make room.
        ``expert_action`` [n] (a labelled memory only; -1 = no label, the default).
        """
        if expert_action is not None and not self.labelled:
            raise ContractError("expert_action given to a replay memory that keeps no labels (labelled=False)")
        obs = np.asarray(obs, dtype=np.float32)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        if obs.ndim == len(self.window_shape):  # one transition without its batch axis
            obs, next_obs = obs[None], next_obs[None]
        n = obs.shape[0]
        action = np.asarray(action).reshape(-1)
        reward = np.asarray(reward, dtype=np.float32).reshape(-1)
        terminated = np.asarray(terminated).reshape(-1)
        self._check_transitions(obs, action, reward, next_obs, terminated)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        if n > self.capacity:
            raise ContractError(f"add_batch got {n} transitions; the memory holds at most {self.capacity}")

        free = self.capacity - self._size
        n_tail = min(n, free)
        rows = np.empty(n, dtype=np.int64)
        rows[:n_tail] = np.arange(self._size, self._size + n_tail)
        if n > n_tail:
            # Choose the victims before writing, so none of this batch can be chosen.
            rows[n_tail:] = self._k_smallest_rows(n - n_tail)
        self._size += n_tail

        self._obs[rows] = obs
        self._next_obs[rows] = next_obs
        self._action[rows] = action
        self._reward[rows] = reward
        self._terminated[rows] = terminated
        if self.labelled:
            labels = np.full(n, -1, dtype=np.int64) if expert_action is None else np.asarray(expert_action, dtype=np.int64).reshape(-1)
            if labels.shape[0] != n:
                raise ContractError(f"expert_action has {labels.shape[0]} entries; obs has {n} transitions")
            self._expert_action[rows] = labels
        self._set_priorities(rows, np.full(n, self._max_priority))
        return rows

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Set ``p = |td_error| + xi`` for the sampled ``indices`` and raise ``p_MAX`` if needed.

        Duplicate indices (stratified sampling may draw a row twice) keep one of their values;
        for the same transition scored by the same network they are equal anyway.
        """
        idx = self._check_indices(indices)
        td = np.asarray(td_errors, dtype=np.float64).reshape(-1)
        if td.shape[0] != idx.shape[0]:
            raise ContractError(f"update_priorities got {idx.shape[0]} indices but {td.shape[0]} td_errors")
        if not np.all(np.isfinite(td)):
            raise ContractError("update_priorities got non-finite td_errors (the learner diverged?)")
        if idx.size == 0:
            return
        p = np.abs(td) + self.xi
        self._max_priority = max(self._max_priority, float(p.max()))
        self._set_priorities(idx, p)

    # ---- sampling -----------------------------------------------------------------------------
    def sample(self, batch_size: int, beta: float) -> Batch:
        """Draw ``batch_size`` transitions with probability P_j, stratified over the sum-tree.

        The range [0, sum p^alpha) is cut into ``batch_size`` equal segments and one point is drawn
        uniformly in each, which lowers the variance of the batch composition without changing the
        marginal probabilities.  Draws are with replacement (a row can appear twice).
        """
        if self._size == 0:
            raise ContractError("cannot sample from an empty replay memory")
        if int(batch_size) < 1:
            raise ConfigError(f"batch_size must be a positive integer, got {batch_size}")
        if not beta >= 0.0:
            raise ConfigError(f"beta must be >= 0, got {beta}")
        b = int(batch_size)
        total = self._sum[1]
        segment = total / b
        # [B] points, one per stratum
        u = (np.arange(b, dtype=np.float64) + self._rng.random(b)) * segment
        rows = self._descend(u)

        leaf = self._sum[self._leaves + rows]  # [B] p_j^alpha
        # (min_i P_i / P_j)^beta: the common 1/sum cancels.
        weights = (self._min[1] / leaf) ** float(beta)
        return Batch(
            indices=rows,
            obs=self._obs[rows],
            action=self._action[rows],
            reward=self._reward[rows],
            next_obs=self._next_obs[rows],
            terminated=self._terminated[rows],
            weights=weights.astype(np.float32),
            expert_action=self._expert_action[rows] if self.labelled else None,
        )

    # ---- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to resume exactly, as plain numpy arrays (no object dtype).

        Only the filled rows are stored (rows ``[0, len)`` are always the filled ones).  The
        generator state is JSON text encoded as a uint8 array, so the dict saves with
        ``np.savez`` (``allow_pickle=False``) or as tensors.
        """
        n = self._size
        rng_state = json.dumps(self._rng.bit_generator.state).encode("utf-8")
        labels = {"expert_action": self._expert_action[:n].copy()} if self.labelled else {}
        return {
            **labels,
            "capacity": np.array(self.capacity, dtype=np.int64),
            "window_shape": np.array(self.window_shape, dtype=np.int64),
            "alpha": np.array(self.alpha, dtype=np.float64),
            "xi": np.array(self.xi, dtype=np.float64),
            "size": np.array(n, dtype=np.int64),
            "max_priority": np.array(self._max_priority, dtype=np.float64),
            "obs": self._obs[:n].copy(),
            "action": self._action[:n].copy(),
            "reward": self._reward[:n].copy(),
            "next_obs": self._next_obs[:n].copy(),
            "terminated": self._terminated[:n].copy(),
            "priority": self._priority[:n].copy(),
            "rng_state": np.frombuffer(rng_state, dtype=np.uint8).copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output into a memory built with the same capacity and shape."""
        arrays = {k: np.asarray(v) for k, v in state.items()}
        missing = sorted(set(_STATE_KEYS) - set(arrays))
        if missing:
            raise ConfigError(f"replay state is missing keys {missing}")
        capacity = int(arrays["capacity"])
        shape = tuple(int(s) for s in arrays["window_shape"])
        if capacity != self.capacity or shape != self.window_shape:
            raise ConfigError(
                f"replay state has capacity {capacity} and window {shape}; this memory has "
                f"capacity {self.capacity} and window {self.window_shape}"
            )
        rng_state = json.loads(arrays["rng_state"].astype(np.uint8).tobytes().decode("utf-8"))
        if rng_state.get("bit_generator") != type(self._rng.bit_generator).__name__:
            raise ConfigError(
                f"replay state's generator is {rng_state.get('bit_generator')}; this memory uses "
                f"{type(self._rng.bit_generator).__name__}"
            )
        if self.labelled and "expert_action" not in arrays:
            raise ConfigError("replay state keeps no expert labels; this memory is labelled (a run with an [expert])")
        n = int(arrays["size"])
        self.alpha = float(arrays["alpha"])
        self.xi = float(arrays["xi"])
        self._max_priority = float(arrays["max_priority"])
        self._size = n
        for name, store in (
            ("obs", self._obs),
            ("next_obs", self._next_obs),
            ("action", self._action),
            ("reward", self._reward),
            ("terminated", self._terminated),
            ("priority", self._priority),
        ):
            store[:n] = arrays[name]
            store[n:] = 0
        if self.labelled:
            self._expert_action[:n] = arrays["expert_action"]
            self._expert_action[n:] = -1
        self._sum[:] = 0.0
        self._min[:] = np.inf
        if n:
            self._set_priorities(np.arange(n), self._priority[:n].copy())
        self._rng.bit_generator.state = rng_state

    # ---- trees --------------------------------------------------------------------------------
    def _set_priorities(self, rows: np.ndarray, p: np.ndarray) -> None:
        """Store p, write p^alpha into both trees' leaves, recompute ancestors level by level."""
        self._priority[rows] = p
        values = p**self.alpha
        nodes = rows + self._leaves
        self._sum[nodes] = values
        self._min[nodes] = values
        # Every leaf sits at the same depth, so after each level all children of the next
        # level's nodes are final.  One sort up front; halving keeps the array sorted, so
        # dropping repeats afterwards is a cheap neighbour comparison.
        # Row i of the [L, 2] views holds the children (2i, 2i+1) of node i.
        sum_pairs = self._sum.reshape(-1, 2)
        min_pairs = self._min.reshape(-1, 2)
        nodes = np.unique(nodes >> 1)
        for _ in range(self._depth):
            children = sum_pairs[nodes]  # [m, 2]
            self._sum[nodes] = children[:, 0] + children[:, 1]
            children = min_pairs[nodes]
            self._min[nodes] = np.minimum(children[:, 0], children[:, 1])
            nodes = nodes >> 1
            if nodes.shape[0] > 32:  # small batches: repeats cost less than removing them
                nodes = nodes[np.concatenate(([True], nodes[1:] != nodes[:-1]))]

    def _descend(self, u: np.ndarray) -> np.ndarray:
        """Rows whose cumulative-priority interval contains each point of ``u`` [B]."""
        nodes = np.ones(u.shape[0], dtype=np.int64)
        u = u.copy()
        for _ in range(self._depth):
            left = 2 * nodes
            left_sum = self._sum[left]
            go_right = u >= left_sum
            u -= left_sum * go_right
            nodes = left + go_right
        rows = nodes - self._leaves
        # Float rounding can push a point at the very top past the last filled row onto an empty
        # leaf; the filled rows are always the first len() rows, so clamping puts it back.
        np.minimum(rows, self._size - 1, out=rows)
        return rows

    def _k_smallest_rows(self, k: int) -> np.ndarray:
        """The k rows with the lowest priority, by a level-by-level descent of the min-tree.

        At every level the k smallest leaves lie under at most k nodes, and those nodes can be taken
        to be the k nodes with the smallest subtree minimum (ties are interchangeable), so keeping
        only those k at each level visits O(k log N) nodes.
        """
        nodes = np.ones(1, dtype=np.int64)
        for _ in range(self._depth):
            children = np.concatenate((2 * nodes, 2 * nodes + 1))
            if children.shape[0] > k:
                keep = np.argpartition(self._min[children], k - 1)[:k]
                children = children[keep]
            nodes = children
        return np.sort(nodes - self._leaves)

    # ---- validation ---------------------------------------------------------------------------
    def _check_indices(self, indices: np.ndarray) -> np.ndarray:
        idx = np.asarray(indices).reshape(-1)
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise ContractError(f"replay indices must be integers, got dtype {idx.dtype}")
        idx = idx.astype(np.int64, copy=False)
        if idx.size and (idx.min() < 0 or idx.max() >= self._size):
            raise ContractError(f"replay indices must lie in [0, {self._size}), got [{idx.min()}, {idx.max()}]")
        return idx

    def _check_transitions(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        n = obs.shape[0]
        expected = (n, *self.window_shape)
        if obs.shape != expected or next_obs.shape != expected:
            raise ContractError(
                f"obs and next_obs must be [n, {', '.join(map(str, self.window_shape))}], "
                f"got {obs.shape} and {next_obs.shape}"
            )
        for name, arr in (("action", action), ("reward", reward), ("terminated", terminated)):
            if arr.shape[0] != n:
                raise ContractError(f"{name} has {arr.shape[0]} entries; obs has {n} transitions")
        if action.size and not np.issubdtype(action.dtype, np.integer):
            raise ContractError(f"actions must be integers, got dtype {action.dtype}")
        if terminated.size and terminated.dtype != np.bool_:
            raise ContractError(f"terminated must be bool (termination, not truncation), got {terminated.dtype}")
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(next_obs)) and np.all(np.isfinite(reward))):
            raise ContractError("transitions must be finite (obs, next_obs, reward)")

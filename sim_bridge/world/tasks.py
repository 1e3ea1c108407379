"""Task discrepancies of the thesis (section 5.3) and the task registry.

A *task* is one per-agent discrepancy function ``D_i``: how far each robot is from the goal.
Rewards are built from it by training (:mod:`sim_bridge.world.rewards`).  Every task is a frozen
:class:`TaskSpec` in a registry::

    spec = get_task("dispersion")
    d_i = spec.discrepancy(positions)                   # [n] float64, D_i(t)
    d_t = spec.total(positions)                         # D_T(t) = sum_i D_i(t)
    d_moved = spec.discrepancy_only_moved(prev, new)    # [n], D_i(t-1, t)

``discrepancy_only_moved(prev, new)[i]`` is ``D_i`` on ``prev`` with only row ``i`` replaced by
``new[i]``: the thesis' "only agent i has moved", so an agent is judged on its own action alone.

Adding a task.  Write ONE function ``f(positions [n, 2], params) -> D_i [n]`` and register it::

    @dataclass(frozen=True)
    class RingParams:
        radius_m: float = 0.5

    def ring(positions, params):
        return (np.linalg.norm(positions - positions.mean(0), axis=-1) - params.radius_m) ** 2

    register_task(TaskSpec("ring", ring, RingParams(), min_robots=2))

The "only agent i moved" variant then needs no extra code: a generic fallback evaluates ``f`` on
the ``n`` configurations "prev with row i replaced" (in one call with ``batched=True``).  A task
may supply a faster ``only_moved_fn``, as the built-in dispersion, aggregation and chain do.

The built-in tasks (:func:`_builtin_specs`) take their constants from thesis Tables 6.2-6.5 (see
each ``*Params`` class); where the code reads or departs from the thesis, the function or field
concerned says so (square lattice: :func:`square_assignment`, :func:`square_lattice_only_moved`;
aggregation: ``_aggregation_core``; chain: :class:`ChainParams`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, UnknownNameError

__all__ = [
    "AggregationParams",
    "ChainParams",
    "DispersionParams",
    "SquareLatticeParams",
    "TaskRegistry",
    "TaskSpec",
    "aggregation_discrepancy",
    "aggregation_only_moved",
    "chain_discrepancy",
    "chain_only_moved",
    "dispersion_discrepancy",
    "dispersion_only_moved",
    "get_task",
    "lattice_shape",
    "register_task",
    "square_assignment",
    "square_count",
    "square_lattice_discrepancy",
    "square_lattice_discrepancy_for",
    "square_lattice_only_moved",
    "task_names",
    "unregister_task",
    "usable_square_counts",
]

logger = logging.getLogger(__name__)

DiscrepancyFn = Callable[[np.ndarray, Any], np.ndarray]
OnlyMovedFn = Callable[[np.ndarray, np.ndarray, Any], np.ndarray]
RobotCountCheck = Callable[[int], "str | None"]

# The exact square solver's work and tables grow as C(n, 4) * 2^n: 12 robots (the next usable
# count after 10) would need ~100 MB per configuration, so no parameter may ask for more.
_EXACT_HARD_LIMIT = 10


# ================================================================================================
# Parameters
# ================================================================================================
def _require_positive(owner: object, *names: str) -> None:
    for name in names:
        value = getattr(owner, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"{type(owner).__name__}.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class DispersionParams:
    """Eq. 5.4: ``H_i = upscale * (d_i1 - target_distance_m)^2`` (R = 3000, l = 0.35 m)."""

    upscale: float = 3000.0
    target_distance_m: float = 0.35

    def __post_init__(self) -> None:
        _require_positive(self, "upscale", "target_distance_m")


@dataclass(frozen=True)
class SquareLatticeParams:
    """Eqs. 5.7-5.13 (R = 1000, l = 0.28 m).

    ``exact_max_robots``: up to this many robots the square assignment (eq. 5.10) is solved
    exactly; above it a lattice is fitted (see :func:`square_assignment`).  9 (the thesis'
    largest swarm) keeps ``discrepancy_only_moved`` near 10 ms; 10 is allowed (about 3x
    slower); nothing above.
    """

    upscale: float = 1000.0
    side_m: float = 0.28
    exact_max_robots: int = 9

    def __post_init__(self) -> None:
        _require_positive(self, "upscale", "side_m")
        if not isinstance(self.exact_max_robots, int) or not 0 <= self.exact_max_robots <= _EXACT_HARD_LIMIT:
            raise ConfigError(
                f"SquareLatticeParams.exact_max_robots must be an int in [0, {_EXACT_HARD_LIMIT}] "
                f"(the exact solver's tables grow as 2^n), got {self.exact_max_robots!r}"
            )


@dataclass(frozen=True)
class AggregationParams:
    """Eqs. 5.15-5.18 (R = 250, optimal packing density 0.6).

    ``sensing_range_m`` is the thesis' ``x`` (the sensor range, 0.5 m) and ``body_radius_m`` its
    ``l_A``; both default to the observation contract's values.
    """

    upscale: float = 250.0
    sensing_range_m: float = CONTRACT_V1.range_max_m
    target_density: float = 0.6
    body_radius_m: float = CONTRACT_V1.body_diameter_m / 2.0

    def __post_init__(self) -> None:
        _require_positive(self, "upscale", "sensing_range_m", "target_density", "body_radius_m")

    @classmethod
    def from_contract(cls, contract: Contract = CONTRACT_V1, **overrides: float) -> "AggregationParams":
        """Range and body radius taken from ``contract``; other fields from ``overrides``."""
        values: dict[str, float] = {
            "sensing_range_m": contract.range_max_m,
            "body_radius_m": contract.body_diameter_m / 2.0,
        }
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class ChainParams:
    """Eq. 5.22 (R_c = 10, R_d = 1000, l = 0.28 m).

    ``coincidence_eps_m2`` floors ``d_i1 * d_i2`` in the cosine's denominator: two robots closer
    than ~1 micrometre have no defined direction, so the cosine is taken as ~0 there rather than
    NaN.  It does not change the value anywhere the cosine is defined to double precision.
    """

    collinearity_upscale: float = 10.0
    distance_upscale: float = 1000.0
    spacing_m: float = 0.28
    coincidence_eps_m2: float = 1e-12

    def __post_init__(self) -> None:
        _require_positive(self, "collinearity_upscale", "distance_upscale", "spacing_m", "coincidence_eps_m2")


# ================================================================================================
# Shared geometry
# ================================================================================================
def _cross_geometry(centre: np.ndarray, others: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectors ``others[j] - centre[i]`` [..., n, n, 2] and their lengths [..., n, n].

    For the plain discrepancy ``centre is others``; for "only i moved" ``centre = new`` and
    ``others = prev``, because in configuration i robot i sits at ``new[i]`` and every other
    robot at ``prev[j]``.  Row i's own entry (j == i) is meaningless there, so callers mask it.
    """
    vec = others[..., None, :, :] - centre[..., :, None, :]
    dist = np.sqrt(np.einsum("...k,...k->...", vec, vec))
    return vec, dist


def _mask_self(dist: np.ndarray, value: float) -> np.ndarray:
    n = dist.shape[-1]
    idx = np.arange(n)
    dist[..., idx, idx] = value
    return dist


# ================================================================================================
# Dispersion (eq. 5.4)
# ================================================================================================
def _dispersion_core(centre: np.ndarray, others: np.ndarray, params: DispersionParams) -> np.ndarray:
    _, dist = _cross_geometry(centre, others)
    nearest = _mask_self(dist, np.inf).min(axis=-1)
    return params.upscale * (nearest - params.target_distance_m) ** 2


def dispersion_discrepancy(positions: np.ndarray, params: DispersionParams) -> np.ndarray:
    """``H_i = R (d_i1 - l)^2`` for positions [..., n, 2] (batched)."""
    return _dispersion_core(positions, positions, params)


def dispersion_only_moved(prev: np.ndarray, new: np.ndarray, params: DispersionParams) -> np.ndarray:
    """``H_i(t-1, t)``: robot i at ``new[i]``, everybody else at ``prev``; O(n^2)."""
    return _dispersion_core(new, prev, params)


# ================================================================================================
# Aggregation (eqs. 5.15-5.18)
# ================================================================================================
def _aggregation_core(centre: np.ndarray, others: np.ndarray, params: AggregationParams) -> np.ndarray:
    _, dist = _cross_geometry(centre, others)
    # d_ii = 0: robot i counts itself in n_i and never sets d_i,MAX (eq. 5.16 runs over all S_A).
    dist = _mask_self(dist, 0.0)
    count = np.count_nonzero(dist <= params.sensing_range_m, axis=-1)
    farthest = dist.max(axis=-1)
    body = 2.0 * params.body_radius_m
    density = count * body**2 / (np.minimum(params.sensing_range_m, farthest) + body) ** 2
    return params.upscale * (density - params.target_density) ** 2


def aggregation_discrepancy(positions: np.ndarray, params: AggregationParams) -> np.ndarray:
    """``I_i = R (rho_i - 0.6)^2``, ``rho_i = n_i (2 l_A)^2 / (min(x, d_iMAX) + 2 l_A)^2`` (batched)."""
    return _aggregation_core(positions, positions, params)


def aggregation_only_moved(prev: np.ndarray, new: np.ndarray, params: AggregationParams) -> np.ndarray:
    """``I_i(t-1, t)``; O(n^2)."""
    return _aggregation_core(new, prev, params)


# ================================================================================================
# Chain (eq. 5.22)
# ================================================================================================
def _chain_core(centre: np.ndarray, others: np.ndarray, params: ChainParams) -> np.ndarray:
    vec, dist = _cross_geometry(centre, others)
    dist = _mask_self(dist, np.inf)
    pair = np.argpartition(dist, 1, axis=-1)[..., :2]
    pair_d = np.take_along_axis(dist, pair, axis=-1)
    swap = pair_d[..., 0] > pair_d[..., 1]
    pair = np.where(swap[..., None], pair[..., ::-1], pair)
    pair_d = np.where(swap[..., None], pair_d[..., ::-1], pair_d)
    d1, d2 = pair_d[..., 0], pair_d[..., 1]
    near_vec = np.take_along_axis(vec, pair[..., None], axis=-2)  # [..., n, 2 neighbours, 2]
    v1, v2 = near_vec[..., 0, :], near_vec[..., 1, :]
    # The difference of the two vectors from i is the vector between i's two closest robots.
    between = v1 - v2
    d12 = np.sqrt(np.einsum("...k,...k->...", between, between))
    dot = np.einsum("...k,...k->...", v1, v2)
    cos = np.clip(dot / np.maximum(d1 * d2, params.coincidence_eps_m2), -1.0, 1.0)
    # a = 1 when i lies between its two closest robots (wanted cosine -1), else a = -1 (end of chain).
    a = np.where((d1 < d12) & (d2 < d12), 1.0, -1.0)
    return params.collinearity_upscale * (cos + a) ** 2 + params.distance_upscale * (d1 - params.spacing_m) ** 2


def chain_discrepancy(positions: np.ndarray, params: ChainParams) -> np.ndarray:
    """``J_i = R_c (cos + a)^2 + R_d (d_i1 - l)^2`` (eq. 5.22), batched."""
    return _chain_core(positions, positions, params)


def chain_only_moved(prev: np.ndarray, new: np.ndarray, params: ChainParams) -> np.ndarray:
    """``J_i(t-1, t)``; O(n^2)."""
    return _chain_core(new, prev, params)


# ================================================================================================
# Square lattice (eqs. 5.7-5.13)
# ================================================================================================
# For slot a of a 4-subset, the slots of the other three members.
_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


@functools.lru_cache(maxsize=None)
def lattice_shape(n: int) -> tuple[int, int] | None:
    """``(rows, cols)``, rows <= cols, of the ``n = r c`` lattice with most unit squares.

    ``None`` when ``n`` has no factorisation with both factors >= 2 (n < 4 or prime).  Ties in
    ``(r-1)(c-1)`` go to the squarer shape.
    """
    best: tuple[int, int] | None = None
    if n < 4:
        return None
    for r in range(2, math.isqrt(n) + 1):
        if n % r == 0:
            c = n // r
            if best is None or (r - 1) * (c - 1) >= (best[0] - 1) * (best[1] - 1):
                best = (r, c)
    return best


def square_count(n: int) -> int:
    """``n_S``: the number of squares ``n`` robots form (4 -> 1, 6 -> 2, 8 -> 3, 9 -> 4, 50 -> 36)."""
    shape = lattice_shape(n)
    if shape is None:
        raise ConfigError(_square_count_reason(n) or f"{n} robots cannot form a square lattice")
    return (shape[0] - 1) * (shape[1] - 1)


def usable_square_counts(up_to: int = 50) -> tuple[int, ...]:
    """Robot counts up to ``up_to`` that can form a square lattice."""
    return tuple(n for n in range(4, up_to + 1) if lattice_shape(n) is not None)


def _square_count_reason(n: int) -> str | None:
    if lattice_shape(n) is not None:
        return None
    why = "fewer than 4 robots cannot form a square" if n < 4 else f"{n} is prime, so it is not rows x cols with both >= 2"
    usable = ", ".join(str(k) for k in usable_square_counts(50))
    return f"square_lattice cannot use {n} robots: {why}; usable counts up to 50: {usable}"


def _member_costs(centre: np.ndarray, mates: np.ndarray, side_m: float) -> np.ndarray:
    """``G_i(E)`` (eq. 5.8, without R) for centre [..., 4, 2] and its three mates [..., 4, 3, 2].

    Two mates should be at ``l`` and the diagonal one at ``l sqrt 2``; the diagonal partner is
    whichever mate minimises the sum, i.e. the sum of side terms plus the best swap.
    """
    diff = mates - centre[..., None, :]
    d = np.sqrt(np.einsum("...k,...k->...", diff, diff))
    side = 2.0 * (d - side_m) ** 2
    diagonal = (d - side_m * math.sqrt(2.0)) ** 2
    return side.sum(axis=-1) + (diagonal - side).min(axis=-1)


def _per_robot_discrepancy(
    centre_src: np.ndarray, mate_src: np.ndarray, squares: np.ndarray, params: SquareLatticeParams
) -> np.ndarray:
    """Eq. 5.12 for squares [B, K, 4] of robot indices; positions [B, n, 2].

    Robot i's slot uses ``centre_src[i]``, its mates ``mate_src`` -- equal for the plain
    discrepancy, ``new``/``prev`` for "only i moved" with fixed squares.
    """
    b, n = centre_src.shape[:2]
    bidx = np.arange(b)[:, None, None]
    centre = centre_src[bidx, squares]
    mates = mate_src[bidx[..., None], squares[..., _OTHERS]]
    costs = _member_costs(centre, mates, params.side_m)
    return _accumulate(costs, squares, n, params.upscale)


def _accumulate(costs: np.ndarray, squares: np.ndarray, n: int, upscale: float) -> np.ndarray:
    """``R / (#squares containing i) * sum of G_i(E)`` per robot; costs, squares [B, K, 4]."""
    b = squares.shape[0]
    flat = (squares + n * np.arange(b)[:, None, None]).ravel()
    sums = np.bincount(flat, weights=costs.ravel(), minlength=b * n).reshape(b, n)
    counts = np.bincount(flat, minlength=b * n).reshape(b, n)
    return upscale * sums / counts


@dataclass(frozen=True)
class _CoverTables:
    """Index tables of the exact cover search for one robot count (independent of positions).

    Layer k (1 <= k <= n_S - 2) keeps only the robot masks it can be asked about
    (``rows[k - 1]``); a row index equal to ``len(rows[k - 1])`` points at an all-``inf``
    padding row, which stands for every mask the layer cannot cover.
    """

    n_squares: int
    subsets: np.ndarray  # [S, 4] robot indices, lexicographic order
    bits: np.ndarray  # [S] bitmask of each subset
    rows: tuple[np.ndarray, ...]  # rows[k - 1]: masks kept in layer k
    row_of: tuple[np.ndarray, ...]  # row_of[k - 1][mask] -> row in layer k (or the padding row)
    inside: np.ndarray | None  # [len(rows[0]), S] layer-1 row mask lies within subset s
    below: tuple[np.ndarray, ...]  # below[k - 2]: [len(rows[k-1]), S] row of (mask - s) in layer k-1
    pair_first: np.ndarray  # [P] lower subset index of each pair
    pair_second: np.ndarray  # [P] higher subset index
    pair_remainder: np.ndarray  # [P] robots the pair leaves uncovered
    pair_row: np.ndarray | None  # [P] row of pair_remainder in the last layer


@functools.lru_cache(maxsize=None)
def _cover_tables(n: int) -> _CoverTables:
    subsets = np.array(list(itertools.combinations(range(n), 4)), dtype=np.intp)
    bits = (1 << subsets).sum(axis=1)
    k_max = square_count(n)
    masks = np.arange(1 << n)
    popcount = np.array([bin(m).count("1") for m in masks])
    first, second = np.triu_indices(len(subsets), 1)
    pair_remainder = ((1 << n) - 1) & ~(bits[first] | bits[second])
    # Two distinct 4-subsets cover >= 5 robots, so the last layer is asked about masks of at
    # most n - 5 robots; layer k covers at most 4k, and layer k-1 is asked about subsets of
    # layer k's masks.
    bounds: list[int] = []
    bound = n - 5
    for k in range(k_max - 2, 0, -1):
        bound = min(bound, 4 * k)
        bounds.append(bound)
    bounds.reverse()
    rows, row_of = [], []
    for bound in bounds:
        kept = masks[popcount <= bound]
        lookup = np.full(1 << n, len(kept), dtype=np.intp)
        lookup[kept] = np.arange(len(kept))
        rows.append(kept)
        row_of.append(lookup)
    below = tuple(row_of[k - 1][rows[k][:, None] & ~bits[None, :]] for k in range(1, len(rows)))
    inside = ((rows[0][:, None] & ~bits[None, :]) == 0) if rows else None
    pair_row = row_of[-1][pair_remainder] if rows else None
    return _CoverTables(
        k_max, subsets, bits, tuple(rows), tuple(row_of), inside, below,
        first, second, pair_remainder, pair_row,
    )


def _prefix_min_layer(g: np.ndarray) -> np.ndarray:
    """Exclusive prefix minimum over subsets (axis 0) of g [S, R, B], plus an all-inf padding row.

    A loop over subsets of contiguous [R, B] blocks: numpy's ``minimum.accumulate`` along a
    short axis is several times slower than this.
    """
    out = np.empty((g.shape[0], g.shape[1] + 1, g.shape[2]))
    out[:, -1] = np.inf
    out[0, :-1] = np.inf
    body = out[:, :-1]
    for s in range(1, g.shape[0]):
        np.minimum(body[s - 1], g[s - 1], out=body[s])
    return out


def _exact_cover(subset_costs: np.ndarray, tables: _CoverTables) -> np.ndarray:
    """Eq. 5.10 solved exactly: ``n_S`` distinct 4-subsets covering all robots, least total cost.

    ``subset_costs`` [B, S] is ``G(E)`` per subset per configuration; returns [B, n_S] subset
    indices (decreasing).  Families are built in increasing subset index, which makes them
    distinct.  ``P_k[s, M]`` is the least cost of k subsets, all with index < s, whose union
    contains the robot mask M; a k-th subset s extends a family that covers ``M - s``:
    ``G_k[s, M] = c_s + P_(k-1)[s, M - s]`` and ``P_k`` is the prefix minimum of ``G_k`` over s.
    Layers are built for k <= n_S - 2 only, on the masks they can be asked about; the last
    two subsets are enumerated as pairs (a < b) against ``P_(n_S-2)[a, all - a - b]`` (meet in
    the middle).  Cost per configuration: at most ``(n_S - 2) * 2^n * C(n, 4) + C(C(n, 4), 2)``.
    Ties go to the lowest pair index and the highest remaining subset index.
    """
    b, s_count = subset_costs.shape
    k_max = tables.n_squares
    configs = np.arange(b)
    if k_max == 1:  # n = 4: the one subset is everybody
        return np.zeros((b, 1), dtype=np.intp)
    costs_t = np.ascontiguousarray(subset_costs.T)  # [S, B]
    s_col = np.arange(s_count)[:, None]
    layers: list[np.ndarray] = []  # each [S, R_k + 1, B]
    for k in range(1, k_max - 1):
        if k == 1:
            g = np.where(tables.inside.T[:, :, None], costs_t[:, None, :], np.inf)
        else:
            g = layers[-1][s_col, tables.below[k - 2].T] + costs_t[:, None, :]
        layers.append(_prefix_min_layer(g))
    first, second = tables.pair_first, tables.pair_second
    top = costs_t[first] + costs_t[second]  # [P, B]
    if layers:
        top += layers[-1][first, tables.pair_row]
    else:
        top = np.where(tables.pair_remainder[:, None] == 0, top, np.inf)
    best = top.argmin(axis=0)
    if not np.all(np.isfinite(top[best, configs])):
        raise AssertionError("exact square cover found no cover; the cover tables are inconsistent")
    chosen = np.empty((b, k_max), dtype=np.intp)
    chosen[:, k_max - 2] = first[best]
    chosen[:, k_max - 1] = second[best]
    mask = tables.pair_remainder[best]
    limit = first[best]
    s_row = np.arange(s_count)[None, :]
    for k in range(k_max - 2, 0, -1):
        # Recompute row M of G_k and pick the subset below the limit that attains P_k[limit, M].
        rest = mask[:, None] & ~tables.bits[None, :]  # [B, S]
        if k == 1:
            g_row = np.where(rest == 0, subset_costs, np.inf)
        else:
            g_row = layers[k - 2][s_row, tables.row_of[k - 2][rest], configs[:, None]] + subset_costs
        g_row[s_row >= limit[:, None]] = np.inf
        pick = g_row.argmin(axis=1)
        chosen[:, k - 1] = pick
        mask = mask & ~tables.bits[pick]
        limit = pick
    return chosen


def _exact_squares(positions: np.ndarray, params: SquareLatticeParams) -> tuple[np.ndarray, np.ndarray]:
    """Exact squares [B, n_S, 4] and their member costs [B, n_S, 4] for positions [B, n, 2]."""
    tables = _cover_tables(positions.shape[1])
    subs = tables.subsets
    centre = positions[:, subs]  # [B, S, 4, 2]
    mates = positions[:, subs[:, _OTHERS]]  # [B, S, 4, 3, 2]
    member = _member_costs(centre, mates, params.side_m)  # [B, S, 4]
    chosen = _exact_cover(member.sum(axis=-1), tables)
    costs = np.take_along_axis(member, chosen[..., None], axis=1)
    return subs[chosen], costs


def _lattice_cells(rows: int, cols: int) -> np.ndarray:
    a, b = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    base = (a * cols + b).ravel()
    return np.stack([base, base + 1, base + cols, base + cols + 1], axis=1)


def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _fitted_squares(positions: np.ndarray, params: SquareLatticeParams) -> np.ndarray:
    """Squares [n_S, 4] from an r x c lattice fitted to one configuration [n, 2].

    The lattice (spacing ``side_m``) is centred on the swarm's centroid with its long side on
    the swarm's principal axis, and also turned 90 degrees.  Robots go to nodes by an optimal
    assignment (least total squared distance, ``linear_sum_assignment``); the lattice pose is
    then re-fitted to its robots (2-D Kabsch: rotation and translation) and the robots
    re-assigned, twice.  Of the six assignments seen, the one with the least eq.-5.10 objective
    wins and its unit cells are the squares.  (With squared distances the assignment does not
    depend on the lattice's scale about its centre, so one spacing is enough.)

    Why: the exact problem is a set-cover search over C(n, 4) subsets that explodes past ~10
    robots, while the goal shape is known, so matching the swarm to that shape costs O(n^3)
    and always yields exactly n_S squares covering every robot.  It is a heuristic: its total
    is an upper bound on the exact optimum -- tight once the swarm is near a lattice, loose
    (about 2x at n = 9-10) for random starts, whose best "squares" are not lattice-shaped.
    """
    # scipy (the sim extra) only here: the glossary imports this module for every command's --help,
    # the robot-only install included
    from scipy.optimize import linear_sum_assignment

    n = positions.shape[0]
    rows, cols = lattice_shape(n)  # type: ignore[misc]  # validated by the caller
    cells = _lattice_cells(rows, cols)
    gy, gx = np.meshgrid(np.arange(rows) - (rows - 1) / 2.0, np.arange(cols) - (cols - 1) / 2.0, indexing="ij")
    shape = np.stack([gx.ravel(), gy.ravel()], axis=1) * params.side_m  # node a*cols + b, long side on x
    centroid = positions.mean(axis=0)
    spread = positions - centroid
    cov = spread.T @ spread
    principal = 0.5 * math.atan2(2.0 * cov[0, 1], cov[0, 0] - cov[1, 1])
    pos_sq = (positions**2).sum(axis=1)
    best_obj, best = np.inf, None
    for angle in (principal, principal + math.pi / 2.0):
        nodes = shape @ _rotation(angle).T + centroid
        for _ in range(3):
            cost = (nodes**2).sum(axis=1)[:, None] + pos_sq[None, :] - 2.0 * nodes @ positions.T
            robot_of_node = linear_sum_assignment(cost)[1]
            squares = robot_of_node[cells]
            obj = float(_member_costs(positions[squares], positions[squares[:, _OTHERS]], params.side_m).sum())
            if obj < best_obj:
                best_obj, best = obj, squares
            target = positions[robot_of_node]
            mean = target.mean(axis=0)
            h = shape.T @ (target - mean)
            nodes = shape @ _rotation(math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])).T + mean
    assert best is not None
    return best


def _squares_batch(positions: np.ndarray, params: SquareLatticeParams) -> np.ndarray:
    if positions.shape[1] <= params.exact_max_robots:
        return _exact_squares(positions, params)[0]
    return np.stack([_fitted_squares(p, params) for p in positions])


def square_assignment(positions: np.ndarray, params: SquareLatticeParams = SquareLatticeParams()) -> np.ndarray:
    """The chosen squares ``E*_t`` (eq. 5.11) as [n_S, 4] robot indices for positions [n, 2].

    Up to ``params.exact_max_robots`` robots: the exact minimiser of eq. 5.10 (see
    ``_exact_cover``; ties are broken deterministically).  Above: unit cells of a fitted
    lattice (see ``_fitted_squares``).

    Eq. 5.10's constraint reads ``card(E_1 u ... u E_nS) = n_S``, a typo for ``= n``: the text
    right after it says "all agents participate", and a union of 4-sets cannot have ``n_S``
    members for n_S = 2.  So the chosen squares cover every robot.
    """
    pos = _as_positions(positions, "positions")
    reason = _square_count_reason(pos.shape[0])
    if reason:
        raise ConfigError(reason)
    return _squares_batch(pos[None], params)[0]


def square_lattice_discrepancy(positions: np.ndarray, params: SquareLatticeParams) -> np.ndarray:
    """``G_i(t)`` (eq. 5.12) for positions [..., n, 2] (batched)."""
    pos = np.asarray(positions, dtype=np.float64)
    lead, n = pos.shape[:-2], pos.shape[-2]
    reason = _square_count_reason(n)
    if reason:
        raise ConfigError(reason)
    flat = pos.reshape(-1, n, 2)
    if n <= params.exact_max_robots:
        squares, costs = _exact_squares(flat, params)
        out = _accumulate(costs, squares, n, params.upscale)
    else:
        squares = np.stack([_fitted_squares(p, params) for p in flat])
        out = _per_robot_discrepancy(flat, flat, squares, params)
    return out.reshape(*lead, n)


def square_lattice_discrepancy_for(
    positions: np.ndarray, squares: np.ndarray, params: SquareLatticeParams = SquareLatticeParams()
) -> np.ndarray:
    """Eq. 5.12 for positions [n, 2] with the squares [K, 4] given instead of optimised.

    Every robot must be in at least one square.
    """
    pos = _as_positions(positions, "positions")
    sq = np.asarray(squares, dtype=np.intp)
    n = pos.shape[0]
    if sq.ndim != 2 or sq.shape[1] != 4 or sq.min(initial=0) < 0 or sq.max(initial=0) >= n:
        raise ConfigError(f"squares must be [K, 4] robot indices in [0, {n}), got shape {sq.shape}")
    if np.setdiff1d(np.arange(n), sq).size:
        raise ConfigError("squares must cover every robot (eq. 5.10's constraint)")
    return _per_robot_discrepancy(pos[None], pos[None], sq[None], params)[0]


def square_lattice_only_moved(prev: np.ndarray, new: np.ndarray, params: SquareLatticeParams) -> np.ndarray:
    """``G_i(t-1, t)``.

    Up to the exact cutoff it is exact: the n configurations "prev with row i replaced" are
    solved in one batched search.  Above it, the squares fitted to ``prev`` are kept and only
    robot i's distances to its square mates change (departure: no re-fit per robot, which
    would cost n fits; in spot checks at 50 robots with 8 mm moves, from random starts and
    near-lattices, re-fitting gave the same value for every robot).
    """
    n = prev.shape[0]
    if n <= params.exact_max_robots:
        return _generic_stack_diagonal(prev, new, lambda stack: square_lattice_discrepancy(stack, params))
    squares = _fitted_squares(prev, params)[None]
    return _per_robot_discrepancy(new[None], prev[None], squares, params)[0]


# ================================================================================================
# Task specs and the registry
# ================================================================================================
def _as_positions(positions: Any, what: str) -> np.ndarray:
    arr = np.asarray(positions, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ConfigError(f"{what} must be an [n, 2] array of x, y in metres, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what} must be finite (no NaN or inf)")
    view = arr.view()
    view.flags.writeable = False  # a task function must not edit the caller's positions
    return view


def _generic_stack_diagonal(
    prev: np.ndarray, new: np.ndarray, batched_fn: Callable[[np.ndarray], np.ndarray]
) -> np.ndarray:
    """``batched_fn`` on the n configurations "prev with row i = new[i]", entry i of config i."""
    n = prev.shape[0]
    stack = np.repeat(prev[None], n, axis=0)
    idx = np.arange(n)
    stack[idx, idx] = new
    stack.flags.writeable = False
    return np.asarray(batched_fn(stack))[idx, idx]


@dataclass(frozen=True)
class TaskSpec:
    """One task: its discrepancy ``D_i``, parameters and reward constants.

    Fields:
        name: registry key.
        discrepancy_fn: ``f(positions [n, 2], params) -> D_i [n]``; with ``batched=True`` it must
            also accept ``[..., n, 2]`` and return ``[..., n]``.  It must not modify its input
            (inputs are passed read-only).
        params: a dataclass instance (frozen) handed to the functions.
        collision_penalty: ``U_C`` subtracted from a colliding robot's reward (thesis: 5, 30 for
            aggregation).
        moving_penalty: ``U_M`` subtracted when a robot moves (thesis: 0.1).
        min_robots: smallest usable swarm.
        only_moved_fn: optional specialised ``f(prev, new, params) -> D_i(t-1, t) [n]``; without
            it the generic fallback evaluates ``discrepancy_fn`` on the n one-robot-moved
            configurations.
        batched: ``discrepancy_fn`` handles leading batch dimensions (the fallback then makes one
            call instead of n).
        robot_count_check: optional ``check(n) -> reason or None`` for counts beyond
            ``min_robots`` (e.g. the square lattice refuses primes).
        description: one line for listings.
        start_spread_factor: the random start's scale, ``max pairwise distance <= factor * d_r * n``
            (thesis 6.1: 3).  The square lattice uses 1.5: at 3 its discrepancy from a random start
            (D_T/n 109-566 for n = 4..9) is far above the thesis' own initial values (37-42) and above
            its failure limit D_T > 150 n, so every episode would end at the first tick; at 1.5 the
            initial D_T/n is 30-69, close to the thesis' columns.  Still within the thesis' bound.
    """

    name: str
    discrepancy_fn: DiscrepancyFn
    params: Any
    collision_penalty: float = 5.0
    moving_penalty: float = 0.1
    min_robots: int = 2
    only_moved_fn: OnlyMovedFn | None = None
    batched: bool = False
    robot_count_check: RobotCountCheck | None = None
    description: str = ""
    start_spread_factor: float = 3.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ConfigError(f"task name must be a non-empty identifier (letters, digits, _), got {self.name!r}")
        if not callable(self.discrepancy_fn):
            raise ConfigError(f"task {self.name!r}: discrepancy_fn must be callable")
        if self.only_moved_fn is not None and not callable(self.only_moved_fn):
            raise ConfigError(f"task {self.name!r}: only_moved_fn must be callable or None")
        if not dataclasses.is_dataclass(self.params) or isinstance(self.params, type):
            raise ConfigError(f"task {self.name!r}: params must be a dataclass instance, got {type(self.params).__name__}")
        for field_name in ("collision_penalty", "moving_penalty"):
            value = getattr(self, field_name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"task {self.name!r}: {field_name} must be a finite number >= 0, got {value!r}")
        if not isinstance(self.min_robots, int) or self.min_robots < 1:
            raise ConfigError(f"task {self.name!r}: min_robots must be an int >= 1, got {self.min_robots!r}")

    # ---- validation ------------------------------------------------------------------------
    def robot_count_problem(self, n: int) -> str | None:
        """Why ``n`` robots cannot run this task, or ``None`` when they can."""
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool):
            return f"task {self.name!r}: robot count must be an int, got {n!r}"
        # The task's own check, when it objects, says more than the bare minimum would.
        specific = self.robot_count_check(int(n)) if self.robot_count_check is not None else None
        if specific:
            return specific
        if n < self.min_robots:
            return f"task {self.name!r} needs at least {self.min_robots} robots, got {n}"
        return None

    def validate_robot_count(self, n: int) -> None:
        """Raise :class:`ConfigError` saying why ``n`` robots are unusable; silent when fine."""
        problem = self.robot_count_problem(n)
        if problem:
            raise ConfigError(problem)

    # ---- evaluation ------------------------------------------------------------------------
    def discrepancy(self, positions: np.ndarray) -> np.ndarray:
        """``D_i(t)`` [n] float64 for positions [n, 2] (metres)."""
        pos = _as_positions(positions, "positions")
        self.validate_robot_count(pos.shape[0])
        return self._checked(self.discrepancy_fn(pos, self.params), pos.shape[:1], "discrepancy_fn")

    def discrepancy_batch(self, positions: np.ndarray) -> np.ndarray:
        """``D_i`` [B, n] for B configurations [B, n, 2] (one call when ``batched``)."""
        arr = np.asarray(positions, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[2] != 2:
            raise ConfigError(f"positions must be a [B, n, 2] array, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ConfigError("positions must be finite (no NaN or inf)")
        self.validate_robot_count(arr.shape[1])
        view = arr.view()
        view.flags.writeable = False
        if self.batched:
            out = self.discrepancy_fn(view, self.params)
        else:
            out = np.stack([np.asarray(self.discrepancy_fn(p, self.params), dtype=np.float64) for p in view])
        return self._checked(out, arr.shape[:2], "discrepancy_fn")

    def total(self, positions: np.ndarray) -> float:
        """``D_T(t) = sum_i D_i(t)``."""
        return float(self.discrepancy(positions).sum())

    def discrepancy_only_moved(self, prev_positions: np.ndarray, new_positions: np.ndarray) -> np.ndarray:
        """``D_i(t-1, t)`` [n]: entry i is ``D_i`` of ``prev`` with only row i replaced by ``new[i]``."""
        prev = _as_positions(prev_positions, "prev_positions")
        new = _as_positions(new_positions, "new_positions")
        if prev.shape != new.shape:
            raise ConfigError(f"prev_positions {prev.shape} and new_positions {new.shape} must have the same shape")
        self.validate_robot_count(prev.shape[0])
        if self.only_moved_fn is not None:
            out = self.only_moved_fn(prev, new, self.params)
            return self._checked(out, prev.shape[:1], "only_moved_fn")
        if self.batched:
            out = _generic_stack_diagonal(prev, new, lambda stack: self.discrepancy_fn(stack, self.params))
        else:
            n = prev.shape[0]
            out = np.empty(n)
            stack = np.array(prev)
            for i in range(n):  # a plain user function sees one configuration at a time
                stack[i] = new[i]
                stack.flags.writeable = False
                out[i] = np.asarray(self.discrepancy_fn(stack, self.params), dtype=np.float64)[i]
                stack.flags.writeable = True
                stack[i] = prev[i]
        return self._checked(out, prev.shape[:1], "discrepancy_fn")

    def with_params(self, **changes: Any) -> "TaskSpec":
        """A copy with some parameter fields replaced (e.g. from a TOML preset)."""
        try:
            params = dataclasses.replace(self.params, **changes)
        except TypeError as exc:
            valid = ", ".join(f.name for f in dataclasses.fields(self.params))
            raise ConfigError(f"task {self.name!r}: unknown parameter in {sorted(changes)}; valid: {valid}") from exc
        return dataclasses.replace(self, params=params)

    def _checked(self, out: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
        arr = np.asarray(out, dtype=np.float64)
        if arr.shape != shape:
            raise ConfigError(f"task {self.name!r}: {what} returned shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"task {self.name!r}: {what} returned non-finite values")
        return arr


class TaskRegistry:
    """Name -> :class:`TaskSpec`.  The module keeps one default registry behind the functions."""

    def __init__(self, specs: tuple[TaskSpec, ...] = ()) -> None:
        self._specs: dict[str, TaskSpec] = {}
        self._protected: set[str] = set()
        for spec in specs:
            self.register(spec)

    def register(self, spec: TaskSpec, *, replace: bool = False, protect: bool = False) -> TaskSpec:
        if not isinstance(spec, TaskSpec):
            raise ConfigError(f"register expects a TaskSpec, got {type(spec).__name__}")
        if spec.name in self._specs and not replace:
            raise ConfigError(f"task {spec.name!r} is already registered; pass replace=True to replace it")
        self._specs[spec.name] = spec
        if protect:
            self._protected.add(spec.name)
        logger.debug("registered task %r", spec.name)
        return spec

    def unregister(self, name: str) -> None:
        if name in self._protected:
            raise ConfigError(f"task {name!r} is built in and cannot be unregistered (replace=True overrides it)")
        if name not in self._specs:
            raise self._unknown(name)
        del self._specs[name]

    def get(self, name: str) -> TaskSpec:
        try:
            return self._specs[name]
        except (KeyError, TypeError):
            raise self._unknown(name) from None

    def names(self) -> tuple[str, ...]:
        return tuple(sorted(self._specs))

    def _unknown(self, name: object) -> UnknownNameError:
        return UnknownNameError(f"unknown task {name!r}; known tasks: {', '.join(self.names())}")


def _builtin_specs() -> tuple[TaskSpec, ...]:
    return (
        TaskSpec(
            "dispersion", dispersion_discrepancy, DispersionParams(), collision_penalty=5.0, min_robots=2,
            only_moved_fn=dispersion_only_moved, batched=True,
            description="spread out to l from the nearest robot (eq. 5.4)",
        ),
        TaskSpec(
            "square_lattice", square_lattice_discrepancy, SquareLatticeParams(), collision_penalty=5.0, min_robots=4,
            only_moved_fn=square_lattice_only_moved, batched=True, robot_count_check=_square_count_reason,
            description="form a lattice of squares of side l (eqs. 5.7-5.13)", start_spread_factor=1.5,
        ),
        TaskSpec(
            "aggregation", aggregation_discrepancy, AggregationParams(), collision_penalty=30.0, min_robots=2,
            only_moved_fn=aggregation_only_moved, batched=True,
            description="gather to packing density 0.6 (eqs. 5.15-5.18)",
        ),
        TaskSpec(
            "chain", chain_discrepancy, ChainParams(), collision_penalty=5.0, min_robots=3,
            only_moved_fn=chain_only_moved, batched=True,
            description="line up with the two nearest robots, l apart (eq. 5.22)",
        ),
    )


_DEFAULT_REGISTRY = TaskRegistry()
for _spec in _builtin_specs():
    _DEFAULT_REGISTRY.register(_spec, protect=True)
del _spec


def register_task(spec: TaskSpec, *, replace: bool = False) -> TaskSpec:
    """Add a task to the default registry (``replace=True`` to override an existing name)."""
    return _DEFAULT_REGISTRY.register(spec, replace=replace)


def unregister_task(name: str) -> None:
    """Remove a user task from the default registry (built-in tasks cannot be removed)."""
    _DEFAULT_REGISTRY.unregister(name)


def get_task(name: str) -> TaskSpec:
    """The registered task ``name``; :class:`UnknownNameError` lists the known names otherwise."""
    return _DEFAULT_REGISTRY.get(name)


def task_names() -> tuple[str, ...]:
    """Registered task names, sorted."""
    return _DEFAULT_REGISTRY.names()

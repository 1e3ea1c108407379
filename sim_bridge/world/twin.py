"""The PyBullet twin of n e-puck robots on an open floor.

:class:`Twin` is the one object the environment drives: ``reset(seed)`` or ``set_poses``, then per
tick ``step_actions`` (or ``step_velocities``) and ``ray_distances``.  The robots' poses live in
numpy here (the authority); the pieces it is made of each hold one part of the world:

* :mod:`sim_bridge.world.twin_motion` -- differential-drive kinematics (the motion model and how
  it departs from the thesis' V-REP dynamics);
* :mod:`sim_bridge.world.twin_scene` -- the PyBullet client, its bodies and contact queries;
* :mod:`sim_bridge.world.twin_sensors` -- the distance-sensor rays;
* :mod:`sim_bridge.world.twin_starts` -- random starts (thesis 6.1).

Collisions do not push anything.  A robot whose move leaves its body interpenetrating another
body is *blocked*: it is put back where it was at the start of the tick (it bumps and stops) and
reported as collided.  When both robots of a contact moved, both are put back.  Putting one robot
back can make it overlap a third robot that moved into its old place, so detection repeats until
no contact is left; bodies never interpenetrate by more than ``contact_tolerance_m``.  A struck
robot that did not move appears in ``StepResult.contacts`` but not in ``StepResult.collided``.
Frozen robots (dead, failed) do not move but keep their bodies: they block others and are seen
by sensors.  Every placement forgets Bullet's contact history, so ``reset(seed)`` replays
bit-identically whatever ran before.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, SimulationError
from sim_bridge.world.twin_motion import DifferentialDrive, wrap_pi
from sim_bridge.world.twin_scene import TwinScene
from sim_bridge.world.twin_sensors import SensorRays
from sim_bridge.world.twin_starts import StartSampler

__all__ = ["MAX_ROBOTS", "MIN_ROBOTS", "StepResult", "Twin", "TwinConfig", "TwinInputError"]

logger = logging.getLogger(__name__)

MIN_ROBOTS = 2
MAX_ROBOTS = 200


class TwinInputError(SimulationError, ValueError):
    """An argument given to a :class:`Twin` method has the wrong shape, type or value."""


@dataclass(frozen=True)
class TwinConfig:
    """Settings of one twin (units in the names).

    Geometry the contract owns (body diameter, wheels, axle, sensor angles and
    range, ``tau_s``, the action table) comes from the contract, never from here.

    ``n_robots``: 2..200.
    ``start_spread_factor``: the start disc's diameter is
    ``start_spread_factor * body_diameter_m * n_robots`` (thesis: 3, i.e. 3 d_r n).
    ``min_start_separation_m``: smallest centre-to-centre distance at the start
    (at least the body diameter).
    ``body_height_m``, ``sensor_height_m``: cylinder height and ray height above
    the floor (the ray must lie inside the body's height band).
    ``max_start_attempts``: candidate positions drawn per reset before giving up.
    ``max_wheel_speed_rev_per_s``: wheel speed limit (e-puck: 1 rev/s).
    ``ray_start_offset_m``: how far outside its own surface a ray starts (below
    the contract's ``range_min_m``, so no reading changes).
    ``contact_tolerance_m``: penetration depth up to which two bodies count as
    touching, not colliding (absorbs rounding in Bullet's distances).
    ``sensor_mesh_segments``: sides of the prism that rays see.
    """

    n_robots: int
    start_spread_factor: float = 3.0
    min_start_separation_m: float = 0.10
    body_height_m: float = 0.05
    sensor_height_m: float = 0.03
    max_start_attempts: int = 100_000
    max_wheel_speed_rev_per_s: float = 1.0
    ray_start_offset_m: float = 1e-4
    contact_tolerance_m: float = 1e-6
    sensor_mesh_segments: int = 128

    def __post_init__(self) -> None:
        if isinstance(self.n_robots, bool) or not isinstance(self.n_robots, (int, np.integer)):
            raise ConfigError(f"n_robots must be an int in {MIN_ROBOTS}..{MAX_ROBOTS}; got {self.n_robots!r}")
        if not MIN_ROBOTS <= self.n_robots <= MAX_ROBOTS:
            raise ConfigError(f"n_robots must be in {MIN_ROBOTS}..{MAX_ROBOTS}; got {self.n_robots}")
        positive = {
            "start_spread_factor": self.start_spread_factor,
            "min_start_separation_m": self.min_start_separation_m,
            "body_height_m": self.body_height_m,
            "max_wheel_speed_rev_per_s": self.max_wheel_speed_rev_per_s,
            "ray_start_offset_m": self.ray_start_offset_m,
        }
        for name, value in positive.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number > 0; got {value!r}")
        if not 0.0 < self.sensor_height_m < self.body_height_m:
            raise ConfigError(
                f"sensor_height_m must lie inside the body, in (0, body_height_m={self.body_height_m}); "
                f"got {self.sensor_height_m}"
            )
        if not (math.isfinite(self.contact_tolerance_m) and 0.0 <= self.contact_tolerance_m < 1e-3):
            raise ConfigError(f"contact_tolerance_m must be in [0, 1e-3) m; got {self.contact_tolerance_m}")
        if not isinstance(self.max_start_attempts, (int, np.integer)) or self.max_start_attempts < self.n_robots:
            raise ConfigError(
                f"max_start_attempts must be an int >= n_robots={self.n_robots}; got {self.max_start_attempts!r}"
            )
        if not isinstance(self.sensor_mesh_segments, (int, np.integer)) or self.sensor_mesh_segments < 16:
            raise ConfigError(f"sensor_mesh_segments must be an int >= 16; got {self.sensor_mesh_segments!r}")


@dataclass(frozen=True, eq=False)
class StepResult:
    """What one control tick did.

    ``collided[i]``: robot i's move was blocked by a contact and undone.
    ``moved[i]``: robot i's pose changed this tick.
    ``contacts``: every pair ``(i, j)``, ``i < j``, found interpenetrating while the
    tick was resolved, sorted.
    """

    collided: np.ndarray
    moved: np.ndarray
    contacts: list[tuple[int, int]]


class Twin:
    """n e-puck robots in one PyBullet DIRECT client (see the module docstring).

    Poses are undefined until :meth:`reset` or :meth:`set_poses` is called.  Use as
    a context manager, or call :meth:`close`.
    """

    def __init__(self, config: TwinConfig, contract: Contract = CONTRACT_V1) -> None:
        self._scene: TwinScene | None = None
        self.config = config
        self.contract = contract
        if config.ray_start_offset_m >= contract.range_min_m:
            raise ConfigError(
                f"ray_start_offset_m={config.ray_start_offset_m} m must be below the contract's "
                f"range_min_m={contract.range_min_m} m, or touching bodies would read as absent"
            )
        self._starts = StartSampler(config, contract)
        self._drive = DifferentialDrive(contract, config.max_wheel_speed_rev_per_s)
        self._rays = SensorRays(config, contract)
        self._poses = np.zeros((config.n_robots, 3), dtype=np.float64)
        self._placed = False
        self._scene = TwinScene(config, contract.body_diameter_m / 2.0)

    # ---- properties -----------------------------------------------------------------------
    @property
    def n_robots(self) -> int:
        return self.config.n_robots

    @property
    def tau_s(self) -> float:
        return self.contract.tau_s

    @property
    def max_wheel_speed_mps(self) -> float:
        """Largest wheel surface speed a command can reach (m/s)."""
        return self._drive.max_wheel_speed_mps

    @property
    def client_id(self) -> int:
        """The PyBullet client this twin owns."""
        return self._require_scene().client_id

    @property
    def closed(self) -> bool:
        return self._scene is None or self._scene.closed

    @property
    def poses(self) -> np.ndarray:
        """[n, 3] copy: x_m, y_m, yaw_rad with yaw in [-pi, pi)."""
        self._require_placed()
        return self._poses.copy()

    @property
    def positions(self) -> np.ndarray:
        """[n, 2] copy of the centres, metres."""
        self._require_placed()
        return self._poses[:, :2].copy()

    def _require_scene(self) -> TwinScene:
        if self._scene is None or self._scene.closed:
            raise SimulationError("this Twin is closed; create a new one")
        return self._scene

    def _require_placed(self) -> TwinScene:
        scene = self._require_scene()
        if not self._placed:
            raise SimulationError("robot poses are not set yet; call reset(seed) or set_poses(poses) first")
        return scene

    # ---- placement ------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Draw a random start (see :mod:`sim_bridge.world.twin_starts`); contact history is forgotten.

        Raises :class:`SimulationError` if ``max_start_attempts`` candidate
        positions did not give every robot its separation.
        """
        scene = self._require_scene()
        placed, headings, drawn = self._starts.draw(seed)
        self._place_all(scene, placed, headings)
        logger.debug("twin reset: %d robots, seed %s, %d candidate positions drawn", self.n_robots, seed, drawn)

    def set_poses(self, poses: np.ndarray) -> None:
        """Place every robot at ``poses`` [n, 3] (x_m, y_m, yaw_rad; yaw is wrapped).

        Raises :class:`TwinInputError` for a wrong shape, a non-finite value or
        bodies that would interpenetrate (centres closer than the body diameter).
        """
        scene = self._require_scene()
        n = self.config.n_robots
        arr = np.asarray(poses, dtype=np.float64)
        if arr.shape != (n, 3):
            raise TwinInputError(f"poses must have shape ({n}, 3) (x_m, y_m, yaw_rad per robot); got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = sorted(set(np.nonzero(~np.isfinite(arr))[0].tolist()))
            raise TwinInputError(f"poses must be finite; robots {bad} have nan/inf values")
        diff = arr[:, None, :2] - arr[None, :, :2]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        np.fill_diagonal(dist, np.inf)
        limit = self.contract.body_diameter_m - self.config.contact_tolerance_m
        if np.any(dist < limit):
            i, j = np.unravel_index(np.argmin(dist), dist.shape)
            raise TwinInputError(
                f"robots {min(i, j)} and {max(i, j)} would interpenetrate: centres {dist[i, j]:.6f} m apart, "
                f"less than the body diameter {self.contract.body_diameter_m} m"
            )
        self._place_all(scene, arr[:, :2], arr[:, 2])

    def _place_all(self, scene: TwinScene, centres: np.ndarray, yaws: np.ndarray) -> None:
        """Every robot to ``centres`` [n, 2] and ``yaws`` [n] (wrapped here), with no contact history."""
        scene.forget_contacts()
        self._poses[:, :2] = centres
        self._poses[:, 2] = wrap_pi(yaws)
        self._placed = True
        scene.move_bodies(self._poses, np.arange(self.config.n_robots))

    # ---- stepping -------------------------------------------------------------------------
    def step_actions(self, actions: np.ndarray, frozen: np.ndarray | None = None) -> StepResult:
        """One tick with contract action indices ``actions`` [n] (see ``contract.action_table``)."""
        n = self.config.n_robots
        arr = np.asarray(actions)
        if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer):
            raise TwinInputError(f"actions must be an int array of shape ({n},); got {arr.dtype} {arr.shape}")
        na = self.contract.n_actions
        if np.any((arr < 0) | (arr >= na)):
            bad = sorted(set(arr[(arr < 0) | (arr >= na)].tolist()))
            raise TwinInputError(f"actions must be in 0..{na - 1}; got {bad}")
        v, w = self._drive.velocities_of(arr)
        return self.step_velocities(v, w, frozen)

    def step_velocities(
        self, v_mps: np.ndarray, w_radps: np.ndarray, frozen: np.ndarray | None = None
    ) -> StepResult:
        """One tick of ``tau_s`` with per-robot commands v_mps [n], w_radps [n] (ccw positive).

        ``frozen`` [n] bool: robots that do not move this tick (their commands are
        ignored but must still be finite).
        """
        scene = self._require_placed()
        n = self.config.n_robots
        v = np.asarray(v_mps, dtype=np.float64)
        w = np.asarray(w_radps, dtype=np.float64)
        if v.shape != (n,) or w.shape != (n,):
            raise TwinInputError(f"v_mps and w_radps must have shape ({n},); got {v.shape} and {w.shape}")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            raise TwinInputError("v_mps and w_radps must be finite (give stopped robots 0, or freeze them)")
        if frozen is None:
            still = np.zeros(n, dtype=bool)
        else:
            still = np.asarray(frozen)
            if still.shape != (n,) or still.dtype != bool:
                raise TwinInputError(f"frozen must be a bool array of shape ({n},); got {still.dtype} {still.shape}")

        old = self._poses.copy()
        new = self._drive.integrate(old, v, w)
        new[still] = old[still]
        pending = np.any(new != old, axis=1)  # robots standing at their new pose
        self._poses[pending] = new[pending]
        scene.move_bodies(self._poses, np.flatnonzero(pending))
        collided, contacts = self._undo_blocked_moves(scene, old, pending)
        moved = np.any(self._poses != old, axis=1)
        return StepResult(collided=collided, moved=moved, contacts=sorted(contacts))

    def _undo_blocked_moves(
        self, scene: TwinScene, old: np.ndarray, pending: np.ndarray
    ) -> tuple[np.ndarray, set[tuple[int, int]]]:
        """Put robots of ``pending`` whose new pose interpenetrates a body back at ``old``, until no contact is left.

        Returns ``(collided [n], every contact pair seen)``; ``pending`` is updated in place.
        """
        n = self.config.n_robots
        collided = np.zeros(n, dtype=bool)
        contacts: set[tuple[int, int]] = set()
        while np.any(pending):
            pairs = scene.interpenetrating_pairs()
            if not pairs:
                break
            contacts.update(pairs)
            ii = np.fromiter((p[0] for p in pairs), dtype=np.intp, count=len(pairs))
            jj = np.fromiter((p[1] for p in pairs), dtype=np.intp, count=len(pairs))
            involved = np.zeros(n, dtype=bool)
            involved[ii] = True
            involved[jj] = True
            undo = involved & pending
            if not np.any(undo):
                # only robots that did not move are in contact: nothing this tick can resolve
                logger.debug("contacts %s between robots that did not move; left as they are", pairs)
                break
            self._poses[undo] = old[undo]
            pending &= ~undo
            collided |= undo
            scene.move_bodies(self._poses, np.flatnonzero(undo))
        return collided, contacts

    # ---- sensing --------------------------------------------------------------------------
    def ray_distances(self) -> np.ndarray:
        """[n, n_sensors] distances (m) from each robot's surface to the first hit; inf = nothing in range.

        See :mod:`sim_bridge.world.twin_sensors`.
        """
        scene = self._require_placed()
        return self._rays.distances(scene, self._poses)

    # ---- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the PyBullet client.  Safe to call more than once."""
        if self._scene is not None:
            self._scene.close()

    def __enter__(self) -> "Twin":
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"client {self._scene.client_id}"
        return f"Twin(n_robots={self.config.n_robots}, {state})"

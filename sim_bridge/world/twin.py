"""The PyBullet twin of n e-puck robots on an open floor.

One :class:`Twin` owns one PyBullet client in DIRECT mode; every PyBullet call
passes ``physicsClientId`` so any number of twins live in one process without
seeing each other.  The robots' poses are kept in numpy (the authority); PyBullet
holds a mirror of them and answers two questions: which robot bodies
interpenetrate (collisions) and what each distance sensor's ray hits.

Motion model (a departure from the thesis, which ran V-REP's full rigid-body
dynamics of the e-puck model):

* Each control tick of ``tau_s`` a robot follows differential-drive kinematics
  from its command ``(v_mps, w_radps)``, integrated exactly over the tick (the
  unicycle arc; a straight line when ``w == 0``).  There is no inertia, wheel slip,
  motor lag or friction: a command acts at once and for the whole tick.
* Wheel surface speeds ``v -+ w * axle/2`` are clipped, each wheel on its own as
  the e-puck firmware clamps each motor, to ``max_wheel_speed_rev_per_s`` wheel
  revolutions per second (e-puck: 1000 steps/s on a 1000-step/rev motor, i.e.
  ``pi * 0.041 m = 0.129 m/s``).  Contract v1's actions (at most 40 mm/s, or
  26.5 mm/s per wheel when rotating) are never clipped.
* Collisions do not push anything.  A robot whose move leaves its body
  interpenetrating another body is *blocked*: it is put back where it was at the
  start of the tick (it bumps and stops) and reported as collided.  When both
  robots of a contact moved, both are put back.  Putting one robot back can make
  it overlap a third robot that moved into its old place, so detection repeats
  until no contact is left; bodies never interpenetrate by more than
  ``contact_tolerance_m``.  A struck robot that did not move appears in
  ``StepResult.contacts`` but not in ``StepResult.collided``.
* Frozen robots (dead, failed) do not move but keep their bodies: they block
  others and are seen by sensors.

Geometry.  Robots are upright cylinders of the contract's 70 mm body diameter.
Contacts come from PyBullet's collision detection on exact cylinder shapes
(GJK/EPA; the signed distances it reports are accurate to ~1e-9 m here).  Rays do
not hit those cylinders: Bullet's ray-versus-convex test measured up to 6 mm off
on a 35 mm cylinder and reported hits up to ~3 mm outside it at grazing
incidence.  Each robot therefore also carries a ray-only body, a static triangle
mesh tube (a ``sensor_mesh_segments``-gon prism inscribed in the body circle;
ray-versus-triangle is exact), which takes part in no contact.  With 128
segments a sensor sees a body at most 0.04 mm farther than its true circle head
on (more at grazing incidence, where the reading hardly matters).  The contact
cylinders are kept in a separate layer 10 m below the floor, out of every ray's
way (a speed measure; see ``_CONTACT_LAYER_Z_M``); the twin has no floor, walls
or gravity, and never takes a physics step.

Sensors.  Eight horizontal rays per robot at ``sensor_height_m`` along the
contract's sensor angles (relative to the robot's yaw), cast in one
``rayTestBatch`` call for all robots.  A ray starts ``ray_start_offset_m`` outside
the robot's own surface (so it can never see its own body) and ends
``range_max_m`` from the surface.  :meth:`Twin.ray_distances` returns the
distance from the body surface to the first hit in metres, ``inf`` when nothing is
within range.  A ray that starts inside another body (two robots within
``ray_start_offset_m`` of touching) reads 0.  Readings are not normalised here:
:func:`runtime.contract.readings_from_distances` does that, after the
environment has applied its fault models to these distances.

Start configuration (thesis 6.1): centres uniform in a disc of diameter
``start_spread_factor * body_diameter_m * n`` (so every pairwise centre distance is
at most the thesis' ``3 d_r n``), rejection-sampled for ``min_start_separation_m``,
headings uniform in ``[-pi, pi)``; all drawn from ``numpy.random.default_rng(seed)``.
Every placement (:meth:`Twin.reset`, :meth:`Twin.set_poses`) first parks the
bodies far apart and runs one collision pass, which empties Bullet's cached
contact manifolds, so no contact state carries from one episode into the next
and ``reset(seed)`` replays bit-identically whatever ran before.  (Rebuilding the
world would do the same but costs ~0.5 ms per body in ``createMultiBody``.)
"""

from __future__ import annotations

import logging
import math
import operator
from dataclasses import dataclass
from types import TracebackType

import numpy as np
import pybullet

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError, SimulationError

__all__ = ["MAX_ROBOTS", "MIN_ROBOTS", "StepResult", "Twin", "TwinConfig", "TwinInputError"]

logger = logging.getLogger(__name__)

MIN_ROBOTS = 2
MAX_ROBOTS = 200

# Collision groups: robot cylinders collide only with each other; sensor meshes
# collide with nothing and are the only bodies rays can hit.
_BODY_GROUP = 1
_SENSOR_GROUP = 2
# The contact cylinders live in their own horizontal layer this far below the
# floor: rayTestBatch applies its collision mask only after the narrow phase, so
# cylinders at sensor height would cost a ray-versus-cylinder test on every ray
# (half the ray time at 50 robots) even though no ray may hit them.  All
# cylinders share the layer, so contacts are unchanged.
_CONTACT_LAYER_Z_M = -10.0
# Bodies must be dynamic (mass > 0): Bullet never tests static-versus-static
# pairs.  No simulation step is ever taken, so the value itself has no effect.
_BODY_MASS_KG = 0.16
_TWO_PI = 2.0 * math.pi
# rayTestBatch hit tuples: (objectUniqueId, linkIndex, hitFraction, hitPosition, hitNormal)
_FIRST = operator.itemgetter(0)
_THIRD = operator.itemgetter(2)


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


def _wrap_pi(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi) (the modulo can round up to exactly pi)."""
    wrapped = np.mod(angle + math.pi, _TWO_PI) - math.pi
    return np.where(wrapped >= math.pi, wrapped - _TWO_PI, wrapped)


class Twin:
    """n e-puck robots in one PyBullet DIRECT client (see the module docstring).

    Poses are undefined until :meth:`reset` or :meth:`set_poses` is called.  Use as
    a context manager, or call :meth:`close`.
    """

    def __init__(self, config: TwinConfig, contract: Contract = CONTRACT_V1) -> None:
        self._client: int | None = None
        self.config = config
        self.contract = contract
        n = config.n_robots
        self._radius_m = contract.body_diameter_m / 2.0
        if config.ray_start_offset_m >= contract.range_min_m:
            raise ConfigError(
                f"ray_start_offset_m={config.ray_start_offset_m} m must be below the contract's "
                f"range_min_m={contract.range_min_m} m, or touching bodies would read as absent"
            )
        self._check_start_feasible()
        self._max_wheel_speed_mps = math.pi * contract.wheel_diameter_m * config.max_wheel_speed_rev_per_s
        self._sensor_angles = np.asarray(contract.sensor_angles_rad, dtype=np.float64)
        table = np.asarray(contract.action_table, dtype=np.float64)
        self._action_v = table[:, 0].copy()
        self._action_w = table[:, 1].copy()
        self._poses = np.zeros((n, 3), dtype=np.float64)
        self._placed = False
        self._body_uids: list[int] = []
        self._sensor_uids: list[int] = []
        self._robot_of_uid = np.zeros(0, dtype=np.int64)
        self._sensor_dirty = np.ones(n, dtype=bool)
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            self._client = None
            raise SimulationError("pybullet.connect(DIRECT) failed: PyBullet could not start a physics client")
        try:
            self._build_world()
        except Exception:
            self.close()
            raise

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
        return self._max_wheel_speed_mps

    @property
    def client_id(self) -> int:
        """The PyBullet client this twin owns."""
        return self._require_client()

    @property
    def closed(self) -> bool:
        return self._client is None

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

    # ---- world ----------------------------------------------------------------------------
    def _build_world(self) -> None:
        """Create every body in an empty world (once per twin: body creation is slow)."""
        cid = self._require_client()
        pybullet.resetSimulation(physicsClientId=cid)
        # AND filter mode, so a pair collides only when each accepts the other's group
        pybullet.setPhysicsEngineParameter(collisionFilterMode=0, physicsClientId=cid)
        pybullet.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        cfg = self.config
        body_shape = pybullet.createCollisionShape(
            pybullet.GEOM_CYLINDER, radius=self._radius_m, height=cfg.body_height_m, physicsClientId=cid
        )
        vertices, indices = self._sensor_tube()
        sensor_shape = pybullet.createCollisionShape(
            pybullet.GEOM_MESH, vertices=vertices, indices=indices, physicsClientId=cid
        )
        if body_shape < 0 or sensor_shape < 0:
            raise SimulationError("PyBullet could not create the robot collision shapes")
        n = cfg.n_robots
        z = cfg.body_height_m / 2.0
        # park bodies far apart on a line until poses are set; never used as a start
        self._body_uids = []
        self._sensor_uids = []
        for i in range(n):
            park = [1000.0 + i, 1000.0, _CONTACT_LAYER_Z_M + z]
            uid = pybullet.createMultiBody(
                baseMass=_BODY_MASS_KG, baseCollisionShapeIndex=body_shape, basePosition=park,
                physicsClientId=cid,
            )
            pybullet.setCollisionFilterGroupMask(uid, -1, _BODY_GROUP, _BODY_GROUP, physicsClientId=cid)
            pybullet.changeDynamics(
                uid, -1, activationState=pybullet.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=cid
            )
            self._body_uids.append(uid)
        for i in range(n):
            park = [1000.0 + i, 1000.0, z]
            uid = pybullet.createMultiBody(
                baseMass=0.0, baseCollisionShapeIndex=sensor_shape, basePosition=park, physicsClientId=cid
            )
            # the ray callback's own group is Bullet's default filter (1), so the mask must admit it
            pybullet.setCollisionFilterGroupMask(uid, -1, _SENSOR_GROUP, _BODY_GROUP, physicsClientId=cid)
            self._sensor_uids.append(uid)
        all_uids = self._body_uids + self._sensor_uids
        self._robot_of_uid = np.full(max(all_uids) + 1, -1, dtype=np.int64)
        self._robot_of_uid[self._body_uids] = np.arange(n)
        self._robot_of_uid[self._sensor_uids] = np.arange(n)
        self._sensor_dirty[:] = True
        self._placed = False

    def _forget_contacts(self) -> None:
        """Empty Bullet's contact manifolds so the next tick depends only on the poses.

        Parked a metre apart, no pair is within the contact breaking threshold, and
        one collision pass drops every cached point.
        """
        cid = self._client
        z = _CONTACT_LAYER_Z_M + self.config.body_height_m / 2.0
        for i, uid in enumerate(self._body_uids):
            pybullet.resetBasePositionAndOrientation(uid, [1000.0 + i, 1000.0, z], [0.0, 0.0, 0.0, 1.0],
                                                     physicsClientId=cid)
        pybullet.performCollisionDetection(physicsClientId=cid)
        left = pybullet.getContactPoints(physicsClientId=cid)
        if left:
            raise SimulationError(f"PyBullet kept {len(left)} contact points after parking every body apart")

    def _sensor_tube(self) -> tuple[list[list[float]], list[int]]:
        """An open prism inscribed in the body circle, centred on the body's origin.

        Open at top and bottom: rays are horizontal and never reach the caps.
        """
        k = int(self.config.sensor_mesh_segments)
        r = self._radius_m
        half_h = self.config.body_height_m / 2.0
        theta = np.arange(k) * (_TWO_PI / k)
        ring = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
        vertices = [[x, y, half_h] for x, y in ring] + [[x, y, -half_h] for x, y in ring]
        indices: list[int] = []
        for a in range(k):
            b = (a + 1) % k
            indices += [a, b, k + a, b, k + b, k + a]
        return vertices, indices

    def _check_start_feasible(self) -> None:
        cfg = self.config
        d = self.contract.body_diameter_m
        if cfg.min_start_separation_m < d:
            raise ConfigError(
                f"min_start_separation_m={cfg.min_start_separation_m} m is below the body diameter {d} m: "
                "robots would start interpenetrating"
            )
        disc_d = self._start_disc_diameter_m
        # necessary condition: n separation discs, at hexagonal packing density, fit the enlarged disc
        need = cfg.n_robots * (cfg.min_start_separation_m / 2.0) ** 2
        room = 0.9069 * (disc_d / 2.0 + cfg.min_start_separation_m / 2.0) ** 2
        if cfg.min_start_separation_m > disc_d or need > room:
            raise ConfigError(
                f"{cfg.n_robots} robots {cfg.min_start_separation_m} m apart cannot fit a start disc of diameter "
                f"{disc_d:.3f} m (start_spread_factor={cfg.start_spread_factor}); "
                "raise start_spread_factor or lower min_start_separation_m"
            )

    @property
    def _start_disc_diameter_m(self) -> float:
        return self.config.start_spread_factor * self.contract.body_diameter_m * self.config.n_robots

    def _require_client(self) -> int:
        if self._client is None:
            raise SimulationError("this Twin is closed; create a new one")
        return self._client

    def _require_placed(self) -> None:
        self._require_client()
        if not self._placed:
            raise SimulationError("robot poses are not set yet; call reset(seed) or set_poses(poses) first")

    def _place_bodies(self, uids: list[int], rows: np.ndarray, z_m: float) -> None:
        """Copy the numpy poses of ``rows`` into PyBullet bodies ``uids[row]`` at height z_m."""
        cid = self._client
        sub = self._poses[rows]
        half = sub[:, 2] * 0.5
        zeros = np.zeros(rows.size)
        pos = np.column_stack([sub[:, 0], sub[:, 1], np.full(rows.size, z_m)]).tolist()
        quat = np.column_stack([zeros, zeros, np.sin(half), np.cos(half)]).tolist()
        reset = pybullet.resetBasePositionAndOrientation
        for k, i in enumerate(rows.tolist()):
            reset(uids[i], pos[k], quat[k], physicsClientId=cid)

    def _write_bodies(self, rows: np.ndarray) -> None:
        """Mirror the poses of ``rows`` into the contact cylinders; sensor meshes follow lazily."""
        if rows.size == 0:
            return
        self._place_bodies(self._body_uids, rows, _CONTACT_LAYER_Z_M + self.config.body_height_m / 2.0)
        self._sensor_dirty[rows] = True

    def _sync_sensors(self) -> None:
        """Bring the sensor meshes of robots moved since the last ray cast to their poses."""
        rows = np.flatnonzero(self._sensor_dirty)
        if rows.size == 0:
            return
        self._place_bodies(self._sensor_uids, rows, self.config.body_height_m / 2.0)
        self._sensor_dirty[:] = False

    # ---- placement ------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Draw a random start (see the module docstring); contact history is forgotten.

        Raises :class:`SimulationError` if ``max_start_attempts`` candidate
        positions did not give every robot its separation.
        """
        self._require_client()
        cfg = self.config
        n = cfg.n_robots
        rng = np.random.default_rng(seed)
        radius = self._start_disc_diameter_m / 2.0
        sep2 = cfg.min_start_separation_m**2
        placed = np.empty((n, 2), dtype=np.float64)
        count = 0
        drawn = 0
        batch = max(32, n)
        while count < n:
            if drawn >= cfg.max_start_attempts:
                raise SimulationError(
                    f"placed only {count} of {n} robots {cfg.min_start_separation_m} m apart in a disc of "
                    f"diameter {2 * radius:.3f} m after {drawn} candidate positions; raise start_spread_factor "
                    f"or max_start_attempts, or lower min_start_separation_m"
                )
            take = min(batch, cfg.max_start_attempts - drawn)
            # uniform in the disc: sqrt on the radius fraction keeps the density even
            rho = radius * np.sqrt(rng.random(take))
            phi = rng.random(take) * _TWO_PI
            candidates = np.column_stack([rho * np.cos(phi), rho * np.sin(phi)])
            drawn += take
            for cand in candidates:
                if count:
                    diff = placed[:count] - cand
                    if np.min(np.einsum("ij,ij->i", diff, diff)) < sep2:
                        continue
                placed[count] = cand
                count += 1
                if count == n:
                    break
        headings = rng.uniform(-math.pi, math.pi, n)
        self._forget_contacts()
        self._poses[:, :2] = placed
        self._poses[:, 2] = _wrap_pi(headings)
        self._placed = True
        self._write_bodies(np.arange(n))
        logger.debug("twin reset: %d robots, seed %s, %d candidate positions drawn", n, seed, drawn)

    def set_poses(self, poses: np.ndarray) -> None:
        """Place every robot at ``poses`` [n, 3] (x_m, y_m, yaw_rad; yaw is wrapped).

        Raises :class:`TwinInputError` for a wrong shape, a non-finite value or
        bodies that would interpenetrate (centres closer than the body diameter).
        """
        self._require_client()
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
        self._forget_contacts()
        self._poses[:] = arr
        self._poses[:, 2] = _wrap_pi(arr[:, 2])
        self._placed = True
        self._write_bodies(np.arange(n))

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
        idx = arr.astype(np.intp)
        return self.step_velocities(self._action_v[idx], self._action_w[idx], frozen)

    def step_velocities(
        self, v_mps: np.ndarray, w_radps: np.ndarray, frozen: np.ndarray | None = None
    ) -> StepResult:
        """One tick of ``tau_s`` with per-robot commands v_mps [n], w_radps [n] (ccw positive).

        ``frozen`` [n] bool: robots that do not move this tick (their commands are
        ignored but must still be finite).
        """
        self._require_placed()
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
        new = self._integrate(old, v, w)
        new[still] = old[still]
        pending = np.any(new != old, axis=1)  # robots standing at their new pose
        self._poses[pending] = new[pending]
        self._write_bodies(np.flatnonzero(pending))

        collided = np.zeros(n, dtype=bool)
        contacts: set[tuple[int, int]] = set()
        while np.any(pending):
            pairs = self._interpenetrating_pairs()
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
            self._write_bodies(np.flatnonzero(undo))
        moved = np.any(self._poses != old, axis=1)
        return StepResult(collided=collided, moved=moved, contacts=sorted(contacts))

    def _integrate(self, poses: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Exact unicycle arcs over tau with per-wheel speed limits."""
        c = self.contract
        half_axle = c.axle_length_m / 2.0
        vmax = self._max_wheel_speed_mps
        left = np.clip(v - w * half_axle, -vmax, vmax)
        right = np.clip(v + w * half_axle, -vmax, vmax)
        v_eff = 0.5 * (left + right)
        turn = (right - left) / c.axle_length_m * c.tau_s
        # chord of the arc: v tau sin(turn/2)/(turn/2), along the mean heading;
        # np.sinc is sin(pi x)/(pi x), finite at turn = 0 (straight line)
        chord = v_eff * c.tau_s * np.sinc(turn / _TWO_PI)
        heading = poses[:, 2] + 0.5 * turn
        out = np.empty_like(poses)
        out[:, 0] = poses[:, 0] + chord * np.cos(heading)
        out[:, 1] = poses[:, 1] + chord * np.sin(heading)
        out[:, 2] = _wrap_pi(poses[:, 2] + turn)
        # a robot told to do nothing keeps its pose bit for bit
        idle = (left == 0.0) & (right == 0.0)
        out[idle] = poses[idle]
        return out

    def _interpenetrating_pairs(self) -> list[tuple[int, int]]:
        """Robot pairs whose bodies interpenetrate deeper than the tolerance.

        Bullet's contact manifolds persist between calls and refresh cached points
        by extrapolating them with the bodies, which can in principle report a
        stale penetration after a sliding move; as a guard (cheap: only pairs
        already in contact) every candidate is confirmed with a fresh
        closest-point query, which keeps no cache.
        """
        cid = self._client
        tol = self.config.contact_tolerance_m
        pybullet.performCollisionDetection(physicsClientId=cid)
        candidates: set[tuple[int, int]] = set()
        for point in pybullet.getContactPoints(physicsClientId=cid):
            if point[8] < -tol:
                a = point[1]
                b = point[2]
                candidates.add((a, b) if a < b else (b, a))
        pairs: list[tuple[int, int]] = []
        for a, b in sorted(candidates):
            fresh = pybullet.getClosestPoints(a, b, 0.0, physicsClientId=cid)
            if any(point[8] < -tol for point in fresh):
                i = int(self._robot_of_uid[a])
                j = int(self._robot_of_uid[b])
                pairs.append((i, j) if i < j else (j, i))
        return pairs

    # ---- sensing --------------------------------------------------------------------------
    def ray_distances(self) -> np.ndarray:
        """[n, n_sensors] distances (m) from each robot's surface to the first hit; inf = nothing in range."""
        self._require_placed()
        self._sync_sensors()
        c = self.contract
        cfg = self.config
        n = cfg.n_robots
        k = c.n_sensors
        r = self._radius_m
        eps = cfg.ray_start_offset_m
        reach = c.range_max_m
        angles = self._poses[:, 2:3] + self._sensor_angles[None, :]  # [n, k]
        cos_a = np.cos(angles)
        sin_a = np.sin(angles)
        x = self._poses[:, 0:1]
        y = self._poses[:, 1:2]
        z = np.full(n * k, cfg.sensor_height_m)
        ox = x + (r + eps) * cos_a
        oy = y + (r + eps) * sin_a
        starts = np.column_stack([ox.ravel(), oy.ravel(), z])
        ends = np.column_stack([(x + (r + reach) * cos_a).ravel(), (y + (r + reach) * sin_a).ravel(), z])
        hits = pybullet.rayTestBatch(
            starts.tolist(), ends.tolist(), numThreads=1, collisionFilterMask=_SENSOR_GROUP,
            physicsClientId=self._client,
        )
        uid = np.array(list(map(_FIRST, hits)), dtype=np.int64)
        frac = np.array(list(map(_THIRD, hits)), dtype=np.float64)
        dist = np.where(uid >= 0, eps + frac * (reach - eps), np.inf).reshape(n, k)

        # a ray that starts inside a touching neighbour would see that body's far side
        centres = self._poses[:, :2]
        diff = centres[:, None, :] - centres[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", diff, diff)
        np.fill_diagonal(d2, np.inf)
        near = (2.0 * r + eps) ** 2
        ii, jj = np.nonzero(d2 < near)
        if ii.size:
            dx = ox[ii] - centres[jj, 0:1]
            dy = oy[ii] - centres[jj, 1:2]
            inside = dx * dx + dy * dy < r * r  # [pairs, k]
            rows, cols = np.nonzero(inside)
            dist[ii[rows], cols] = 0.0
        return dist

    # ---- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the PyBullet client.  Safe to call more than once."""
        client = self._client
        self._client = None
        if client is not None:
            try:
                pybullet.disconnect(physicsClientId=client)
            except pybullet.error:  # already gone (e.g. interpreter shutdown)
                pass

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
        state = "closed" if self._client is None else f"client {self._client}"
        return f"Twin(n_robots={self.config.n_robots}, {state})"

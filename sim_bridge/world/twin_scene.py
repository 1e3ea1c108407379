"""The PyBullet side of the twin: one DIRECT client holding a mirror of the robots' poses.

The robots' poses are kept in numpy by :class:`sim_bridge.world.twin.Twin` (the authority);
:class:`TwinScene` copies them into PyBullet bodies and answers two questions: which robot
bodies interpenetrate (contacts) and what each ray hits.  Every PyBullet call passes
``physicsClientId``, so any number of scenes live in one process without seeing each other.

Geometry.  Robots are upright cylinders of the contract's body diameter.  Contacts come from
PyBullet's collision detection on exact cylinder shapes (GJK/EPA; the signed distances it reports
are accurate to ~1e-9 m here).  Rays do not hit those cylinders: Bullet's ray-versus-convex test
measured up to 6 mm off on a 35 mm cylinder and reported hits up to ~3 mm outside it at grazing
incidence.  Each robot therefore also carries a ray-only body, a static triangle-mesh tube (a
``sensor_mesh_segments``-gon prism inscribed in the body circle; ray-versus-triangle is exact),
which takes part in no contact.  With 128 segments a sensor sees a body at most 0.04 mm farther
than its true circle head on.  The contact cylinders sit in a separate layer below the floor, out
of every ray's way (see ``_CONTACT_LAYER_Z_M``); there is no floor, wall or gravity, and no
physics step is ever taken.

Every placement first parks the bodies far apart and runs one collision pass
(:meth:`TwinScene.forget_contacts`), which empties Bullet's cached contact manifolds, so no
contact state carries from one episode into the next.  (Rebuilding the world would do the same
but costs ~0.5 ms per body in ``createMultiBody``.)
"""

from __future__ import annotations

import math
import operator
from typing import TYPE_CHECKING

import numpy as np

from runtime.errors import SimulationError
from sim_bridge.world.quiet_pybullet import import_pybullet

if TYPE_CHECKING:  # twin.py imports this module
    from sim_bridge.world.twin import TwinConfig

pybullet = import_pybullet()  # without the "pybullet build time" line every command would print

__all__ = ["TwinScene"]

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
# Parking spots, far from any start and a metre apart: body i rests at (1000 + i, 1000).
_PARK_X0_M = 1000.0
_PARK_Y_M = 1000.0
_TWO_PI = 2.0 * math.pi
# rayTestBatch hit tuples: (objectUniqueId, linkIndex, hitFraction, hitPosition, hitNormal)
_FIRST = operator.itemgetter(0)
_THIRD = operator.itemgetter(2)


class TwinScene:
    """One PyBullet DIRECT client with a contact cylinder and a ray-only mesh per robot.

    Sensor meshes follow the poses lazily: :meth:`move_bodies` moves the cylinders and marks the
    meshes stale; :meth:`cast_rays` brings the stale ones up to date first.
    """

    def __init__(self, config: TwinConfig, radius_m: float) -> None:
        self._client: int | None = None
        self.config = config
        self._radius_m = radius_m
        n = config.n_robots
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

    @property
    def client_id(self) -> int:
        """The PyBullet client; :class:`SimulationError` once closed."""
        if self._client is None:
            raise SimulationError("this Twin is closed; create a new one")
        return self._client

    @property
    def closed(self) -> bool:
        return self._client is None

    # ---- world ----------------------------------------------------------------------------
    def _build_world(self) -> None:
        """Create every body in an empty world (once per scene: body creation is slow)."""
        cid = self.client_id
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
            park = [_PARK_X0_M + i, _PARK_Y_M, _CONTACT_LAYER_Z_M + z]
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
            park = [_PARK_X0_M + i, _PARK_Y_M, z]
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

    # ---- poses ----------------------------------------------------------------------------
    def forget_contacts(self) -> None:
        """Empty Bullet's contact manifolds so the next tick depends only on the poses.

        Parked a metre apart, no pair is within the contact breaking threshold, and
        one collision pass drops every cached point.
        """
        cid = self._client
        z = _CONTACT_LAYER_Z_M + self.config.body_height_m / 2.0
        for i, uid in enumerate(self._body_uids):
            pybullet.resetBasePositionAndOrientation(uid, [_PARK_X0_M + i, _PARK_Y_M, z], [0.0, 0.0, 0.0, 1.0],
                                                     physicsClientId=cid)
        pybullet.performCollisionDetection(physicsClientId=cid)
        left = pybullet.getContactPoints(physicsClientId=cid)
        if left:
            raise SimulationError(f"PyBullet kept {len(left)} contact points after parking every body apart")

    def move_bodies(self, poses: np.ndarray, rows: np.ndarray) -> None:
        """Mirror ``poses[rows]`` into the contact cylinders; the sensor meshes follow lazily."""
        if rows.size == 0:
            return
        self._place(self._body_uids, poses, rows, _CONTACT_LAYER_Z_M + self.config.body_height_m / 2.0)
        self._sensor_dirty[rows] = True

    def _sync_sensors(self, poses: np.ndarray) -> None:
        """Bring the sensor meshes of robots moved since the last ray cast to ``poses``."""
        rows = np.flatnonzero(self._sensor_dirty)
        if rows.size == 0:
            return
        self._place(self._sensor_uids, poses, rows, self.config.body_height_m / 2.0)
        self._sensor_dirty[:] = False

    def _place(self, uids: list[int], poses: np.ndarray, rows: np.ndarray, z_m: float) -> None:
        """Copy ``poses[rows]`` into PyBullet bodies ``uids[row]`` at height z_m."""
        cid = self._client
        sub = poses[rows]
        half = sub[:, 2] * 0.5
        zeros = np.zeros(rows.size)
        pos = np.column_stack([sub[:, 0], sub[:, 1], np.full(rows.size, z_m)]).tolist()
        quat = np.column_stack([zeros, zeros, np.sin(half), np.cos(half)]).tolist()
        reset = pybullet.resetBasePositionAndOrientation
        for k, i in enumerate(rows.tolist()):
            reset(uids[i], pos[k], quat[k], physicsClientId=cid)

    # ---- queries --------------------------------------------------------------------------
    def interpenetrating_pairs(self) -> list[tuple[int, int]]:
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

    def cast_rays(self, poses: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays ``starts`` -> ``ends`` [m, 3] against the sensor meshes placed at ``poses``.

        Returns ``(uid [m] int64, fraction [m] float64)``: the body hit (-1: none) and the hit's
        fraction of the way from start to end.
        """
        self._sync_sensors(poses)
        hits = pybullet.rayTestBatch(
            starts.tolist(), ends.tolist(), numThreads=1, collisionFilterMask=_SENSOR_GROUP,
            physicsClientId=self._client,
        )
        uid = np.array(list(map(_FIRST, hits)), dtype=np.int64)
        frac = np.array(list(map(_THIRD, hits)), dtype=np.float64)
        return uid, frac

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

"""The twin's distance sensors: eight horizontal rays per robot.

Rays lie at ``sensor_height_m`` along the contract's sensor angles (relative to the robot's yaw)
and are cast in one ``rayTestBatch`` call for all robots.  A ray starts ``ray_start_offset_m``
outside the robot's own surface (so it never sees its own body) and ends ``range_max_m`` from the
surface.  A reading is the distance from the body surface to the first hit in metres, ``inf`` when
nothing is within range; a ray that starts inside another body (two robots within
``ray_start_offset_m`` of touching) reads 0.  Readings are not normalised here:
:func:`runtime.contract.readings_from_distances` does that, after the environment has applied its
fault models to these distances.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from runtime.contract import Contract
from sim_bridge.world.twin_scene import TwinScene

if TYPE_CHECKING:  # twin.py imports this module
    from sim_bridge.world.twin import TwinConfig

__all__ = ["SensorRays"]


class SensorRays:
    """Ray geometry of every robot's sensors, and the distances the rays measure in a scene."""

    def __init__(self, config: TwinConfig, contract: Contract) -> None:
        self.config = config
        self.contract = contract
        self._radius_m = contract.body_diameter_m / 2.0
        self._sensor_angles = np.asarray(contract.sensor_angles_rad, dtype=np.float64)

    def distances(self, scene: TwinScene, poses: np.ndarray) -> np.ndarray:
        """[n, n_sensors] distances (m) from each robot's surface to the first hit; inf = nothing in range."""
        c = self.contract
        cfg = self.config
        n = cfg.n_robots
        k = c.n_sensors
        r = self._radius_m
        eps = cfg.ray_start_offset_m
        reach = c.range_max_m
        angles = poses[:, 2:3] + self._sensor_angles[None, :]  # [n, k]
        cos_a = np.cos(angles)
        sin_a = np.sin(angles)
        x = poses[:, 0:1]
        y = poses[:, 1:2]
        z = np.full(n * k, cfg.sensor_height_m)
        ox = x + (r + eps) * cos_a
        oy = y + (r + eps) * sin_a
        starts = np.column_stack([ox.ravel(), oy.ravel(), z])
        ends = np.column_stack([(x + (r + reach) * cos_a).ravel(), (y + (r + reach) * sin_a).ravel(), z])
        uid, frac = scene.cast_rays(poses, starts, ends)
        dist = np.where(uid >= 0, eps + frac * (reach - eps), np.inf).reshape(n, k)

        # a ray that starts inside a touching neighbour would see that body's far side
        centres = poses[:, :2]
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
